// The replay player: an evaluation episode's MCAP read in the browser with @mcap/core over
// HTTP range requests (fzstd for the zstd chunks), drawn with the annotator page's renderer;
// a second episode (another run's, same seed by default) beside it on one clock; under them a
// timeline of reward, Q of the chosen action and return-to-go target with a cursor.
import { McapIndexedReader } from "@mcap/core";
import type { IReadable } from "@mcap/core";
import * as fzstd from "fzstd";
import { type Shape, drawScene, preload } from "./draw";
import { $, PALETTE, el } from "./util";

interface EpisodeEntry {
  episode: number;
  file: string;
  seed: number;
  return: number;
  steps: number;
}
interface EvalEntry {
  id: number;
  run_id: number;
  run: string;
  algo: string;
  seed: number;
  episodes: EpisodeEntry[];
}
interface Step {
  t: number;
  reward: number;
  q: number | null;
  rtg: number | null;
}
interface Episode {
  frames: { view: [number, number, number, number]; shapes: Shape[] }[];
  steps: Step[];
}

const STEP_MS = 50; // the MCAP clock: 20 steps per second at 1x

/** An IReadable over HTTP range requests (the server answers 206 with exactly the bytes),
 * fetched in 256 KiB blocks and kept: a 1000-step episode (~100 KB) is one request, the
 * first, which also tells the size; a large file is read only where the reader looks. */
class HttpReadable implements IReadable {
  static BLOCK = 256 * 1024;
  private total: number | null = null;
  private blocks = new Map<number, Promise<Uint8Array>>();
  constructor(private url: string) {}
  private block(k: number): Promise<Uint8Array> {
    let b = this.blocks.get(k);
    if (!b) {
      const from = k * HttpReadable.BLOCK;
      const to = (this.total === null ? from + HttpReadable.BLOCK : Math.min(this.total, from + HttpReadable.BLOCK)) - 1;
      b = fetch(this.url, { headers: { range: `bytes=${from}-${to}` }, credentials: "same-origin" }).then(async (res) => {
        const range = res.headers.get("content-range");
        if (res.status !== 206 || !range) throw new Error(`${this.url}: range request answered ${res.status}`);
        this.total = Number(range.split("/")[1]);
        return new Uint8Array(await res.arrayBuffer());
      });
      this.blocks.set(k, b);
    }
    return b;
  }
  async size(): Promise<bigint> {
    if (this.total === null) await this.block(0);
    return BigInt(this.total!);
  }
  async read(offset: bigint, size: bigint): Promise<Uint8Array> {
    const [from, n] = [Number(offset), Number(size)];
    if (n === 0) return new Uint8Array();
    if (from + n > (this.total ?? 0)) throw new Error(`${this.url}: read past the end`);
    const first = Math.floor(from / HttpReadable.BLOCK);
    const last = Math.floor((from + n - 1) / HttpReadable.BLOCK);
    const parts = await Promise.all(Array.from({ length: last - first + 1 }, (_, i) => this.block(first + i)));
    const out = new Uint8Array(n);
    parts.forEach((p, i) => {
      const start = (first + i) * HttpReadable.BLOCK;
      const lo = Math.max(from, start) - start;
      const hi = Math.min(from + n, start + p.length) - start;
      out.set(p.subarray(lo, hi), start + lo - from);
    });
    return out;
  }
}

/** Reads one episode file: its frames and steps, in time order. */
export async function loadEpisode(url: string): Promise<Episode> {
  const reader = await McapIndexedReader.Initialize({
    readable: new HttpReadable(url),
    decompressHandlers: { zstd: (buf, size) => fzstd.decompress(buf, new Uint8Array(Number(size))) },
  });
  const dec = new TextDecoder();
  const ep: Episode = { frames: [], steps: [] };
  for await (const m of reader.readMessages({ topics: ["/rollout/frame", "/rollout/step"] })) {
    const topic = reader.channelsById.get(m.channelId)?.topic;
    const v = JSON.parse(dec.decode(m.data));
    if (topic === "/rollout/frame") ep.frames[v.t] = v.frame;
    else ep.steps[v.t] = v;
  }
  preload(ep.frames.map((f) => f?.shapes ?? []));
  return ep;
}

