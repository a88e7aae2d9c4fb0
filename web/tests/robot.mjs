// The annotator page on a MuJoCo project (Chromium, playwright-core): joins through an invite
// link, waits for the pair, checks that both canvases change while the hopper segments play,
// measures the page's frame rate while they play (requestAnimationFrame callbacks a second,
// against the same page's rate with the clips paused), and saves a screenshot into $SHOTS.
// Prints JSON.
//
// usage: node tests/robot.mjs INVITE_URL
import { chromium } from "playwright-core";

const [invite] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
const errors = [];
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 900 } });
  page.on("pageerror", (e) => errors.push(e.message));
  await page.goto(invite);
  await page.waitForFunction(() => document.body.dataset.pairId, null, { timeout: 30000 });
  const sig = () =>
    page.evaluate(() =>
      ["left", "right"].map((id) => {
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
    );
  const seen = [new Set(), new Set()];
  let ink = 1;
  for (let i = 0; i < 8; i++) {
    const s = await sig();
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
  if (process.env.SHOTS) await page.screenshot({ path: `${process.env.SHOTS}/hopper.png` });
  await page.keyboard.press(" ");
  const pausedFps = await fps();
  console.log(
    JSON.stringify({ changes: seen.map((s) => s.size), ink, playingFps, pausedFps, errors }),
  );
} finally {
  await browser.close();
}
