// The annotator page: two segments drawn on canvases from their frames, on one shared
// timeline (play/pause, scrub, speed, loop), answered with keys or buttons; the next pair is
// fetched while this one plays; a submit is retried with the same idempotency key until the
// server acknowledges it, so a flaky network never loses or duplicates a label.

import { type Shape, drawScene, preload } from "./draw";
import { $, HttpError, api } from "./util";

interface SegmentView {
  view: [number, number, number, number];
  /** Per step, when the camera follows the robot. */
  views?: [number, number, number, number][];
  background: Shape[];
  frames: Shape[][];
}

interface ShownPair {
  pair_id: number;
  lease_id: number;
  practice: boolean;
  expires_ms: number;
  left: SegmentView;
  right: SegmentView;
}

interface Progress {
  done: number;
  skipped: number;
  practice_done: number;
  practice_total: number;
  completion_code: string | null;
}

interface Next {
  pair: ShownPair | null;
  progress: Progress;
}

interface Submitted {
  label_id: number;
  y: number | null;
  late: boolean;
  replayed: boolean;
  undo_until_ms: number;
  feedback: { correct: boolean; expected: "left" | "right" | "equal" } | null;
}

type Choice = "left" | "right" | "equal" | "skip";

const STEP_MS = 50; // one dataset step per 50 ms at 1x, as the MCAP rollouts
const meta = (name: string) => document.querySelector<HTMLMetaElement>(`meta[name="${name}"]`)?.content ?? "";
const projectId = Number(meta("project"));

const canvases = { left: $<HTMLCanvasElement>("left"), right: $<HTMLCanvasElement>("right") };
const playBtn = $<HTMLButtonElement>("play");
const scrub = $<HTMLInputElement>("scrub");
const speedSel = $<HTMLSelectElement>("speed");
const loopBox = $<HTMLInputElement>("loop");
const stepLabel = $<HTMLSpanElement>("step");
const statusEl = $<HTMLParagraphElement>("status");
const progressEl = $<HTMLParagraphElement>("progress");
const feedbackEl = $<HTMLParagraphElement>("feedback");
const skipBox = $<HTMLDivElement>("skip-box");
const undoBtn = $<HTMLButtonElement>("btn-undo");

let current: ShownPair | null = null;
let queued: Promise<Next> | null = null;
let shownAt = 0;
let t = 0; // timeline position in steps
let playing = true;
let lastTick = 0;
let busy = false;
let lastLabel: { id: number; until: number; practice: boolean; skip: boolean } | null = null;
/** Counts the practice feedbacks shown: a timer hides only its own. */
let feedbackShown = 0;

function newKey(): string {
  if (typeof crypto !== "undefined" && "randomUUID" in crypto) return crypto.randomUUID();
  return `${Date.now().toString(36)}-${Math.random().toString(36).slice(2)}-${Math.random().toString(36).slice(2)}`;
}

// ---- drawing -------------------------------------------------------------------------------

function draw(canvas: HTMLCanvasElement, seg: SegmentView, step: number) {
  const k = Math.min(step, seg.frames.length - 1);
  const frame = seg.frames[k] ?? [];
  // A robot followed along the floor gives every frame its own view.
  drawScene(canvas, seg.views?.[k] ?? seg.view, seg.background, frame);
}

function steps(): number {
  if (!current) return 0;
  return Math.max(current.left.frames.length, current.right.frames.length);
}

function render() {
  if (!current) return;
  const step = Math.floor(t);
  draw(canvases.left, current.left, step);
  draw(canvases.right, current.right, step);
  scrub.value = String(step);
  stepLabel.textContent = `step ${step + 1} / ${steps()}`;
  document.body.dataset.step = String(step);
}

function tick(now: number) {
  if (current && playing) {
    const dt = lastTick ? now - lastTick : 0;
    t += (dt / STEP_MS) * Number(speedSel.value);
    const n = steps();
    if (t >= n) {
      if (loopBox.checked) t = t % n;
      else {
        t = n - 1;
        setPlaying(false);
      }
    }
    render();
  }
  lastTick = now;
  requestAnimationFrame(tick);
}

function setPlaying(p: boolean) {
  playing = p;
  playBtn.textContent = p ? "Pause" : "Play";
}

// ---- work ----------------------------------------------------------------------------------

