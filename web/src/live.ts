// Live progress: the project's server-sent event stream (a snapshot first, then changes; the
// browser's EventSource reconnects with Last-Event-ID on its own and the server replays what
// was missed), drawn with uPlot: a run's losses and scores on its page, every run's score
// against steps and the label-value curve on the project's page.
import uPlot from "uplot";
import { inPlaceForms, sectionTabs } from "./inplace";
import { $, PALETTE, el } from "./util";

type Rec = Record<string, number | string | null> & { line: number; kind: string; step: number };
interface Job {
  id: number;
  kind: string;
  status: string;
  progress: Record<string, unknown> | null;
  error: string | null;
  cancel_requested?: boolean;
}
interface RunBrief {
  id: number;
  name: string;
  algo: string;
  relabel_id: number | null;
  status: string;
  summary: Record<string, any> | null;
  evals?: Rec[];
}
interface Version {
  id: number;
  version: number;
  labels: number;
  heldout_accuracy: number | null;
  heldout_pairs?: number;
}

/** Fewer held-out pairs than this say nothing about accuracy ("0 of 1" is not 0%): such a
 * version's accuracy is left off the curve. */
const MIN_HELDOUT = 5;
interface Snapshot {
  jobs: Job[];
  runs: RunBrief[];
  reward_versions: Version[];
  relabels: { id: number; reward_version_id: number }[];
  metrics: { run_id: number; records: Rec[] } | null;
}

interface Handlers {
  snapshot(s: Snapshot): void;
  job?(j: Job): void;
  run?(r: RunBrief): void;
  metrics?(m: { run_id: number; reset: boolean; records: Rec[] }): void;
  reward_version?(v: Version): void;
  labels?(l: { rows: number; last_ms: number }): void;
}

/** Opens the project's stream; every event goes to its handler. */
function subscribe(projectId: number, query: string, h: Handlers): EventSource {
  const es = new EventSource(`/api/v1/projects/${projectId}/events${query}`);
  const on = (name: keyof Handlers) =>
    es.addEventListener(name, (ev) => {
      const f = h[name] as ((x: unknown) => void) | undefined;
      f?.(JSON.parse((ev as MessageEvent).data));
      document.body.dataset.events = String(Number(document.body.dataset.events ?? 0) + 1);
    });
  for (const n of ["snapshot", "job", "run", "metrics", "reward_version", "labels"] as const) on(n);
  const state = (s: string) => {
    document.body.dataset.live = s;
    const shown = document.getElementById("live-state");
    if (shown) shown.textContent = s === "open" ? "connected" : "reconnecting";
  };
  es.addEventListener("open", () => state("open"));
  es.addEventListener("error", () => state("reconnecting"));
  return es;
}

/** The score a point shows: the normalized score where the environment has references. */
const score = (r: Rec) => (typeof r.normalized_score_mean === "number" ? r.normalized_score_mean : (r.return_mean as number));

function chart(
  target: HTMLElement,
  title: string,
  series: uPlot.Series[],
  data: uPlot.AlignedData,
  xLabel = "step",
  x: uPlot.Scale = { time: false },
) {
  const opts: uPlot.Options = {
    title,
    width: Math.max(320, target.clientWidth || 480),
    height: 240,
    scales: { x },
    // A y axis wide enough for "-15.25" (the default cut the minus sign off).
    axes: [{ label: xLabel }, { size: 64 }],
    series: [{ label: xLabel }, ...series],
  };
  target.replaceChildren();
  return new uPlot(opts, data, target);
}

/** A job's state, its progress, and its ETA while (and only while) it runs on. */
function jobText(j: Job): string {
  const p = j.progress ?? {};
  const running = j.status.toLowerCase() === "running";
  let s = running && j.cancel_requested ? "cancelling" : j.status.toLowerCase();
  if (typeof p.done === "number" && typeof p.total === "number") s += ` · ${p.done}/${p.total}`;
  if (running && !j.cancel_requested && typeof p.eta_s === "number") s += ` · eta ${Math.round(p.eta_s)} s`;
  return s;
}

