// Drives the annotator page in Chromium (playwright-core, Debian's chromium): joins through an
// invite link, checks that both canvases' pixels change while the segments play (and stop
// when paused), labels pairs with the keyboard and with a button, skips one with S and a
// reason key, takes one back with U, and
// prints what it answered as JSON for the Rust test to compare with the database.
//
// usage: node tests/annotate.mjs INVITE_URL [PAIRS]
import { chromium } from "playwright-core";

const [invite, pairsArg] = process.argv.slice(2);
const total = Number(pairsArg ?? 12);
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
  // One context (one cookie jar): a second tab later is the same worker.
  const context = await browser.newContext({ viewport: { width: 1200, height: 1000 } });
  const page = await context.newPage();
  page.on("pageerror", (e) => console.error(`page error: ${e.message}`));
  await page.goto(invite);
  const pairId = () => page.evaluate(() => document.body.dataset.pairId ?? "");
  await page.waitForFunction(() => document.body.dataset.pairId, null, { timeout: 15000 });

  // A hash of each canvas's pixels.
  const sig = () =>
    page.evaluate(() =>
      ["left", "right"].map((id) => {
        const c = document.getElementById(id);
        const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
        let h = 0;
        for (let i = 0; i < d.length; i += 4) h = (Math.imul(h, 31) + d[i] + d[i + 1] * 7 + d[i + 2] * 13) >>> 0;
        return h;
      }),
    );
  const distinct = async (n, gapMs) => {
    const seen = [new Set(), new Set()];
    for (let i = 0; i < n; i++) {
      const s = await sig();
      seen[0].add(s[0]);
      seen[1].add(s[1]);
      await page.waitForTimeout(gapMs);
    }
    return [seen[0].size, seen[1].size];
  };
  const playing = await distinct(8, 150);
  if (playing[0] < 2 || playing[1] < 2) await fail(`canvases did not change while playing: ${playing}`);
  await page.keyboard.press(" ");
  await page.waitForTimeout(100);
  const paused = await distinct(4, 120);
  if (paused[0] !== 1 || paused[1] !== 1) await fail(`canvases changed while paused: ${paused}`);
  await page.keyboard.press(" ");

  const answers = [];
  const answer = async (how, choice) => {
    const before = await pairId();
    if (how === "button") await page.click(`#btn-${choice}`);
    else await page.keyboard.press(how);
    answers.push({ pair_id: Number(before), choice, how });
    await page.waitForFunction((b) => document.body.dataset.pairId !== b, before, { timeout: 15000 });
  };
  await answer("ArrowLeft", "left");
  await answer("ArrowRight", "right");
  await answer("e", "equal");
  // U takes the last label back and shows its pair again; answer it anew.
  const undone = answers[answers.length - 1].pair_id;
  const shownNow = await pairId();
  await page.keyboard.press("u");
  await page.waitForFunction((p) => document.body.dataset.pairId === String(p), undone, { timeout: 15000 });
  answers.pop();
  await answer("ArrowDown", "equal");
  if ((await pairId()) !== shownNow) await fail("after the undo, the pair that was on screen should come back");
  await answer("button", "right");
  // S opens the reasons, 2 picks "both fail".
  {
    const before = await pairId();
    await page.keyboard.press("s");
    await page.waitForSelector("#skip-box:not([hidden])");
    await page.keyboard.press("2");
    answers.push({ pair_id: Number(before), choice: "skip", how: "s 2", reason: "both fail" });
    await page.waitForFunction((b) => document.body.dataset.pairId !== b, before, { timeout: 15000 });
  }
  while (answers.length < total) await answer(answers.length % 2 ? "ArrowLeft" : "ArrowRight", answers.length % 2 ? "left" : "right");
  const progress = await page.textContent("#progress");
  // Issue 37: the same worker in a second tab labels the pair this tab shows; a key here
  // must then move on to the next pair, saying why, not answer every key with the refusal.
  const second = await context.newPage();
  await second.goto(page.url());
  await second.waitForFunction(() => document.body.dataset.pairId, null, { timeout: 15000 });
  const shared = await pairId();
  const other = await second.evaluate(() => document.body.dataset.pairId);
  if (other !== shared) await fail(`the second tab shows pair ${other}, this one ${shared}: one worker's open pair`);
  await second.keyboard.press("ArrowLeft");
  await second.waitForFunction((b) => document.body.dataset.pairId !== b, shared, { timeout: 15000 });
  answers.push({ pair_id: Number(shared), choice: "left", how: "second tab" });
  await page.keyboard.press("ArrowRight");
  await page.waitForFunction((b) => document.body.dataset.pairId !== b, shared, { timeout: 15000 });
  const moved = await page.textContent("#status");
  if (!/already labeled/.test(moved ?? "")) await fail(`the first tab moved on without saying why: ${moved}`);
  await second.close();
  console.log(JSON.stringify({ answers, undone, playing, paused, progress, moved }));
  await browser.close();
} catch (e) {
  await fail(e.stack ?? String(e));
}