function show(p: ShownPair | null, progress?: Progress) {
  if (p) for (const seg of [p.left, p.right]) preload([seg.background, ...seg.frames]);
  current = p;
  t = 0;
  shownAt = performance.now();
  if (progress) showProgress(progress);
  if (!p) {
    document.body.dataset.pairId = "";
    const code = progress?.completion_code;
    statusEl.textContent = code
      ? `All done, thank you! Your completion code: ${code}`
      : "No pairs are waiting right now. Come back later.";
    for (const c of Object.values(canvases)) c.getContext("2d")?.clearRect(0, 0, c.width, c.height);
    return;
  }
  document.body.dataset.pairId = String(p.pair_id);
  scrub.max = String(steps() - 1);
  statusEl.textContent = p.practice ? "Practice pair: you will see the expected answer." : "Which clip is better?";
  setPlaying(true);
  render();
  // Prefetch the next pair while this one plays.
  queued = api<Next>("POST", `/api/v1/projects/${projectId}/next`, { exclude: [p.pair_id] });
  queued.catch(() => {
    queued = null;
  });
}

let lastProgress: Progress | null = null;
const emptyProgress: Progress = { done: 0, skipped: 0, practice_done: 0, practice_total: 0, completion_code: null };

function showProgressExact(p: Progress) {
  lastProgress = null;
  showProgress(p);
}

// A prefetched pair's progress was computed before the answers given since; counts only grow
// between undos, so the larger of the local and the server's count is the current one.
function showProgress(p: Progress) {
  if (lastProgress && p.done <= lastProgress.done) {
    // An older count: keep the newer one whole (its skips with it).
    p = { ...p, done: lastProgress.done, skipped: lastProgress.skipped, practice_done: Math.max(p.practice_done, lastProgress.practice_done) };
  } else if (lastProgress) {
    p = { ...p, practice_done: Math.max(p.practice_done, lastProgress.practice_done) };
  }
  lastProgress = p;
  const practice = p.practice_total > 0 ? ` · practice ${Math.min(p.practice_done, p.practice_total)}/${p.practice_total}` : "";
  // Labeled and skipped apart: a skip is an answer, not a label.
  const skipped = p.skipped > 0 ? ` · ${p.skipped} skipped` : "";
  progressEl.textContent = `${p.done - p.skipped} labeled${skipped}${practice}`;
}

async function advance() {
  let next: Next | null = null;
  if (queued) {
    try {
      next = await queued;
    } catch {
      next = null;
    }
    queued = null;
  }
  if (!next || (next.pair && next.pair.pair_id === current?.pair_id)) {
    next = await api<Next>("POST", `/api/v1/projects/${projectId}/next`, { exclude: [] });
  }
  show(next.pair, next.progress);
}

async function submit(choice: Choice, reason?: string) {
  if (!current || busy) return;
  busy = true;
  const body = {
    pair_id: current.pair_id,
    choice,
    skip_reason: reason ?? null,
    response_ms: Math.round(performance.now() - shownAt),
    idempotency_key: newKey(),
  };
  statusEl.textContent = "Saving…";
  try {
    let res: Submitted | null = null;
    for (let attempt = 0; res === null; attempt++) {
      try {
        res = await api<Submitted>("POST", "/api/v1/labels", body);
      } catch (e) {
        // A 4xx is final (the message says why); anything else is retried with the same key.
        if (e instanceof HttpError && e.status >= 400 && e.status < 500) throw e;
        if (attempt >= 8) throw e;
        statusEl.textContent = "Connection problem, retrying…";
        await new Promise((r) => setTimeout(r, Math.min(8000, 250 * 2 ** attempt)));
      }
    }
    const skip = choice === "skip";
    lastLabel = { id: res.label_id, until: res.undo_until_ms, practice: current.practice, skip };
    if (lastProgress && !res.replayed) {
      const key = current.practice ? "practice_done" : "done";
      const skipped = lastProgress.skipped + (skip && !current.practice ? 1 : 0);
      showProgress({ ...lastProgress, [key]: lastProgress[key] + 1, skipped });
    }
    undoBtn.disabled = false;
    setTimeout(() => {
      if (lastLabel && Date.now() >= lastLabel.until) undoBtn.disabled = true;
    }, Math.max(0, res.undo_until_ms - Date.now()) + 50);
    // A practice pair's feedback stays a few seconds over the next pair, which comes at once:
    // waiting on it (0.9 s, busy) swallowed the keys pressed meanwhile (issue 38: 2 of 5).
    if (res.feedback) {
      const word = { left: "left better", right: "right better", equal: "equally good" }[res.feedback.expected];
      feedbackEl.hidden = false;
      feedbackEl.textContent = `Practice pair you just answered: ${res.feedback.correct ? "correct!" : `expected ${word}.`}`;
      feedbackEl.dataset.correct = String(res.feedback.correct);
      const mine = ++feedbackShown;
      setTimeout(() => {
        if (feedbackShown === mine) feedbackEl.hidden = true;
      }, 4000);
    } else {
      feedbackEl.hidden = true;
    }
    await advance();
  } catch (e) {
    if (e instanceof HttpError && e.status === 409) {
      // The pair is no longer this page's to answer (labeled in another tab, its lease gone):
      // say why and move on, rather than answering every key with the same refusal.
      queued = null;
      try {
        await advance();
        statusEl.textContent = `Not saved: ${e.message}. Here is the next pair.`;
      } catch (e2) {
        statusEl.textContent = `Not saved: ${e.message}; the next pair did not load: ${(e2 as Error).message}`;
      }
    } else {
      statusEl.textContent = `Not saved: ${(e as Error).message}`;
    }
  } finally {
    busy = false;
  }
}