// ---- the run page --------------------------------------------------------------------------

/** Exponential moving average with weight `w` on the past (0: the raw values). */
export function smooth(values: number[], w: number): number[] {
  let m: number | null = null;
  return values.map((v) => (m = m === null || w <= 0 ? v : w * m + (1 - w) * v));
}

/** The losses worth a chart: logged numbers but bookkeeping and schedules, and not a series
 * that never changes (a loss the configuration switched off logs zeros). */
export function lossKeys(train: Rec[]): string[] {
  const skip = /^(step|line|kind)$|norm|lr|eta|lambda|seconds/;
  const first = train[0] ?? {};
  return Object.keys(first).filter(
    (k) => !skip.test(k) && typeof first[k] === "number" && train.some((r) => r[k] !== first[k]),
  );
}

/** The run page: one small chart per loss (each on its own axis: losses of scale 100 and 0.1
 * do not share one), smoothed as chosen, x up to the run's steps; the score chart below. */
export function runPage(projectId: number, view: { id: number; job: Job | null; spec_json?: string }) {
  const runId = view.id;
  const jobId = view.job?.id;
  let total: number | undefined;
  try {
    const steps = JSON.parse(view.spec_json ?? "null")?.steps;
    if (typeof steps === "number" && steps > 0) total = steps;
  } catch {
    total = undefined;
  }
  const records = new Map<number, Rec>();
  const lossCharts = new Map<string, uPlot>();
  let scoreChart: uPlot | null = null;
  let shownKeys: string[] = [];
  const box = $("loss-chart");
  const controls = el("div", "", "row");
  const pick = el("select") as HTMLSelectElement;
  pick.id = "smooth";
  for (const [v, t] of [["0", "raw"], ["0.6", "smoothed 0.6"], ["0.9", "smoothed 0.9"], ["0.98", "smoothed 0.98"]]) {
    const o = el("option", t) as HTMLOptionElement;
    o.value = v;
    pick.append(o);
  }
  pick.value = "0.6";
  const label = el("label", "Losses: ");
  label.append(pick);
  controls.append(label);
  box.before(controls);
  // x from 0 to the run's steps (not past its end, not only to the last point logged).
  const xScale: uPlot.Scale = { time: false, range: (_u, _lo, hi) => [0, total ?? Math.max(1, hi ?? 1)] };
  const small = (target: HTMLElement, title: string, stroke: string, data: uPlot.AlignedData) =>
    new uPlot(
      {
        title,
        width: Math.max(240, (box.clientWidth || 480) / 2 - 8),
        height: 160,
        scales: { x: xScale },
        axes: [{}, { size: 56 }],
        legend: { show: false },
        series: [{ label: "step" }, { label: title, stroke }],
      },
      data,
      target,
    );
  const draw = () => {
    const all = [...records.values()].sort((a, b) => a.line - b.line);
    const train = all.filter((r) => r.kind === "train");
    const evals = all.filter((r) => r.kind === "eval");
    const keys = lossKeys(train);
    const w = Number(pick.value);
    const xs = train.map((r) => r.step + 1);
    if (keys.join() !== shownKeys.join()) {
      shownKeys = keys;
      for (const c of lossCharts.values()) c.destroy();
      lossCharts.clear();
      box.replaceChildren();
      box.classList.add("multiples");
      keys.forEach((k, i) => {
        const cell = el("div");
        cell.dataset.loss = k;
        box.append(cell);
        lossCharts.set(k, small(cell, k, PALETTE[i % 8], [xs, smooth(train.map((r) => r[k] as number), w)]));
      });
    } else {
      for (const k of keys) lossCharts.get(k)!.setData([xs, smooth(train.map((r) => r[k] as number), w)]);
    }
    const scoreData: uPlot.AlignedData = [evals.map((r) => r.step), evals.map(score)];
    if (!scoreChart) {
      const series = [{ label: "score", stroke: PALETTE[0], points: { show: true } }];
      scoreChart = chart($("score-chart"), "evaluation score", series, scoreData, "step", xScale);
    } else scoreChart.setData(scoreData);
    box.dataset.points = String(train.length);
    box.dataset.series = String(keys.length);
    box.dataset.xmax = String(total ?? "");
    $("score-chart").dataset.points = String(evals.length);
  };
  pick.addEventListener("change", () => {
    shownKeys = [];
    draw();
  });
  // The state line, the evaluations table and the actions are the server's rendering,
  // fetched again when the run's job changes state, when it logs an evaluation, or when an
  // evaluation's job ends; progress ticks are drawn in place.
  const parts = partsRefresher(() => {});
  inPlaceForms(parts.soon);
  const statuses = new Map<number, string>();
  // The state line is the server's while the job is over ("done · 122.7 s training, 33.7 s
  // evaluating"); only a live job's progress is drawn here.
  const live = (j: Job) => ["queued", "running"].includes(j.status.toLowerCase());
  subscribe(projectId, `?run=${runId}`, {
    snapshot(s) {
      records.clear();
      for (const r of s.metrics?.records ?? []) records.set(r.line, r);
      for (const j of s.jobs) statuses.set(j.id, j.status);
      const job = s.jobs.find((j) => j.id === jobId);
      if (job && live(job)) $("run-state").textContent = jobText(job);
      draw();
    },
    metrics(m) {
      if (m.run_id !== runId) return;
      if (m.reset) records.clear();
      for (const r of m.records) records.set(r.line, r);
      if (m.records.some((r) => r.kind === "eval")) parts.soon();
      draw();
    },
    job(j) {
      const before = statuses.get(j.id);
      statuses.set(j.id, j.status);
      if (j.id === jobId && before === j.status && live(j)) $("run-state").textContent = jobText(j);
      else if (before !== j.status) parts.soon();
    },
    run(r) {
      if (r.id === runId) parts.soon();
    },
  });
}

