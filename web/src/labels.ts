// The label browser's player: "play" on a row fetches that pair's two segments (A, B in
// stored order) and plays them side by side above the table, looping, until another row is
// chosen. The table itself is the server's rendering.
import { type Shape, drawScene } from "./draw";
import { $, api } from "./util";

interface Segment {
  view: [number, number, number, number];
  background: Shape[];
  frames: Shape[][];
  views?: [number, number, number, number][];
}

const STEP_MS = 80;

function drawAt(canvas: HTMLCanvasElement, s: Segment, step: number) {
  const i = Math.min(step, s.frames.length - 1);
  drawScene(canvas, s.views?.[i] ?? s.view, s.background, s.frames[i] ?? []);
}

export function labelsPage(projectId: number) {
  const box = $("pair-player");
  const status = $("play-status");
  let shown: { pair: number; a: Segment; b: Segment; t0: number } | null = null;
  const tick = (now: number) => {
    if (shown) {
      const n = Math.max(shown.a.frames.length, shown.b.frames.length, 1);
      const step = Math.floor((now - shown.t0) / STEP_MS) % n;
      drawAt($("play-a"), shown.a, step);
      drawAt($("play-b"), shown.b, step);
      box.dataset.step = String(step);
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
  document.addEventListener("click", async (e) => {
    const b = (e.target as HTMLElement).closest<HTMLButtonElement>("button.play");
    if (!b) return;
    const pair = Number(b.dataset.pair);
    box.hidden = false;
    status.textContent = `pair ${pair}: loading…`;
    try {
      const v = await api<{ a: Segment; b: Segment }>("GET", `/api/v1/projects/${projectId}/pairs/${pair}/frames`);
      shown = { pair, a: v.a, b: v.b, t0: performance.now() };
      status.textContent = `pair ${pair}: A left, B right, looping (${v.a.frames.length} and ${v.b.frames.length} steps)`;
      box.dataset.pair = String(pair);
      document.querySelectorAll("tr.playing").forEach((r) => r.classList.remove("playing"));
      b.closest("tr")?.classList.add("playing");
    } catch (err) {
      status.textContent = `pair ${pair}: ${err instanceof Error ? err.message : String(err)}`;
    }
  });
}
