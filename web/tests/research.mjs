// Drives the researcher's side of the loop in Chromium (playwright-core, Debian's chromium):
// signs in with the one-time link, opens the project's Runs section, fills the run form (learner, data,
// steps, and a few of the DTR config fields, which start at the preset's defaults), launches,
// and reloads the page until the run's row says it is done, then prints what it saw as JSON.
//
// usage: node tests/research.mjs SIGNIN_URL PROJECT_ID
import { chromium } from "playwright-core";

const [signin, projectId] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
const fail = async (msg) => {
  console.error(`browser test: ${msg}`);
  await browser.close();
  process.exit(1);
};
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 1000 } });
  page.on("pageerror", (e) => console.error(`page error: ${e.message}`));
  await page.goto(signin);
  const base = new URL(signin).origin;
  await page.goto(`${base}/projects/${projectId}/runs`);
  const form = page.locator("#run-form");
  // The form shows the preset's defaults for this environment.
  // (an empty field takes the default its placeholder shows)
  const shownEmbed = await form.locator('input[name="dtr.embed_dim"]').getAttribute("placeholder");
  await form.locator('select[name="algo"]').selectOption("dtr");
  await form.locator('input[name="steps"]').fill("30");
  await form.locator('input[name="eval_every"]').fill("15");
  await form.locator('input[name="eval_episodes"]').fill("1");
  await form.locator('input[name="name"]').fill("from the browser");
  await form.locator('details[data-algo="dtr"] summary').click();
  const tiny = { embed_dim: 16, n_layer: 1, n_head: 2, n_inner: 32, context_len: 4, batch_size: 8, critic_hidden: 16, critic_depth: 2 };
  for (const [k, v] of Object.entries(tiny)) {
    await form.locator(`input[name="dtr.${k}"]`).fill(String(v));
  }
  const doc = await form.locator('input[name="dtr.eta_max"]').locator("xpath=..").getAttribute("title");
  await form.locator('button[type="submit"]').click();
  // Launched in place: the answer appears beside the button.
  await form.locator("output.result.ok").waitFor();
  const row = page.locator("#runs tbody tr").first();
  const t0 = Date.now();
  let status = "";
  while (Date.now() - t0 < 120000) {
    await page.reload();
    status = (await row.locator(".run-status").textContent())?.trim() ?? "";
    if (status.startsWith("done") || status.startsWith("failed") || status.startsWith("cancelled")) break;
    await page.waitForTimeout(500);
  }
  const name = (await row.locator("td.run-name").textContent())?.trim();
  const bundle = await row.locator('a[href$="/bundle"]').count();
  const last = (await row.locator("td.run-losses").textContent())?.trim();
  console.log(JSON.stringify({ status, name, bundle, last, shownEmbed, doc }));
  await browser.close();
} catch (e) {
  await fail(e.stack ?? String(e));
}