// ---- the project page ----------------------------------------------------------------------

/** The dashboard: jobs and runs change in place; every run's score against steps; the
 * label-value curve (held-out accuracy and policy score against labels per reward version). */
export function projectPage(projectId: number) {
  const runs = new Map<number, RunBrief>();
  let versions: Version[] = [];
  let relabels = new Map<number, number>();
  const drawCompare = () => {
    const withEvals = [...runs.values()].filter((r) => (r.evals ?? []).length > 0).sort((a, b) => a.id - b.id);
    const box = $("compare-chart");
    if (!withEvals.length) {
      box.textContent = "Scores appear here as runs evaluate.";
      return;
    }
    const tables = withEvals.map((r) => [r.evals!.map((e) => e.step), r.evals!.map(score)] as uPlot.AlignedData);
    const data = tables.length === 1 ? tables[0] : uPlot.join(tables);
    chart(box, "score vs step (normalized where the environment has references)",
      withEvals.map((r, i) => ({ label: `${r.id} ${r.algo}`, stroke: PALETTE[i % 8], spanGaps: true, points: { show: true } })), data);
    box.dataset.runs = String(withEvals.length);
  };
  const drawCurve = () => {
    const box = $("label-curve");
    if (!versions.length) {
      box.textContent = "The curve appears once a reward version is trained.";
      return;
    }
    const vs = [...versions].sort((a, b) => a.labels - b.labels);
    // A policy's score per reward version: the best last-score of the runs trained on it.
    const best = new Map<number, number>();
    for (const r of runs.values()) {
      const v = r.relabel_id !== null ? relabels.get(r.relabel_id) : undefined;
      const last = r.summary?.last;
      const s = last ? (typeof last.normalized_score_mean === "number" ? last.normalized_score_mean : last.return_mean) : null;
      if (v !== undefined && typeof s === "number") best.set(v, Math.max(best.get(v) ?? -Infinity, s));
    }
    const data: uPlot.AlignedData = [
      vs.map((v) => v.labels),
      vs.map((v) => (v.heldout_accuracy === null || (v.heldout_pairs ?? 0) < MIN_HELDOUT ? null : 100 * v.heldout_accuracy)),
      vs.map((v) => best.get(v.id) ?? null),
    ];
    // Accuracy (a percentage of a few held-out pairs) and policy score (normalized points)
    // are different quantities: each has its own axis, accuracy's on the right, 0-100.
    box.replaceChildren();
    new uPlot(
      {
        title: "do more labels still help?",
        width: Math.max(320, box.clientWidth || 480),
        height: 240,
        scales: { x: { time: false }, acc: { range: [0, 100] }, score: {} },
        axes: [
          { label: "crowd labels" },
          { scale: "score", label: "policy score" },
          { scale: "acc", side: 1, label: "held-out accuracy %", grid: { show: false } },
        ],
        series: [
          { label: "crowd labels" },
          { label: "held-out accuracy %", scale: "acc", stroke: PALETTE[1], points: { show: true }, spanGaps: true },
          { label: "policy score", scale: "score", stroke: PALETTE[0], points: { show: true }, spanGaps: true },
        ],
      },
      data,
      box,
    );
    box.dataset.axes = "2";
    const few = vs.filter((v) => v.heldout_accuracy !== null && (v.heldout_pairs ?? 0) < MIN_HELDOUT).length;
    if (few) box.append(el("p", `${few} version${few > 1 ? "s" : ""} with fewer than ${MIN_HELDOUT} held-out pairs: accuracy not plotted (see the Reward section's table).`, "muted"));
    box.dataset.points = String(vs.length);
  };
  // The tables and counts are the server's own rendering of the page (its `data-part`
  // elements), fetched again whenever the feed says something they show has changed: one
  // source for the first render and every update, rows kept in the server's order.
  const parts = partsRefresher(estimate);
  inPlaceForms(parts.soon);
  sectionTabs();
  // Compare needs two runs: with fewer ticked the button says so where it is (it opened a
  // bare 422 page).
  document.getElementById("compare-form")?.addEventListener("submit", (ev) => {
    const form = ev.currentTarget as HTMLFormElement;
    const ticked = [...form.elements].filter((e) => e instanceof HTMLInputElement && e.name === "run" && e.checked).length;
    if (ticked >= 2) return;
    ev.preventDefault();
    let out = form.querySelector<HTMLElement>("output.result");
    if (!out) {
      out = el("output", "", "result error");
      form.querySelector("button")?.after(out);
    }
    out.textContent = `Tick two or more runs to compare (${ticked} ticked).`;
  });
  const form = document.getElementById("run-form");
  form?.addEventListener("input", estimate);
  form?.addEventListener("change", estimate);
  estimate();
  const effective = effectiveDefaults(projectId);
  form?.addEventListener("input", (e) => {
    const name = (e.target as HTMLInputElement).name;
    if (name === "steps" || name === "algo") effective();
  });
  form?.addEventListener("change", effective);
  const statusOf = new Map<number, string>();
  const jobRow = (j: Job) => {
    const before = statusOf.get(j.id);
    statusOf.set(j.id, j.status);
    // Progress ticks are drawn in place; a new job or a new state re-renders the tables.
    if (before !== j.status) parts.soon();
    const tr = document.querySelector(`#jobs tr[data-job="${j.id}"]`);
    const cell = tr?.querySelector(".job-status");
    if (cell) cell.textContent = jobText(j);
    // A queued run's cell is the server's ("queued · 2 jobs ahead; ..."), re-rendered above.
    const runRow = document.querySelector(`#runs tr[data-job="${j.id}"] .run-status`);
    if (runRow && j.status.toLowerCase() !== "queued") runRow.textContent = jobText(j);
  };
  subscribe(projectId, "", {
    snapshot(s) {
      runs.clear();
      for (const r of s.runs) runs.set(r.id, r);
      versions = s.reward_versions;
      relabels = new Map(s.relabels.map((r) => [r.id, r.reward_version_id]));
      // Whatever happened between the page's render and this snapshot (or a reconnect).
      statusOf.clear();
      for (const j of s.jobs) statusOf.set(j.id, j.status);
      parts.soon();
      drawCompare();
      drawCurve();
    },
    job: jobRow,
    run(r) {
      const old = runs.get(r.id);
      runs.set(r.id, { ...r, evals: old?.evals ?? [] });
      parts.soon();
      drawCurve();
    },
    labels() {
      parts.soon();
    },
    metrics(m) {
      const r = runs.get(m.run_id);
      if (!r) return;
      if (m.reset) r.evals = [];
      const evals = m.records.filter((x) => x.kind === "eval");
      if (evals.length) {
        r.evals = [...(r.evals ?? []), ...evals].filter((x, i, all) => all.findIndex((y) => y.line === x.line) === i);
        drawCompare();
      }
    },
    reward_version(v) {
      versions = [...versions.filter((x) => x.id !== v.id), v];
      parts.soon();
      drawCurve();
    },
  });
}