export async function replayPage(data: { evaluation_id: number; evaluations: EvalEntry[] }) {
  const status = $("replay-status");
  const pickA = $<HTMLSelectElement>("pick-a");
  const pickB = $<HTMLSelectElement>("pick-b");
  const options: { key: string; ev: EvalEntry; ep: EpisodeEntry }[] = [];
  for (const ev of data.evaluations)
    for (const ep of ev.episodes) {
      const key = `${ev.id}:${ep.episode}`;
      options.push({ key, ev, ep });
      const label = `eval ${ev.id} · ${ev.run} (${ev.algo}) · episode ${ep.episode}, seed ${ep.seed}, return ${ep.return.toFixed(1)}, ${ep.steps} steps`;
      for (const sel of [pickA, pickB]) {
        const o = el("option", label);
        o.value = key;
        sel.append(o);
      }
    }
  const mine = options.filter((o) => o.ev.id === data.evaluation_id);
  const params = new URLSearchParams(location.search);
  pickA.value = params.get("a") ?? mine[0]?.key ?? "";
  // Beside it by default: another run's episode from the same seed, if there is one.
  const partner = options.find((o) => o.ev.run_id !== mine[0]?.ev.run_id && o.ep.seed === mine[0]?.ep.seed);
  pickB.value = params.get("b") ?? partner?.key ?? "";

  const canvases = [$<HTMLCanvasElement>("replay-a"), $<HTMLCanvasElement>("replay-b")];
  const timeline = $<HTMLCanvasElement>("timeline");
  const playBtn = $<HTMLButtonElement>("play");
  const scrub = $<HTMLInputElement>("scrub");
  const speed = $<HTMLSelectElement>("speed");
  const stepLabel = $("step");
  let episodes: (Episode | null)[] = [null, null];
  let t = 0;
  let playing = true;
  let last = 0;
  const length = () => Math.max(0, ...episodes.map((e) => (e ? e.frames.length : 0)));

  const load = async () => {
    const t0 = performance.now();
    status.textContent = "loading…";
    const url = (key: string) => {
      const o = options.find((x) => x.key === key);
      return o ? `/evaluations/${o.ev.id}/episodes/${encodeURIComponent(o.ep.file)}` : null;
    };
    const urls = [url(pickA.value), url(pickB.value)];
    episodes = await Promise.all(urls.map((u) => (u ? loadEpisode(u) : Promise.resolve(null))));
    canvases[1].hidden = !episodes[1];
    t = 0;
    scrub.max = String(Math.max(0, length() - 1));
    render();
    const ms = performance.now() - t0;
    document.body.dataset.firstFrameMs = ms.toFixed(1);
    status.textContent = `loaded in ${ms.toFixed(0)} ms (${episodes.filter(Boolean).map((e) => e!.steps.length).join(" + ")} steps)`;
  };

  const drawTimeline = (step: number) => {
    const ctx = timeline.getContext("2d")!;
    const { width: w, height: h } = timeline;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, w, h);
    const n = Math.max(1, length() - 1);
    // Each series on its own scale (reward, Q and return-to-go differ by orders of magnitude):
    // the step axis below, and each series' range and value at the cursor in the legend.
    const bottom = 18;
    const x = (i: number) => (i / n) * (w - 20) + 10;
    const series: [keyof Step, string, string][] = [
      ["reward", PALETTE[1], "reward"],
      ["q", PALETTE[4], "Q"],
      ["rtg", PALETTE[2], "return-to-go"],
    ];
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#667085";
    ctx.strokeStyle = "#d8dde6";
    ctx.lineWidth = 1;
    ctx.beginPath();
    ctx.moveTo(10, h - bottom);
    ctx.lineTo(w - 10, h - bottom);
    ctx.stroke();
    for (let q = 0; q <= 4; q++) {
      const i = Math.round((q / 4) * n);
      ctx.textAlign = q === 0 ? "left" : q === 4 ? "right" : "center";
      ctx.fillText(`step ${i}`, x(i), h - 4);
    }
    const legend: string[] = [];
    episodes.forEach((ep, k) => {
      if (!ep) return;
      for (const [key, color, shown] of series) {
        const v = ep.steps.map((s) => (s ? (s[key] as number | null) : null));
        const vals = v.filter((y): y is number => typeof y === "number");
        if (!vals.length) continue;
        const lo = Math.min(...vals);
        const hi = Math.max(...vals);
        const y = (val: number) => h - bottom - 6 - ((val - lo) / (hi - lo || 1)) * (h - bottom - 20);
        const at = v[Math.min(step, v.length - 1)];
        const text = `${k === 1 ? "B " : ""}${shown} ${typeof at === "number" ? at.toFixed(2) : "-"} (${lo.toFixed(2)} to ${hi.toFixed(2)})`;
        ctx.fillStyle = color;
        ctx.textAlign = "left";
        ctx.fillText(text, 12 + (legend.length % 3) * Math.floor((w - 24) / 3), 12 + Math.floor(legend.length / 3) * 13);
        legend.push(text);
        ctx.strokeStyle = color;
        ctx.lineWidth = 1.5;
        ctx.setLineDash(k === 1 ? [4, 3] : []);
        ctx.beginPath();
        v.forEach((val, i) => {
          if (typeof val !== "number") return;
          if (i === 0) ctx.moveTo(x(i), y(val));
          else ctx.lineTo(x(i), y(val));
        });
        ctx.stroke();
      }
    });
    ctx.setLineDash([]);
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 2;
    const cx = x(step);
    ctx.beginPath();
    ctx.moveTo(cx, 0);
    ctx.lineTo(cx, h);
    ctx.stroke();
    timeline.dataset.cursorX = cx.toFixed(1);
    timeline.dataset.readout = legend.join("; ");
  };

  const render = () => {
    const step = Math.floor(t);
    episodes.forEach((ep, k) => {
      if (!ep || !ep.frames.length) return;
      const f = ep.frames[Math.min(step, ep.frames.length - 1)];
      if (f) drawScene(canvases[k], f.view, [], f.shapes);
    });
    drawTimeline(step);
    scrub.value = String(step);
    stepLabel.textContent = `step ${step} / ${Math.max(0, length() - 1)}`;
    document.body.dataset.step = String(step);
  };

  const setPlaying = (p: boolean) => {
    playing = p;
    playBtn.textContent = p ? "Pause" : "Play";
    document.body.dataset.playing = String(p);
  };
  const frame = (now: number) => {
    if (playing && length() > 0) {
      const dt = last ? now - last : 0;
      t = (t + (dt / STEP_MS) * Number(speed.value)) % length();
      render();
    }
    last = now;
    // Frames drawn, for the frame-rate measurement.
    document.body.dataset.frames = String(Number(document.body.dataset.frames ?? 0) + 1);
    requestAnimationFrame(frame);
  };
  playBtn.addEventListener("click", () => setPlaying(!playing));
  scrub.addEventListener("input", () => {
    t = Number(scrub.value);
    render();
  });
  pickA.addEventListener("change", load);
  pickB.addEventListener("change", load);
  document.addEventListener("keydown", (e) => {
    if (e.target instanceof HTMLSelectElement || e.target instanceof HTMLInputElement) return;
    const speeds = [...speed.options].map((o) => o.value);
    if (e.key === " ") setPlaying(!playing);
    else if (e.key === "ArrowRight") t = Math.min(length() - 1, Math.floor(t) + 1);
    else if (e.key === "ArrowLeft") t = Math.max(0, Math.floor(t) - 1);
    else if (e.key === "]") speed.value = speeds[Math.min(speeds.length - 1, speed.selectedIndex + 1)];
    else if (e.key === "[") speed.value = speeds[Math.max(0, speed.selectedIndex - 1)];
    else return;
    e.preventDefault();
    render();
  });
  setPlaying(true);
  await load();
  requestAnimationFrame(frame);
}
