// The annotator page on a Gymnasium project (Chromium, playwright-core): joins through an
// invite link, waits for the pair, checks that both canvases change while the segments play
// and how much of them is drawn (a robot drawn in shapes, or a renderer's pictures), measures
// the page's frame rate while they play (requestAnimationFrame callbacks a second, against
// the same page's rate with the clips paused), and saves a screenshot `SHOT.png` into $SHOTS.
// Given a sign-in link and an evaluation, it also plays that evaluation's replay page: how
// often its canvas changed, how much is drawn, and a screenshot `SHOT-replay.png`.
// Prints JSON.
//
// usage: node tests/robot.mjs INVITE_URL SHOT [SIGNIN_URL EVALUATION_ID]
import { chromium } from "playwright-core";

const [invite, shotName, signin, evaluation] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
const errors = [];
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 900 } });
  page.on("pageerror", (e) => errors.push(e.message));
  page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
  page.on("response", (r) => r.status() >= 400 && errors.push(`${r.status()} ${r.url()}`));
  await page.goto(invite);
  await page.waitForFunction(() => document.body.dataset.pairId, null, { timeout: 30000 });
  // Per canvas: a hash of its pixels and the fraction of pixels that are not white.
  const sig = (ids) =>
    page.evaluate((ids) =>
      ids.map((id) => {
        const c = document.getElementById(id);
        const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
        let h = 0;
        let ink = 0;
        for (let i = 0; i < d.length; i += 4) {
          h = (Math.imul(h, 31) + d[i] + d[i + 1] * 7 + d[i + 2] * 13) >>> 0;
          if (d[i] < 250 || d[i + 1] < 250 || d[i + 2] < 250) ink++;
        }
        return [h, ink / (d.length / 4)];
      }),
    ids);
  const seen = [new Set(), new Set()];
  let ink = 1;
  for (let i = 0; i < 8; i++) {
    const s = await sig(["left", "right"]);
    s.forEach(([h, k], j) => {
      seen[j].add(h);
      ink = Math.min(ink, k);
    });
    await page.waitForTimeout(120);
  }
  const fps = () =>
    page.evaluate(
      () =>
        new Promise((done) => {
          let n = 0;
          const t0 = performance.now();
          const tick = () => {
            n++;
            if (performance.now() - t0 < 2000) requestAnimationFrame(tick);
            else done((n * 1000) / (performance.now() - t0));
          };
          requestAnimationFrame(tick);
        }),
    );
  const playingFps = await fps();
  if (process.env.SHOTS) await page.screenshot({ path: `${process.env.SHOTS}/${shotName}.png` });
  await page.keyboard.press(" ");
  const pausedFps = await fps();
  const out = { changes: seen.map((s) => s.size), ink, playingFps, pausedFps };
  if (evaluation) {
    await page.goto(signin);
    await page.goto(`${new URL(signin).origin}/evaluations/${evaluation}/replay`);
    await page.waitForFunction(() => document.body.dataset.firstFrameMs, null, { timeout: 30000 });
    const frames = new Set();
    let replayInk = 1;
    for (let i = 0; i < 8; i++) {
      const [[h, k]] = await sig(["replay-a"]);
      frames.add(h);
      replayInk = Math.min(replayInk, k);
      await page.waitForTimeout(120);
    }
    out.replay = { changes: frames.size, ink: replayInk };
    if (process.env.SHOTS) {
      await page.screenshot({ path: `${process.env.SHOTS}/${shotName}-replay.png`, fullPage: true });
    }
  }
  out.errors = errors;
  console.log(JSON.stringify(out));
} finally {
  await browser.close();
}