/** Re-renders the page's `data-part` elements from a fresh GET of the page: at most one
 * request in flight and one a second, a part holding the keyboard focus (a field being
 * typed in) left until it loses it, a select the researcher changed keeping its choice
 * where the choice still exists. `body[data-parts]` counts the refreshes (the browser test reads it). */
function partsRefresher(after: () => void) {
  document.addEventListener("change", (e) => {
    if (e.target instanceof HTMLSelectElement && e.target.dataset.part) e.target.dataset.touched = "1";
  });
  let timer: number | undefined;
  let busy = false;
  let again = false;
  let last = 0;
  const refresh = async () => {
    timer = undefined;
    if (busy) {
      again = true;
      return;
    }
    busy = true;
    last = Date.now();
    try {
      const res = await fetch(location.pathname, { credentials: "same-origin", headers: { accept: "text/html" } });
      if (!res.ok) throw new Error(`${res.status} reloading the page's tables`);
      const fresh = new DOMParser().parseFromString(await res.text(), "text/html");
      let deferred = false;
      for (const el of fresh.querySelectorAll<HTMLElement>("[data-part]")) {
        const here = document.querySelector<HTMLElement>(`[data-part="${el.dataset.part}"]`);
        if (!here || here.innerHTML === el.innerHTML) continue;
        if (here.contains(document.activeElement) && document.activeElement !== document.body) {
          deferred = true;
          continue;
        }
        // A choice the researcher made is kept; an untouched select follows the server's
        // default (the newest relabel, say, once one exists).
        const chosen = here instanceof HTMLSelectElement && here.dataset.touched ? here.value : null;
        // Boxes ticked (runs to compare) stay ticked.
        const ticked = [...here.querySelectorAll<HTMLInputElement>("input[type=checkbox]:checked")].map(
          (c) => `${c.name}=${c.value}`,
        );
        // A form's answer shown beside its button (a row's Evaluate, say) outlives the
        // re-render while the form is still there.
        const answers = [...here.querySelectorAll<HTMLElement>("form output.result")].map(
          (o) => [o.closest("form")?.getAttribute("action"), o] as const,
        );
        here.innerHTML = el.innerHTML;
        for (const [action, o] of answers) {
          const f = action ? here.querySelector(`form[action="${CSS.escape(action)}"]`) : null;
          f?.append(o);
        }
        for (const c of here.querySelectorAll<HTMLInputElement>("input[type=checkbox]")) {
          if (ticked.includes(`${c.name}=${c.value}`)) c.checked = true;
        }
        if (here instanceof HTMLSelectElement && chosen !== null && [...here.options].some((o) => o.value === chosen)) {
          here.value = chosen;
        }
      }
      after();
      document.body.dataset.parts = String(Number(document.body.dataset.parts ?? 0) + 1);
      if (deferred) {
        document.addEventListener("focusout", () => soon(), { once: true });
      }
    } catch (e) {
      // The next event tries again.
      console.warn(e);
    } finally {
      busy = false;
      if (again) {
        again = false;
        soon();
      }
    }
  };
  const soon = () => {
    if (timer !== undefined) return;
    timer = window.setTimeout(refresh, Math.max(150, 1000 - (Date.now() - last)));
  };
  return { soon };
}

