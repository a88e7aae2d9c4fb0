// Drives the researcher's views in Chromium (playwright-core, Debian's chromium) and prints
// what it saw as JSON:
// - the run page of a run that is training: its loss chart grows, survives a reload (the
//   history comes back from the stream's snapshot) and keeps growing;
// - the replay page of an evaluation: the canvases change while playing and stop when paused,
//   the timeline cursor follows; frames per second with two episodes side by side and the time
//   to the first frame;
// - the reward-bias map: it draws, each layer and normalization redraws it, "label here"
//   queues pairs;
// - the stitching inspector with two evaluations; the project page's comparison chart and
//   label-value curve (accuracy on its own axis);
// - a finished run's home: its lineage, settings and evaluations; Evaluate from it, the new
//   evaluation's row filling in live; the comparison of the two finished runs;
// - the label browser: a pair plays in place.
// With SHOTS set, a screenshot of each page goes there.
//
// usage: node tests/views.mjs SIGNIN_URL PROJECT_ID TRAINING_RUN EVAL_A EVAL_B VERSION RUN_A RUN_B
import { chromium } from "playwright-core";

const [signin, pid, trainingRun, evalA, evalB, version, runA, runB] = process.argv.slice(2);
const shots = process.env.SHOTS;
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
const out = {};
const errors = [];
const shot = async (page, name) => {
  if (shots) await page.screenshot({ path: `${shots}/${name}.png`, fullPage: true });
};
const num = async (page, sel, attr) => Number((await page.locator(sel).getAttribute(attr)) ?? "0");
const waitFor = async (what, f, ms = 30000) => {
  const t0 = Date.now();
  for (;;) {
    const v = await f();
    if (v) return v;
    if (Date.now() - t0 > ms) throw new Error(`timed out waiting for ${what}`);
    await new Promise((r) => setTimeout(r, 100));
  }
};
const pixels = (page, id) => page.evaluate((id) => document.getElementById(id).toDataURL(), id);
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 1000 } });
  page.on("pageerror", (e) => errors.push(e.message));
  page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
  page.on("response", (r) => r.status() >= 400 && errors.push(`${r.status()} ${r.url()}`));
  await page.goto(signin);
  const base = new URL(signin).origin;

  // The run page while the run trains.
  await page.goto(`${base}/runs/${trainingRun}`);
  const points = () => num(page, "#loss-chart", "data-points");
  const p1 = await waitFor("the loss chart", async () => (await points()) || null);
  const p2 = await waitFor("the chart to grow", async () => ((await points()) > p1 ? points() : null));
  await page.reload();
  const p3 = await waitFor("the chart after a reload", async () => (await points()) || null);
  const p4 = await waitFor("the chart to grow after the reload", async () => ((await points()) > p3 ? points() : null));
  // One chart per loss, each on its own axis; smoothing changes the drawn line, not the data.
  const lossPixels = () => page.locator("#loss-chart [data-loss] canvas").first().evaluate((c) => c.toDataURL());
  const charts = await page.locator("#loss-chart [data-loss]").count();
  await page.selectOption("#smooth", "0.98");
  await page.waitForTimeout(200);
  const smoothed = await lossPixels();
  await page.selectOption("#smooth", "0");
  await page.waitForTimeout(200);
  const raw = await lossPixels();
  out.run = {
    p1, p2, p3, p4, series: await num(page, "#loss-chart", "data-series"), charts,
    xmax: await page.locator("#loss-chart").getAttribute("data-xmax"),
    smoothingRedraws: smoothed !== raw,
    state: await page.locator("#run-state").textContent(),
  };
  await shot(page, "run-training");

  // A finished run's home: every evaluation in one table; Evaluate from the page, and the
  // new row fills in without a reload once its job ends.
  await page.goto(`${base}/runs/${runA}`);
  const rowsOf = (when) => page.locator(`#evaluations tr`).filter({ hasText: when }).count();
  const before = { training: await rowsOf("in training"), demand: await rowsOf("on demand") };
  await page.fill('#evaluate-form input[name="episodes"]', "1");
  await page.fill('#evaluate-form input[name="seed"]', "9");
  await page.click("#evaluate-form button");
  await page.waitForURL(`**/runs/${runA}*`);
  await page.evaluate(() => (window.__stay = 1));
  const filled = await waitFor("the new evaluation's score", async () => {
    const rows = page.locator("#evaluations tr").filter({ hasText: "on demand" });
    const n = await rows.count();
    if (n <= before.demand) return null;
    const t = (await rows.nth(n - 1).textContent()) ?? "";
    return t.includes("running") ? null : t;
  }, 60000);
  out.home = {
    before,
    filled,
    stayed: await page.evaluate(() => window.__stay === 1),
    settings: await page.locator("#settings tr").count(),
    lineage: (await page.locator("#lineage").textContent()) ?? "",
    downloads: await page.locator("#downloads a").count(),
  };
  await shot(page, "run");

  // The two finished runs side by side: only what differs.
  await page.goto(`${base}/projects/${pid}/compare?run=${runA}&run=${runB}`);
  out.compare = {
    fields: await page.locator("#compare tr[data-field]").evaluateAll((rows) => rows.map((r) => r.dataset.field)),
    results: await page.locator("#compare tr.result").count(),
  };
  await shot(page, "compare");

  // The label browser: a pair plays in place.
  await page.goto(`${base}/projects/${pid}/labels`);
  const listed = await page.locator("#label-table tr[data-pair]").count();
  await page.locator("#label-table button.play").first().click();
  const s1 = await waitFor("the pair to play", async () => (await page.locator("#pair-player").getAttribute("data-step")) ?? null);
  const pa = await pixels(page, "play-a");
  await page.waitForTimeout(400);
  const s2 = await page.locator("#pair-player").getAttribute("data-step");
  // "play" on the last row: the player is in view there too (it sat at the top of the page,
  // out of sight of a lower row, issue 38).
  await page.locator("#label-table button.play").last().scrollIntoViewIfNeeded();
  await page.locator("#label-table button.play").last().click();
  await page.waitForTimeout(300);
  const player = await page.locator("#pair-player").boundingBox();
  const lastInView = !!player && player.y >= 0 && player.y + 100 <= page.viewportSize().height;
  out.labels = { listed, playing: s1 !== s2 && (await pixels(page, "play-a")) !== pa, status: await page.locator("#play-status").textContent(), lastInView };
  await shot(page, "labels");

  // The replay page, two runs' episodes side by side.
  await page.goto(`${base}/evaluations/${evalA}/replay`);
  await waitFor("the first frame", () => page.locator("body[data-first-frame-ms]").count());
  const firstFrameMs = Number(await page.locator("body").getAttribute("data-first-frame-ms"));
  const twoShown = !(await page.locator("#replay-b").isHidden());
  const a1 = await pixels(page, "replay-a");
  const c1 = await num(page, "#timeline", "data-cursor-x");
  const f1 = await num(page, "body", "data-frames");
  const t0 = Date.now();
  await page.waitForTimeout(1500);
  const fps = ((await num(page, "body", "data-frames")) - f1) / ((Date.now() - t0) / 1000);
  const a2 = await pixels(page, "replay-a");
  const c2 = await num(page, "#timeline", "data-cursor-x");
  await page.keyboard.press("Space");
  const playing = await page.locator("body").getAttribute("data-playing");
  const a3 = await pixels(page, "replay-a");
  const c3 = await num(page, "#timeline", "data-cursor-x");
  await page.waitForTimeout(600);
  const a4 = await pixels(page, "replay-a");
  const c4 = await num(page, "#timeline", "data-cursor-x");
  await page.keyboard.press("ArrowRight");
  const c5 = await num(page, "#timeline", "data-cursor-x");
  out.replay = {
    firstFrameMs, twoShown, fps,
    changedWhilePlaying: a1 !== a2, cursorMoved: c2 !== c1,
    playingAfterSpace: playing, stillWhenPaused: a3 === a4 && c3 === c4, stepKeyMovesCursor: c5 > c4,
    readout: await page.locator("#timeline").getAttribute("data-readout"),
  };
  await shot(page, "replay");

  // The reward-bias map and "label here".
  await page.goto(`${base}/reward-versions/${version}/map`);
  await waitFor("the map", () => num(page, "#map", "data-drawn"));
  const m1 = await pixels(page, "map");
  const layers = {};
  for (const [layer, norm] of [["std", "ensemble"], ["bias", "ensemble"], ["mean", "none"], ["mean", "mean-then-normalize"]]) {
    await page.selectOption("#layer", layer);
    await page.selectOption("#norm", norm);
    layers[`${layer}/${norm}`] = (await pixels(page, "map")) !== m1;
  }
  await shot(page, "map");
  await page.click("#label-here");
  const added = await waitFor("label here", async () => Number((await page.locator("#map-status").getAttribute("data-added")) ?? 0) || null);
  out.map = { layers, added, legend: await page.locator("#map-legend").textContent() };

  // The stitching inspector with two evaluations.
  await page.goto(`${base}/projects/${pid}/stitching?evaluations=${evalA},${evalB}`);
  await waitFor("the paths", () => num(page, "#stitch", "data-runs"));
  out.stitching = { runs: await num(page, "#stitch", "data-runs"), paths: await num(page, "#stitch", "data-paths") };
  await shot(page, "stitching");

  // The project page: every run's scores, the label-value curve.
  await page.goto(`${base}/projects/${pid}`);
  await waitFor("the comparison chart", () => num(page, "#compare-chart", "data-runs"));
  out.project = {
    compared: await num(page, "#compare-chart", "data-runs"),
    curve: await num(page, "#label-curve", "data-points"),
    curveAxes: await num(page, "#label-curve", "data-axes"),
  };
  if (shots) await page.locator("#view").screenshot({ path: `${shots}/project.png` });
  // Cancel the training run from its row, then watch it end without a reload: the row says
  // so, with no ETA and no Cancel left (issue 25).
  await page.locator('nav.tabs a[data-tab="runs"]').click();
  const row = page.locator(`#runs tr[data-run="${trainingRun}"]`);
  await row.locator('form[action$="/cancel"] button').click();
  // The status cell changes in place at the job event; the row's actions come with the
  // tables' re-render a moment later (live.ts: `parts.soon()`), so both are waited for.
  let cancelForms = -1;
  const ended = await waitFor("the cancelled run's row without its Cancel", async () => {
    const t = ((await row.locator(".run-status").textContent()) ?? "").trim();
    cancelForms = await row.locator('form[action$="/cancel"]').count();
    return t.startsWith("cancelled") && cancelForms === 0 ? t : null;
  }, 60000).catch(async () => ((await row.locator(".run-status").textContent()) ?? "").trim());
  out.cancel = { status: ended, cancelForms };
  out.errors = errors;
  console.log(JSON.stringify(out));
  await browser.close();
} catch (e) {
  console.error(`browser test: ${e.stack ?? e}\nerrors: ${errors.join("\n")}\nso far: ${JSON.stringify(out)}`);
  await browser.close();
  process.exit(1);
}
