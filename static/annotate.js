// src/annotate.ts
var STEP_MS = 50;
var meta = (name) => document.querySelector(`meta[name="${name}"]`)?.content ?? "";
var csrf = meta("csrf");
var projectId = Number(meta("project"));
var $ = (id) => document.getElementById(id);
var canvases = { left: $("left"), right: $("right") };
var playBtn = $("play");
var scrub = $("scrub");
var speedSel = $("speed");
var loopBox = $("loop");
var stepLabel = $("step");
var statusEl = $("status");
var progressEl = $("progress");
var feedbackEl = $("feedback");
var skipBox = $("skip-box");
var undoBtn = $("btn-undo");
var current = null;
var queued = null;
var shownAt = 0;
var t = 0;
var playing = true;
var lastTick = 0;
var busy = false;
var lastLabel = null;
var HttpError = class extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
};
async function api(method, path, body) {
  const res = await fetch(path, {
    method,
    headers: { "content-type": "application/json", "x-csrf-token": csrf },
    body: body === void 0 ? void 0 : JSON.stringify(body),
    credentials: "same-origin"
  });
  const text = await res.text();
  if (!res.ok) {
    let msg = text;
    try {
      msg = JSON.parse(text).error ?? text;
    } catch {
    }
    throw new HttpError(res.status, msg);
  }
  return JSON.parse(text);
}
function newKey() {
  if (typeof crypto !== "undefined" && "randomUUID" in crypto) return crypto.randomUUID();
  return `${Date.now().toString(36)}-${Math.random().toString(36).slice(2)}-${Math.random().toString(36).slice(2)}`;
}
function draw(canvas, seg, step) {
  const ctx = canvas.getContext("2d");
  if (!ctx) return;
  const [x0, y0, x1, y1] = seg.view;
  const w = canvas.width;
  const h = canvas.height;
  const scale = Math.min(w / (x1 - x0), h / (y1 - y0));
  const ox = (w - scale * (x1 - x0)) / 2;
  const oy = (h - scale * (y1 - y0)) / 2;
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, w, h);
  ctx.setTransform(scale, 0, 0, -scale, ox - scale * x0, h - oy + scale * y0);
  const frame = seg.frames[Math.min(step, seg.frames.length - 1)] ?? [];
  for (const s of seg.background) shape(ctx, s);
  for (const s of frame) shape(ctx, s);
}
function shape(ctx, s) {
  ctx.fillStyle = s.color;
  ctx.strokeStyle = s.color;
  ctx.lineCap = "round";
  ctx.lineJoin = "round";
  switch (s.kind) {
    case "line":
      ctx.lineWidth = s.width;
      ctx.beginPath();
      ctx.moveTo(...s.from);
      ctx.lineTo(...s.to);
      ctx.stroke();
      break;
    case "circle":
      ctx.beginPath();
      ctx.arc(s.center[0], s.center[1], s.radius, 0, 2 * Math.PI);
      ctx.fill();
      break;
    case "capsule":
      ctx.lineWidth = 2 * s.radius;
      ctx.beginPath();
      ctx.moveTo(...s.from);
      ctx.lineTo(...s.to);
      ctx.stroke();
      break;
    case "polygon":
      if (s.points.length < 3) break;
      ctx.beginPath();
      ctx.moveTo(...s.points[0]);
      for (const p of s.points.slice(1)) ctx.lineTo(...p);
      ctx.closePath();
      ctx.fill();
      break;
    case "polyline":
      if (s.points.length < 2) break;
      ctx.lineWidth = s.width;
      ctx.beginPath();
      ctx.moveTo(...s.points[0]);
      for (const p of s.points.slice(1)) ctx.lineTo(...p);
      ctx.stroke();
      break;
  }
}
function steps() {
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
function tick(now) {
  if (current && playing) {
    const dt = lastTick ? now - lastTick : 0;
    t += dt / STEP_MS * Number(speedSel.value);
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
function setPlaying(p) {
  playing = p;
  playBtn.textContent = p ? "Pause" : "Play";
}
function show(p, progress) {
  current = p;
  t = 0;
  shownAt = performance.now();
  if (progress) showProgress(progress);
  if (!p) {
    document.body.dataset.pairId = "";
    const code = progress?.completion_code;
    statusEl.textContent = code ? `All done, thank you! Your completion code: ${code}` : "No pairs are waiting right now. Come back later.";
    for (const c of Object.values(canvases)) c.getContext("2d")?.clearRect(0, 0, c.width, c.height);
    return;
  }
  document.body.dataset.pairId = String(p.pair_id);
  scrub.max = String(steps() - 1);
  statusEl.textContent = p.practice ? "Practice pair: you will see the expected answer." : "Which clip is better?";
  setPlaying(true);
  render();
  queued = api("POST", `/api/v1/projects/${projectId}/next`, { exclude: [p.pair_id] });
  queued.catch(() => {
    queued = null;
  });
}
var lastProgress = null;
var emptyProgress = { done: 0, practice_done: 0, practice_total: 0, completion_code: null };
function showProgressExact(p) {
  lastProgress = null;
  showProgress(p);
}
function showProgress(p) {
  if (lastProgress) {
    p = { ...p, done: Math.max(p.done, lastProgress.done), practice_done: Math.max(p.practice_done, lastProgress.practice_done) };
  }
  lastProgress = p;
  const practice = p.practice_total > 0 ? ` \xB7 practice ${Math.min(p.practice_done, p.practice_total)}/${p.practice_total}` : "";
  progressEl.textContent = `${p.done} labeled${practice}`;
}
async function advance() {
  let next = null;
  if (queued) {
    try {
      next = await queued;
    } catch {
      next = null;
    }
    queued = null;
  }
  if (!next || next.pair && next.pair.pair_id === current?.pair_id) {
    next = await api("POST", `/api/v1/projects/${projectId}/next`, { exclude: [] });
  }
  show(next.pair, next.progress);
}
async function submit(choice, reason) {
  if (!current || busy) return;
  busy = true;
  const body = {
    pair_id: current.pair_id,
    choice,
    skip_reason: reason ?? null,
    response_ms: Math.round(performance.now() - shownAt),
    idempotency_key: newKey()
  };
  statusEl.textContent = "Saving\u2026";
  try {
    let res = null;
    for (let attempt = 0; res === null; attempt++) {
      try {
        res = await api("POST", "/api/v1/labels", body);
      } catch (e) {
        if (e instanceof HttpError && e.status >= 400 && e.status < 500) throw e;
        if (attempt >= 8) throw e;
        statusEl.textContent = "Connection problem, retrying\u2026";
        await new Promise((r) => setTimeout(r, Math.min(8e3, 250 * 2 ** attempt)));
      }
    }
    lastLabel = { id: res.label_id, until: res.undo_until_ms, practice: current.practice };
    if (lastProgress && !res.replayed) {
      const key = current.practice ? "practice_done" : "done";
      showProgress({ ...lastProgress, [key]: lastProgress[key] + 1 });
    }
    undoBtn.disabled = false;
    setTimeout(() => {
      if (lastLabel && Date.now() >= lastLabel.until) undoBtn.disabled = true;
    }, Math.max(0, res.undo_until_ms - Date.now()) + 50);
    if (res.feedback) {
      const word = { left: "left better", right: "right better", equal: "equally good" }[res.feedback.expected];
      feedbackEl.hidden = false;
      feedbackEl.textContent = res.feedback.correct ? "Correct!" : `Expected: ${word}.`;
      feedbackEl.dataset.correct = String(res.feedback.correct);
      await new Promise((r) => setTimeout(r, 900));
      feedbackEl.hidden = true;
    }
    await advance();
  } catch (e) {
    statusEl.textContent = `Not saved: ${e.message}`;
  } finally {
    busy = false;
  }
}
async function undo() {
  if (!lastLabel || busy || Date.now() > lastLabel.until) return;
  busy = true;
  try {
    const p = await api("POST", `/api/v1/labels/${lastLabel.id}/undo`);
    if (lastProgress) {
      const key = lastLabel.practice ? "practice_done" : "done";
      lastProgress = { ...lastProgress, [key]: Math.max(0, lastProgress[key] - 1) };
      showProgressExact(lastProgress);
    }
    lastLabel = null;
    undoBtn.disabled = true;
    const onScreen = current;
    show(p);
    if (onScreen) queued = Promise.resolve({ pair: onScreen, progress: lastProgress ?? emptyProgress });
    statusEl.textContent = "Label taken back: answer this pair again.";
  } catch (e) {
    statusEl.textContent = `Undo failed: ${e.message}`;
  } finally {
    busy = false;
  }
}
function openSkip() {
  if (!current) return;
  skipBox.hidden = false;
  skipBox.querySelector("button")?.focus();
}
playBtn.addEventListener("click", () => setPlaying(!playing));
scrub.addEventListener("input", () => {
  t = Number(scrub.value);
  setPlaying(false);
  render();
});
for (const b of document.querySelectorAll("button[data-choice]")) {
  b.addEventListener("click", () => submit(b.dataset.choice));
}
$("btn-skip").addEventListener("click", openSkip);
undoBtn.addEventListener("click", undo);
for (const b of skipBox.querySelectorAll("button[data-reason]")) {
  b.addEventListener("click", () => {
    skipBox.hidden = true;
    if (b.dataset.reason !== "cancel") submit("skip", b.dataset.reason);
  });
}
document.addEventListener("keydown", (e) => {
  if (e.ctrlKey || e.metaKey || e.altKey) return;
  const target = e.target;
  if (target && ["INPUT", "TEXTAREA", "SELECT"].includes(target.tagName) && target !== scrub) return;
  if (!skipBox.hidden) {
    const reasons = [...skipBox.querySelectorAll("button[data-reason]")];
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
  const actions = {
    ArrowLeft: () => submit("left"),
    ArrowRight: () => submit("right"),
    ArrowDown: () => submit("equal"),
    e: () => submit("equal"),
    s: openSkip,
    " ": () => setPlaying(!playing),
    u: undo
  };
  const act = actions[key];
  if (act) {
    e.preventDefault();
    act();
  }
});
advance().catch((e) => {
  statusEl.textContent = `Could not load work: ${e.message}`;
});
requestAnimationFrame(tick);
