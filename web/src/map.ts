// The reward-bias map: a reward version's mean reward, member disagreement and learned-minus-
// true reward over the environment's state plane (the maze floor, or a phase plane), under
// each normalization; "label here" queues pairs through the most uncertain cells.
import { type Shape, drawScene, fit } from "./draw";
import { $, api, diverging, ramp } from "./util";

interface Layers {
  normalization: string;
  mean: (number | null)[];
  std: (number | null)[];
  bias: (number | null)[] | null;
}
interface BiasMap {
  plane: { env: string; axes: [string, string]; bounds: [number, number, number, number]; background: Shape[] };
  grid: number;
  count: number[];
  truth: (number | null)[] | null;
  layers: Layers[];
}

export async function mapPage(data: { version: { id: number; version: number }; sampler: string }) {
  const canvas = $<HTMLCanvasElement>("map");
  const layerSel = $<HTMLSelectElement>("layer");
  const normSel = $<HTMLSelectElement>("norm");
  const legend = $("map-legend");
  const status = $("map-status");
  status.textContent = "computing the map…";
  const map = await api<BiasMap>("GET", `/api/v1/reward-versions/${data.version.id}/map`);
  status.textContent = `${map.count.reduce((a, b) => a + b, 0)} dataset rows in ${map.grid} × ${map.grid} cells; truth ${map.truth ? "known" : "unknown (mean and disagreement only)"}`;
  if (!map.truth) layerSel.querySelector<HTMLOptionElement>('option[value="bias"]')!.disabled = true;
  let marked: number[] = [];
  // One small image per layer, scaled onto the plane: redrawing is one drawImage.
  const cells = document.createElement("canvas");
  cells.width = cells.height = map.grid;

  const draw = () => {
    const layer = map.layers.find((l) => l.normalization === normSel.value) ?? map.layers[0];
    const which = layerSel.value as "mean" | "std" | "bias";
    const values = (which === "bias" ? layer.bias : layer[which]) ?? layer.mean;
    const finite = values.filter((v): v is number => v !== null);
    const lo = Math.min(...finite);
    const hi = Math.max(...finite);
    const absMax = Math.max(Math.abs(lo), Math.abs(hi)) || 1;
    const g = map.grid;
    const img = new ImageData(g, g);
    values.forEach((v, c) => {
      if (v === null) return;
      const i = c % g;
      const j = Math.floor(c / g);
      const o = ((g - 1 - j) * g + i) * 4; // image rows go down, plane rows go up
      const rgb = which === "std" ? ramp((v - lo) / (hi - lo || 1)) : diverging(v / absMax);
      img.data.set([...rgb, 200], o);
    });
    cells.getContext("2d")!.putImageData(img, 0, 0);
    const [x0, y0, x1, y1] = map.plane.bounds;
    drawScene(canvas, map.plane.bounds, map.plane.background, []);
    const ctx = canvas.getContext("2d")!;
    const t = fit(map.plane.bounds, canvas.width, canvas.height);
    const [cx0, cy1] = t.toCanvas(x0, y0);
    const [cx1, cy0] = t.toCanvas(x1, y1);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(cells, cx0, cy0, cx1 - cx0, cy1 - cy0);
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 2;
    const cw = (cx1 - cx0) / g;
    const ch = (cy1 - cy0) / g;
    for (const c of marked) ctx.strokeRect(cx0 + (c % g) * cw, cy1 - (Math.floor(c / g) + 1) * ch, cw, ch);
    ctx.fillStyle = "#333";
    ctx.font = "12px sans-serif";
    ctx.fillText(`${map.plane.axes[0]} →`, cx0 + 4, cy1 - 4);
    ctx.fillText(`↑ ${map.plane.axes[1]}`, cx0 + 4, cy0 + 14);
    legend.textContent = `${which} under ${layer.normalization} normalization: ${lo.toFixed(3)} … ${hi.toFixed(3)} (${which === "std" ? "dark: members agree, yellow: they disagree" : "blue below 0, red above"})`;
    canvas.dataset.layer = `${which}/${layer.normalization}`;
    canvas.dataset.drawn = String(Number(canvas.dataset.drawn ?? 0) + 1);
  };
  layerSel.addEventListener("change", draw);
  normSel.addEventListener("change", draw);
  $<HTMLButtonElement>("label-here").addEventListener("click", async () => {
    const cellsN = Number($<HTMLInputElement>("lh-cells").value);
    const pairs = Number($<HTMLInputElement>("lh-pairs").value);
    try {
      const r = await api<{ pairs_added: number; cells: number[] }>("POST", `/api/v1/reward-versions/${data.version.id}/label-here`, { cells: cellsN, pairs });
      marked = r.cells;
      status.textContent = `${r.pairs_added} pairs queued for annotators through the ${r.cells.length} outlined cells (${data.sampler} sampler)`;
      status.dataset.added = String(r.pairs_added);
      draw();
    } catch (e) {
      status.textContent = String(e instanceof Error ? e.message : e);
    }
  });
  draw();
}
