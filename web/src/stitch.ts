// The stitching inspector: on the environment's plane, a faint sample of the dataset's
// trajectories coloured by return, and the paths that the chosen runs' evaluation episodes
// take from their starts (same seeds, same starts): does a policy follow the data and join
// its paths, or cut through where no data was?
import { drawScene, fit } from "./draw";
import { $, PALETTE, api, el, ramp } from "./util";

interface Path {
  points: [number, number][];
  return: number;
}
interface Picture {
  plane: { axes: [string, string]; bounds: [number, number, number, number]; background: any[] };
  dataset: Path[];
  runs: { evaluation_id: number; run: string; algo: string; seed: number; episodes: (Path & { seed: number })[] }[];
}

/** Maps a plane's bounds onto the whole canvas, each axis at its own scale (a 10 px margin). */
function stretch([x0, y0, x1, y1]: [number, number, number, number], w: number, h: number) {
  const m = 10;
  return {
    toCanvas: (x: number, y: number): [number, number] => [
      m + ((x - x0) / (x1 - x0)) * (w - 2 * m),
      h - m - ((y - y0) / (y1 - y0)) * (h - 2 * m),
    ],
  };
}

export async function stitchPage(data: { project_id: number; evaluations: any[]; chosen: number[] }) {
  const box = $("stitch-choices");
  const canvas = $<HTMLCanvasElement>("stitch");
  const legend = $("stitch-legend");
  const chosen = new Set<number>(data.chosen.length ? data.chosen : data.evaluations.slice(-2).map((e) => e.id));
  if (!data.evaluations.length) box.textContent = "No finished evaluation yet: evaluate a run to see its paths here.";
  for (const e of data.evaluations) {
    const label = el("label");
    const cb = el("input");
    cb.type = "checkbox";
    cb.value = String(e.id);
    cb.checked = chosen.has(e.id);
    cb.addEventListener("change", () => {
      if (cb.checked) chosen.add(e.id);
      else chosen.delete(e.id);
      show();
    });
    const score = typeof e.normalized_score_mean === "number" ? `score ${e.normalized_score_mean.toFixed(1)}` : `return ${Number(e.return_mean).toFixed(1)}`;
    label.append(cb, ` eval ${e.id}: ${e.run} (${e.algo}), ${e.episodes} episodes from seed ${e.seed}, ${score} `);
    box.append(label);
  }
  const show = async () => {
    const ids = [...chosen].join(",");
    const pic = await api<Picture>("GET", `/api/v1/projects/${data.project_id}/stitching?evaluations=${ids}`);
    drawScene(canvas, pic.plane.bounds, pic.plane.background, []);
    const ctx = canvas.getContext("2d")!;
    // A floor plan keeps its proportions; a phase plane (no background: pendulum, mountain
    // car, the robots' velocity × height) fills the canvas, its axes named.
    const phase = !pic.plane.background.length;
    const t = phase ? stretch(pic.plane.bounds, canvas.width, canvas.height) : fit(pic.plane.bounds, canvas.width, canvas.height);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    if (phase) {
      ctx.fillStyle = "#555";
      ctx.font = "12px sans-serif";
      const [x0, y0, x1, y1] = pic.plane.bounds;
      ctx.fillText(`${pic.plane.axes[0]} ${x0} … ${x1} →`, 8, canvas.height - 8);
      ctx.save();
      ctx.translate(16, canvas.height - 24);
      ctx.rotate(-Math.PI / 2);
      ctx.fillText(`${pic.plane.axes[1]} ${y0} … ${y1} →`, 0, 0);
      ctx.restore();
    }
    ctx.lineJoin = "round";
    const line = (p: [number, number][]) => {
      ctx.beginPath();
      p.forEach(([x, y], i) => (i ? ctx.lineTo(...t.toCanvas(x, y)) : ctx.moveTo(...t.toCanvas(x, y))));
      ctx.stroke();
    };
    const rets = pic.dataset.map((d) => d.return);
    const [lo, hi] = [Math.min(...rets), Math.max(...rets)];
    ctx.globalAlpha = 0.35;
    ctx.lineWidth = 1;
    for (const d of pic.dataset) {
      const [r, g, b] = ramp((d.return - lo) / (hi - lo || 1));
      ctx.strokeStyle = `rgb(${r},${g},${b})`;
      line(d.points);
    }
    ctx.globalAlpha = 1;
    ctx.lineWidth = 2.5;
    let paths = 0;
    legend.replaceChildren(`dataset: ${pic.dataset.length} trajectories (purple low return … yellow high). Runs: `);
    pic.runs.forEach((run, k) => {
      ctx.strokeStyle = ctx.fillStyle = PALETTE[k % PALETTE.length];
      for (const ep of run.episodes) {
        if (!ep.points.length) continue;
        line(ep.points);
        const [sx, sy] = t.toCanvas(...ep.points[0]);
        ctx.beginPath();
        ctx.arc(sx, sy, 4, 0, 2 * Math.PI);
        ctx.fill();
        paths++;
      }
      const mean = run.episodes.reduce((a, e) => a + e.return, 0) / Math.max(1, run.episodes.length);
      const tag = el("span", ` ■ ${run.run} (${run.algo}), mean return ${mean.toFixed(1)} `);
      tag.style.color = PALETTE[k % PALETTE.length];
      legend.append(tag);
    });
    canvas.dataset.paths = String(paths);
    canvas.dataset.runs = String(pic.runs.length);
  };
  await show();
}