async function undo() {
  if (!lastLabel || busy || Date.now() > lastLabel.until) return;
  busy = true;
  try {
    const p = await api<ShownPair>("POST", `/api/v1/labels/${lastLabel.id}/undo`);
    if (lastProgress) {
      const key = lastLabel.practice ? "practice_done" : "done";
      // Set, not merged: an undo is the one time a count goes down.
      const skipped = lastProgress.skipped - (lastLabel.skip && !lastLabel.practice ? 1 : 0);
      lastProgress = { ...lastProgress, [key]: Math.max(0, lastProgress[key] - 1), skipped: Math.max(0, skipped) };
      showProgressExact(lastProgress);
    }
    lastLabel = null;
    undoBtn.disabled = true;
    // The pair that was on screen comes back right after this one (still leased to us; the
    // prefetched one stays leased too and is handed out again by the server later).
    const onScreen = current;
    show(p);
    if (onScreen) queued = Promise.resolve({ pair: onScreen, progress: lastProgress ?? emptyProgress });
    statusEl.textContent = "Label taken back: answer this pair again.";
  } catch (e) {
    statusEl.textContent = `Undo failed: ${(e as Error).message}`;
  } finally {
    busy = false;
  }
}

function openSkip() {
  if (!current) return;
  skipBox.hidden = false;
  skipBox.querySelector<HTMLButtonElement>("button")?.focus();
}

// ---- controls ------------------------------------------------------------------------------

playBtn.addEventListener("click", () => setPlaying(!playing));
scrub.addEventListener("input", () => {
  t = Number(scrub.value);
  setPlaying(false);
  render();
});
for (const b of document.querySelectorAll<HTMLButtonElement>("button[data-choice]")) {
  b.addEventListener("click", () => submit(b.dataset.choice as Choice));
}
$<HTMLButtonElement>("btn-skip").addEventListener("click", openSkip);
undoBtn.addEventListener("click", undo);
for (const b of skipBox.querySelectorAll<HTMLButtonElement>("button[data-reason]")) {
  b.addEventListener("click", () => {
    skipBox.hidden = true;
    if (b.dataset.reason !== "cancel") submit("skip", b.dataset.reason);
  });
}

document.addEventListener("keydown", (e) => {
  if (e.ctrlKey || e.metaKey || e.altKey) return;
  const target = e.target as HTMLElement | null;
  if (target && ["INPUT", "TEXTAREA", "SELECT"].includes(target.tagName) && target !== scrub) return;
  if (!skipBox.hidden) {
    // 1-3 pick a reason, Escape cancels.
    const reasons = [...skipBox.querySelectorAll<HTMLButtonElement>("button[data-reason]")];
    const pick = reasons[Number(e.key) - 1];
    if (e.key === "Escape") skipBox.hidden = true;
    else if (pick && pick.dataset.reason !== "cancel") {
      e.preventDefault();
      skipBox.hidden = true;
      submit("skip", pick.dataset.reason);
    }
    return;
  }
  const key = e.key.length === 1 ? e.key.toLowerCase() : e.key;
  const actions: Record<string, () => void> = {
    ArrowLeft: () => submit("left"),
    ArrowRight: () => submit("right"),
    ArrowDown: () => submit("equal"),
    e: () => submit("equal"),
    s: openSkip,
    " ": () => setPlaying(!playing),
    u: undo,
  };
  const act = actions[key];
  if (act) {
    e.preventDefault();
    act();
  }
});

advance().catch((e) => {
  statusEl.textContent = `Could not load work: ${(e as Error).message}`;
});
requestAnimationFrame(tick);
