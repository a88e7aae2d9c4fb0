// Walks the project workspace in Chromium (playwright-core, Debian's chromium) and performs
// every action of the project and run pages (issue 38): a new invite link and its revocation,
// a label import, a retrain and a fine-tune, a relabel, a refused launch and a launch, a
// cancel, an evaluation from the runs table and one from the run page, a refused and an
// accepted settings save, a member's role. After each it checks that the page did not
// navigate: the URL is the section's, a marker set on `window` when the page was opened is
// still there, and no load event fired. It prints one JSON object: what each step saw.
//
// usage: node tests/workspace.mjs SIGNIN_URL PROJECT_ID LABELS_JSONL_PATH
import { chromium } from "playwright-core";

const [signin, pid, labelsFile] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
const errors = [];
const steps = [];
const waitFor = async (f, ms = 60000) => {
  const t0 = Date.now();
  for (;;) {
    const v = await f().catch(() => null);
    if (v) return v;
    if (Date.now() - t0 > ms) return null;
    await new Promise((r) => setTimeout(r, 100));
  }
};
let effective = null;
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  page.on("pageerror", (e) => errors.push(e.message));
  // A refused form's answer is a 4xx the browser logs; those are listed apart, by address.
  page.on("console", (m) => m.type() === "error" && !m.text().startsWith("Failed to load resource") && errors.push(m.text()));
  const refusals = [];
  // (The form's own refetch of its defaults is refused too while steps exceed the server's
  // most: it keeps the last defaults, and the launch says why.)
  page.on("response", (r) => {
    if (r.status() < 400 || new URL(r.url()).pathname.endsWith("/run-defaults")) return;
    refusals.push(`${r.request().method()} ${r.status()} ${new URL(r.url()).pathname}`);
  });
  let loads = 0;
  page.on("load", () => loads++);
  await page.goto(signin);
  const base = new URL(signin).origin;
  const open = async (path) => {
    await page.goto(`${base}${path}`);
    await waitFor(() => page.locator('body[data-live="open"]').count());
    await page.evaluate(() => (window.__marker = "set when the page was opened"));
    return loads;
  };
  let loadsAtOpen = await open(`/projects/${pid}`);
  const tab = async (name) => {
    await page.locator(`nav.tabs a[data-tab="${name}"]`).click();
    await waitFor(() => page.locator(`[data-pane="${name}"]`).isVisible());
  };
  // Sends a form by clicking `button`, waits for its answer beside the button, and records
  // what the page looked like after it.
  const act = async (name, form, button, extra = async () => ({})) => {
    const before = Number((await page.locator("body").getAttribute("data-actions")) ?? 0);
    await button.click();
    await waitFor(async () => Number((await page.locator("body").getAttribute("data-actions")) ?? 0) > before);
    const out = form.locator("output.result");
    const step = {
      name,
      url: new URL(page.url()).pathname,
      marker: await page.evaluate(() => window.__marker ?? null),
      loads: loads - loadsAtOpen,
      result: ((await out.textContent().catch(() => "")) ?? "").trim(),
      resultClass: await out.getAttribute("class").catch(() => null),
      resultInView: await out.isVisible().catch(() => false),
      ...(await extra()),
    };
    steps.push(step);
    return step;
  };
  const inView = async (loc) => {
    const b = await loc.boundingBox();
    const vp = page.viewportSize();
    return !!b && b.y >= 0 && b.y + b.height <= vp.height && (await loc.isVisible());
  };

  // Crowd: an invite link made and revoked, a label file imported.
  await tab("crowd");
  const invite = page.locator("#invite-form");
  await invite.locator('input[name="name"]').fill("batch from the browser");
  await act("invite", invite, invite.locator('button[type="submit"]'), async () => ({
    link: await invite.locator("output.result code").textContent().catch(() => null),
    row: await waitFor(() => page.locator('[data-part="invites"] tr', { hasText: "batch from the browser" }).count()),
  }));
  const revokeForm = page.locator('[data-part="invites"] tr', { hasText: "batch from the browser" }).locator("form");
  await act("revoke", revokeForm.first(), revokeForm.first().locator("button"), async () => ({
    revoked: await waitFor(() =>
      page.locator('[data-part="invites"] tr', { hasText: "batch from the browser" }).filter({ hasText: "revoked" }).count(),
    ),
  }));
  const imp = page.locator("#import-form");
  await imp.locator('input[type="file"]').setInputFiles(labelsFile);
  await act("import", imp, imp.locator('button[type="submit"]'), async () => ({
    row: await waitFor(() => page.locator("#imports tbody tr").count()),
  }));

  // Reward: a retrain, a fine-tune, a relabel; each new row appears.
  await tab("reward");
  const versionsBefore = await page.locator("#reward-versions tbody tr").count();
  const retrain = page.locator("#retrain-form");
  await act("retrain", retrain, retrain.locator('button[value="1"]'), async () => ({
    rows: await waitFor(async () => {
      const n = await page.locator("#reward-versions tbody tr").count();
      return n > versionsBefore ? n : null;
    }, 120000),
  }));
  // Nothing new since that version: the fine-tune is refused, and says why beside its button.
  await act("refused fine-tune", retrain, retrain.locator('button[value="0"]'));
  const relabelsBefore = await page.locator("#relabels tbody tr").count();
  const relabel = page.locator("#relabel-form");
  await act("relabel", relabel, relabel.locator('button[type="submit"]'), async () => ({
    rows: await waitFor(async () => {
      const n = await page.locator("#relabels tbody tr").count();
      return n > relabelsBefore ? n : null;
    }, 120000),
  }));

  // Runs: a refused launch keeps the data chosen, the inputs and shows why, in view.
  await tab("runs");
  const form = page.locator("#run-form");
  const data = form.locator('select[name="relabel_id"]');
  // Both relabels offered (the new one first), then the true reward.
  await waitFor(async () => (await data.locator("option").count()) >= 3);
  const options = await data.locator("option").evaluateAll((os) => os.map((o) => o.value));
  const olderData = options[1]; // the second newest relabel: not the default
  // The config defaults follow the steps typed: a 400-step run floors the target constants.
  await form.locator('details[data-algo="dtr"] summary').click();
  const decay = form.locator('input[name="dtr.ema_decay"]');
  const atDefault = await decay.getAttribute("placeholder");
  await form.locator('input[name="steps"]').fill("400");
  const floored = await waitFor(async () => {
    const p = await decay.getAttribute("placeholder");
    return p !== atDefault ? p : null;
  }, 10000);
  effective = {
    atDefault,
    floored,
    start: await form.locator('input[name="dtr.ema_start"]').getAttribute("placeholder"),
    note: ((await decay.locator("xpath=..").locator("small.effective").textContent()) ?? "").trim(),
    typed: await decay.inputValue(),
    otherHidden: await form.locator('details[data-algo="td3bc"]').isHidden(),
  };
  await data.selectOption(olderData);
  await form.locator('input[name="name"]').fill("refused first");
  // More steps than the server allows (the browser's own checks let it through).
  await form.locator('input[name="steps"]').fill("99999999");
  await act("refused launch", form, form.locator('button[type="submit"]'), async () => ({
    dataChosen: await data.inputValue(),
    olderData,
    steps: await form.locator('input[name="steps"]').inputValue(),
    typedName: await form.locator('input[name="name"]').inputValue(),
    error: (await page.locator("#run-form-error").textContent())?.trim(),
    errorInView: await inView(page.locator("#run-form-error")),
    dataInView: await inView(data),
    fieldError: (await form.locator(".field-error").first().textContent().catch(() => ""))?.trim(),
    stepsInvalid: await form.locator('input[name="steps"]').getAttribute("aria-invalid"),
  }));
  // Fixed and launched: a tiny DTR, trained on the data still chosen.
  await form.locator('input[name="name"]').fill("from the workspace");
  await form.locator('input[name="steps"]').fill("30");
  await form.locator('input[name="eval_every"]').fill("15");
  await form.locator('input[name="eval_episodes"]').fill("1");
  const tiny = { embed_dim: 16, n_layer: 1, n_head: 2, n_inner: 32, context_len: 4, batch_size: 8, critic_hidden: 16, critic_depth: 2 };
  for (const [k, v] of Object.entries(tiny)) await form.locator(`input[name="dtr.${k}"]`).fill(String(v));
  const launched = await act("launch", form, form.locator('button[type="submit"]'), async () => ({
    errorHidden: await page.locator("#run-form-error").isHidden(),
    row: await waitFor(() => page.locator("#runs tbody tr", { hasText: "from the workspace" }).getAttribute("data-run")),
  }));
  const runId = launched.row;
  const row = page.locator(`#runs tr[data-run="${runId}"]`);
  const finished = await waitFor(async () => ((await row.locator(".run-status").textContent()).trim().startsWith("done") ? true : null), 180000);
  // A long run, cancelled from its row.
  await form.locator('input[name="name"]').fill("to cancel");
  await form.locator('input[name="steps"]').fill("5000");
  await act("launch long", form, form.locator('button[type="submit"]'));
  const longRow = page.locator("#runs tbody tr", { hasText: "to cancel" });
  // Cancelled once it has evaluated (every 15 steps), so its row has a score to show.
  await waitFor(async () => {
    const m = ((await longRow.locator(".run-status").textContent()) ?? "").match(/(\d+)\/5000/);
    return m && Number(m[1]) >= 30 && (await longRow.locator('form[action$="/cancel"] button').count());
  }, 120000);
  const cancelForm = longRow.locator('form[action$="/cancel"]');
  await act("cancel", cancelForm, cancelForm.locator("button"), async () => ({
    status: await waitFor(async () => {
      const s = (await longRow.locator(".run-status").textContent()).trim();
      return /^(cancel|cancelled)/.test(s) ? s : null;
    }),
    // Once cancelled, its row shows the evaluations it made in training (it showed "-").
    last: await waitFor(async () => {
      const t = ((await longRow.locator("td").nth(6).textContent()) ?? "").trim();
      return t.includes("in training, step") ? t : null;
    }),
  }));
  // An evaluation from the finished run's row.
  const evalForm = row.locator('form[action$="/evaluations"]');
  await evalForm.locator('input[name="episodes"]').fill("1");
  await act("evaluate", evalForm, evalForm.locator("button"), async () => ({
    finished,
    replay: await waitFor(() => row.locator('a[href$="/replay"]').count(), 120000),
  }));

  // Settings: a refused save keeps what was typed; an accepted one shows on the Reward pane.
  await tab("settings");
  const settings = page.locator("#settings");
  await settings.locator('input[name="completion_code"]').fill("x".repeat(120));
  await settings.locator('input[name="retrain_every"]').fill("7");
  await act("refused settings", settings, settings.locator('button[type="submit"]'), async () => ({
    code: (await settings.locator('input[name="completion_code"]').inputValue()).length,
    retrain: await settings.locator('input[name="retrain_every"]').inputValue(),
    fieldError: (await settings.locator(".field-error").first().textContent().catch(() => ""))?.trim(),
  }));
  await settings.locator('input[name="completion_code"]').fill("DONE42");
  await act("settings", settings, settings.locator('button[type="submit"]'), async () => ({
    rule: await waitFor(async () => {
      const t = await page.locator('[data-part="reward-rule"]').textContent();
      return t.includes("every 7 new labels") ? t.trim() : null;
    }),
  }));
  const member = page.locator("#member-form");
  await member.locator('input[name="name"]').fill("staff");
  await member.locator('select[name="role"]').selectOption("viewer");
  await act("member", member, member.locator('button[type="submit"]'), async () => ({
    row: await waitFor(() => page.locator('[data-part="members"] tr', { hasText: "staff" }).filter({ hasText: "viewer" }).count()),
  }));
  const sections = { url: new URL(page.url()).pathname };
  // A section's address loads as itself.
  await page.reload();
  sections.reloaded = await page.locator('[data-pane="settings"]').isVisible();
  sections.runsHidden = await page.locator('[data-pane="runs"]').isHidden();

  // The run page: an evaluation asked for in place.
  loadsAtOpen = await open(`/runs/${runId}`);
  const runEval = page.locator("#evaluate-form");
  await runEval.locator('input[name="episodes"]').fill("1");
  await act("evaluate on the run page", runEval, runEval.locator("button"), async () => ({
    rows: await waitFor(async () => {
      const n = await page.locator("#evaluations tr[data-evaluation]").count();
      return n >= 2 ? n : null;
    }, 120000),
  }));
  console.log(JSON.stringify({ steps, sections, errors, refusals, effective }));
  await browser.close();
} catch (e) {
  console.error(`browser test: ${e.stack ?? e}\nsteps: ${JSON.stringify(steps)}\nerrors: ${errors.join("\n")}`);
  await browser.close();
  process.exit(1);
}
