// Keeps one project page open in Chromium (playwright-core, Debian's chromium) through the
// whole loop while the test drives it from outside (issue 25): labels arrive, a reward
// version is trained, the dataset relabeled, a run launched and finished, its policy
// evaluated. The test writes one command per line on stdin; for each `expect WHAT ARG` this
// waits until the page shows it, without a reload, and prints one JSON line with what it saw
// (`ok: false` and the page's text on a timeout). `done` prints the summary and exits.
//
// What it checks, per command:
// - `labels N`: "Crowd labels" says N;
// - `version ID`: a row in the reward-versions table and an enabled relabel choice for ID;
// - `relabel ID`: a row in the relabels table, and ID offered (and chosen) in the run form's
//   data list;
// - `run ID`: the run's row; `run-done ID`: its row offers the bundle;
// - `estimate ID`: the run form's time estimate uses finished run ID's pace;
// - `evaluation ID`: the run's row links the evaluation's replay and its MCAP file.
// And throughout: the page is the one first loaded (a marker set on `window` survives), and
// the jobs table never reorders (every pair of job rows keeps its relative order).
//
// usage: node tests/live.mjs SIGNIN_URL PROJECT_ID
import { chromium } from "playwright-core";
import { createInterface } from "node:readline";

const [signin, pid] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
const errors = [];
const say = (x) => console.log(JSON.stringify(x));
const waitFor = async (f, ms = 30000) => {
  const t0 = Date.now();
  for (;;) {
    const v = await f();
    if (v) return v;
    if (Date.now() - t0 > ms) return null;
    await new Promise((r) => setTimeout(r, 100));
  }
};
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 1000 } });
  page.on("pageerror", (e) => errors.push(e.message));
  page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
  page.on("response", (r) => r.status() >= 400 && errors.push(`${r.status()} ${r.url()}`));
  let loads = 0;
  page.on("load", () => loads++);
  await page.goto(signin);
  const base = new URL(signin).origin;
  await page.goto(`${base}/projects/${pid}`);
  await waitFor(() => page.locator('body[data-live="open"]').count());
  await page.evaluate(() => (window.__sameDocument = true));
  const loadsAtStart = loads;
  const sameDocument = () => page.evaluate(() => window.__sameDocument === true);

  // The jobs table's order: every pair of rows seen together keeps its relative order.
  const order = new Map();
  let reordered = null;
  const checkOrder = async () => {
    const ids = await page.locator("#jobs tbody tr").evaluateAll((rows) => rows.map((r) => r.dataset.job));
    for (let i = 0; i < ids.length; i++) {
      for (let j = i + 1; j < ids.length; j++) {
        const key = `${ids[i]}<${ids[j]}`;
        if (order.has(`${ids[j]}<${ids[i]}`)) reordered ??= `${ids[i]} moved above ${ids[j]}: ${ids.join(",")}`;
        order.set(key, true);
      }
    }
    return ids;
  };
  const text = (sel) => page.locator(sel).first().textContent().then((t) => (t ?? "").trim()).catch(() => "");
  const checks = {
    labels: async (n) => ((await text("#label-count")) === n ? { count: n } : null),
    version: async (id) => {
      const opt = page.locator(`select[name="reward_version_id"] option[value="${id}"]`);
      const enabled = await page.locator('select[name="reward_version_id"]').isEnabled();
      const rows = await page.locator("#reward-versions tbody tr").count();
      return (await opt.count()) && enabled && rows ? { rows, option: await opt.textContent() } : null;
    },
    relabel: async (id) => {
      const row = page.locator(`#relabels tbody tr`).filter({ has: page.locator(`td:first-child`, { hasText: new RegExp(`^${id}$`) }) });
      const opt = page.locator(`#run-form select[name="relabel_id"] option[value="${id}"]`);
      const chosen = await page.locator('#run-form select[name="relabel_id"]').inputValue();
      // The new relabel is what the form now offers first (nobody chose another).
      return (await row.count()) && (await opt.count()) && chosen === id ? { option: await opt.textContent(), chosen } : null;
    },
    run: async (id) => ((await page.locator(`#runs tr[data-run="${id}"]`).count()) ? { status: await text(`#runs tr[data-run="${id}"] .run-status`) } : null),
    "run-done": async (id) => {
      const row = page.locator(`#runs tr[data-run="${id}"]`);
      const bundle = await row.locator('a[href$="/bundle"]').count();
      const status = await text(`#runs tr[data-run="${id}"] .run-status`);
      return bundle && status.startsWith("done") ? { status, bundle } : null;
    },
    // The form's time estimate: at the finished run's pace, for the steps typed; none for a
    // learner that has not run here.
    estimate: async (id) => {
      const dtr = page.locator('#run-estimate span[data-algo="dtr"]');
      if ((await dtr.getAttribute("data-run")) !== id) return null;
      // The run form is on the Runs section: its tab shows it without a load.
      await page.locator('nav.tabs a[data-tab="runs"]').click();
      const form = page.locator("#run-form");
      await form.locator('input[name="steps"]').fill("10000");
      const typed = (await dtr.textContent()).trim();
      await form.locator('input[name="steps"]').fill("");
      await form.locator('select[name="algo"]').selectOption("td3bc");
      const other = (await page.locator('#run-estimate span[data-algo="td3bc"]').textContent()).trim();
      const dtrHidden = await dtr.isHidden();
      await form.locator('select[name="algo"]').selectOption("dtr");
      return { typed, other, dtrHidden };
    },
    evaluation: async (id) => {
      const replay = await page.locator(`#runs a[href="/evaluations/${id}/replay"]`).count();
      const mcap = await page.locator(`#runs a[href="/api/v1/evaluations/${id}/download"]`).count();
      return replay && mcap ? { replay, mcap } : null;
    },
  };
  say({ ready: true });
  const lines = createInterface({ input: process.stdin });
  for await (const line of lines) {
    const [cmd, what, arg] = line.trim().split(/\s+/);
    if (cmd === "done") break;
    if (cmd !== "expect" || !checks[what]) {
      say({ what, ok: false, error: `unknown command ${line}` });
      continue;
    }
    const seen = await waitFor(async () => {
      await checkOrder();
      return checks[what](arg);
    });
    const jobs = await checkOrder();
    say({
      what, arg, ok: !!seen, seen,
      sameDocument: await sameDocument(), jobs,
      parts: Number((await page.locator("body").getAttribute("data-parts")) ?? 0),
      page: seen ? undefined : (await page.locator("main").innerText()).slice(0, 4000),
    });
  }
  if (process.env.SHOTS) await page.screenshot({ path: `${process.env.SHOTS}/project-live.png`, fullPage: true });
  lines.close();
  say({ summary: true, loads: loads - loadsAtStart, sameDocument: await sameDocument(), reordered, errors });
  await browser.close();
  process.exit(0);
} catch (e) {
  console.error(`browser test: ${e.stack ?? e}\nerrors: ${errors.join("\n")}`);
  await browser.close();
  process.exit(1);
}