/** Keeps the run form's config defaults those of the learner and steps chosen now: some
 * follow the steps (the `episodes` preset scales schedules to them and floors the target
 * constants of short runs: EMA 0.995 from step 1000 becomes 0.9898 from step 8 at 400 steps).
 * The placeholders (what an empty field trains with) are refetched from the server, shown to
 * 4 significant digits, and a field whose default moved says so beside it. */
function effectiveDefaults(projectId: number) {
  let timer: number | undefined;
  let asked = "";
  const round = (v: unknown) => {
    if (typeof v !== "number" || Number.isInteger(v)) return typeof v === "string" ? v : JSON.stringify(v);
    return String(Number(v.toPrecision(4)));
  };
  const update = async () => {
    const form = document.getElementById("run-form");
    const algo = form?.querySelector<HTMLSelectElement>('select[name="algo"]')?.value;
    const steps = form?.querySelector<HTMLInputElement>('input[name="steps"]')?.value.trim() ?? "";
    const box = form?.querySelector<HTMLElement>(`details.config[data-algo="${algo}"]`);
    if (!algo || !box || `${algo}/${steps}` === asked) return;
    asked = `${algo}/${steps}`;
    const res = await fetch(`/api/v1/projects/${projectId}/run-defaults?algo=${algo}&steps=${encodeURIComponent(steps)}`, {
      credentials: "same-origin",
    });
    if (!res.ok) return; // the steps are refused at launch, with the reason
    const { config } = (await res.json()) as { config: Record<string, unknown> };
    for (const label of box.querySelectorAll<HTMLElement>("label[data-field]")) {
      const name = label.dataset.field!;
      if (!(name in config)) continue;
      const now = round(config[name]);
      const input = label.querySelector<HTMLInputElement>("input");
      const option = label.querySelector<HTMLOptionElement>("option[data-default]");
      const first = (label.dataset.first ??= input?.placeholder ?? option?.textContent ?? "");
      if (input) input.placeholder = now;
      if (option) option.textContent = `default (${now})`;
      const note = label.querySelector<HTMLElement>("small.effective")!;
      const moved = (input ? first : first.replace(/^default \((.*)\)$/, "$1")) !== now;
      note.hidden = !moved;
      note.textContent = moved ? `for ${steps || "the default"} steps: ${now} (${first} at the default steps)` : "";
      label.classList.toggle("derived", moved);
    }
    box.dataset.steps = steps;
  };
  return () => {
    window.clearTimeout(timer);
    timer = window.setTimeout(() => void update().catch(console.warn), 250);
  };
}

