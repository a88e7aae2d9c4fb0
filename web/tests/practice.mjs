// Answers practice pairs by keyboard as fast as the page allows (issue 38: their feedback
// flashed for 0.9 s while the page ignored keys, and 2 of 5 presses were lost). For each of
// N presses of ← it waits only until the next pair is shown, and prints one JSON object: how
// long each new pair took to appear after its key, and the feedback line each answer left.
//
// usage: node tests/practice.mjs INVITE_URL N
import { chromium } from "playwright-core";

const [invite, n] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 1000 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(e.message));
  await page.goto(invite);
  await page.waitForFunction(() => document.body.dataset.pairId, null, { timeout: 15000 });
  const presses = [];
  for (let i = 0; i < Number(n); i++) {
    const before = await page.evaluate(() => document.body.dataset.pairId);
    const t0 = Date.now();
    await page.keyboard.press("ArrowLeft");
    await page.waitForFunction((b) => document.body.dataset.pairId !== b, before, { timeout: 10000 });
    const ms = Date.now() - t0;
    const feedback = await page.locator("#feedback").evaluate((e) => (e.hidden ? null : e.textContent));
    presses.push({ ms, feedback });
  }
  const progress = (await page.locator("#progress").textContent())?.trim();
  console.log(JSON.stringify({ presses, progress, errors }));
  await browser.close();
} catch (e) {
  console.error(`browser test: ${e.stack ?? e}`);
  await browser.close();
  process.exit(1);
}
