// Measures the replay page in headless Chromium: frames per second while two episodes play
// side by side, against the bare requestAnimationFrame rate of the same page (what the
// browser allows), and the time to the first frame against fetching the same file whole.
// Prints JSON.
//
// usage: node bench/replay.mjs SIGNIN_URL EVALUATION_ID
import { chromium } from "playwright-core";

const [signin, evaluation] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-dev-shm-usage"],
  headless: true,
});
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 1000 } });
  await page.goto(signin);
  const base = new URL(signin).origin;
  // The reference: how often this browser calls requestAnimationFrame on a page that draws nothing.
  const rafFps = await page.evaluate(
    () =>
      new Promise((done) => {
        let n = 0;
        const t0 = performance.now();
        const tick = () => (performance.now() - t0 < 3000 ? (n++, requestAnimationFrame(tick)) : done(n / 3));
        requestAnimationFrame(tick);
      }),
  );
  await page.goto(`${base}/evaluations/${evaluation}/replay`);
  const eps = await page.evaluate(
    (id) => JSON.parse(document.getElementById("view").dataset.json).evaluations.find((e) => e.id === id).episodes,
    Number(evaluation),
  );
  const [a, b] = eps;
  await page.goto(`${base}/evaluations/${evaluation}/replay?a=${evaluation}:${a.episode}&b=${evaluation}:${b.episode}`);
  await page.waitForSelector("body[data-first-frame-ms]", { timeout: 60000 });
  const firstFrameMs = Number(await page.locator("body").getAttribute("data-first-frame-ms"));
  const fetchMs = await page.evaluate(async (url) => {
    const t0 = performance.now();
    await (await fetch(url)).arrayBuffer();
    return performance.now() - t0;
  }, `${base}/evaluations/${evaluation}/episodes/${a.file}`);
  const frames = async () => Number(await page.locator("body").getAttribute("data-frames"));
  const f0 = await frames();
  const t0 = Date.now();
  await page.waitForTimeout(3000);
  const fps = ((await frames()) - f0) / ((Date.now() - t0) / 1000);
  console.log(JSON.stringify({ steps: Math.min(a.steps, b.steps), fps, raf_fps: rafFps, first_frame_ms: firstFrameMs, fetch_ms: fetchMs }));
  await browser.close();
} catch (e) {
  console.error(e.stack ?? String(e));
  await browser.close();
  process.exit(1);
}