/** The run form's time estimate for the learner and steps chosen now, at the pace the server
 * measured for that learner here (the newest finished run's seconds per step). */
function estimate() {
  const form = document.getElementById("run-form");
  const algo = form?.querySelector<HTMLSelectElement>('select[name="algo"]')?.value;
  const typed = Number(form?.querySelector<HTMLInputElement>('input[name="steps"]')?.value || NaN);
  // Only the chosen learner's config fields are shown (without a script, all of them are).
  for (const d of form?.querySelectorAll<HTMLElement>("details.config[data-algo]") ?? []) d.hidden = d.dataset.algo !== algo;
  for (const span of document.querySelectorAll<HTMLElement>("#run-estimate [data-algo]")) {
    span.hidden = span.dataset.algo !== algo;
    if (span.hidden || span.dataset.pace === undefined) continue;
    const steps = Number.isFinite(typed) && typed > 0 ? typed : Number(span.dataset.steps);
    const pace = Number(span.dataset.pace);
    span.textContent = `Time: about ${duration(pace * steps)} for ${steps} steps, at the pace of run ${span.dataset.run} ${span.dataset.where ?? "here"} (${pace.toFixed(3)} s a step with its evaluations).`;
  }
}

/** Seconds as a person reads them (as the server writes them). */
function duration(s: number): string {
  if (s < 90) return `${s.toFixed(0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(0)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}
