// Drive the built viewer in headless Chromium (Debian's /usr/bin/chromium) with playwright-core:
// the page loads, the skeleton canvas draws non-blank pixels that change as the suit moves, and
// a calibration click reaches the API.  Prints one JSON line with the findings; exit 0 when all
// hold.  Usage: node tests/viewer_check.mjs URL SUIT SCREENSHOT.png
// It must never leave the browser or its profile directory behind.
import { runCheck } from './browser_check.mjs';

const [url, suit = 's1', screenshot = 'viewer.png'] = process.argv.slice(2);
const result = { url, suit, errors: [] };

function sampleCanvas(id) {
  const source = document.getElementById(id);
  if (!source || !source.width) return null;
  const copy = document.createElement('canvas');
  copy.width = source.width; copy.height = source.height;
  const ctx = copy.getContext('2d');
  ctx.drawImage(source, 0, 0);
  const data = ctx.getImageData(0, 0, copy.width, copy.height).data;
  const bg = [0x0a, 0x0e, 0x14];
  let nonBlank = 0;
  const signature = [];
  for (let i = 0; i < data.length; i += 4) {
    const diff = Math.abs(data[i] - bg[0]) + Math.abs(data[i + 1] - bg[1]) + Math.abs(data[i + 2] - bg[2]);
    if (diff > 40) nonBlank += 1;
    if ((i / 4) % 97 === 0) signature.push(data[i], data[i + 1], data[i + 2]);
  }
  return { width: copy.width, height: copy.height, nonBlank, signature };
}

await runCheck(result, async (page) => {
  // a refused calibration (409) is an answer the page shows, not a page error
  page.on('console', (msg) => {
    if (msg.type() === 'error' && !/status of 409/.test(msg.text())) result.errors.push(`console: ${msg.text()}`);
  });
  const response = await page.goto(url, { waitUntil: 'load', timeout: 20000 });
  result.pageStatus = response ? response.status() : null;
  const canvasId = `skeleton-${suit}`;
  await page.waitForFunction((s) => (window.bodycap?.frames?.[s] || 0) > 10, suit, { timeout: 20000 });
  await page.waitForTimeout(300);
  const first = await page.evaluate(sampleCanvas, canvasId);
  await page.waitForTimeout(800);
  const second = await page.evaluate(sampleCanvas, canvasId);
  result.canvas = { width: first?.width, height: first?.height,
                    nonBlankFirst: first?.nonBlank, nonBlankSecond: second?.nonBlank };
  let changed = 0;
  if (first && second) {
    for (let i = 0; i < first.signature.length; i += 1) if (first.signature[i] !== second.signature[i]) changed += 1;
  }
  result.canvas.changedSamples = changed;
  result.framesReceived = await page.evaluate((s) => window.bodycap.frames[s], suit);

  const button = page.locator(`section[data-suit="${suit}"] button[data-pose="n-pose"]`);
  const [answer] = await Promise.all([
    page.waitForResponse((r) => r.url().includes(`/api/v1/suits/${suit}/calibrate`), { timeout: 20000 }),
    button.click(),
  ]);
  result.calibrationStatus = answer.status();
  await page.waitForFunction(() => window.bodycap.calibrations.length > 0, null, { timeout: 5000 });
  result.calibrationText = await page.locator(`section[data-suit="${suit}"] .calib-result`).textContent();
  await page.waitForTimeout(500);
  await page.screenshot({ path: screenshot });
  result.screenshot = screenshot;
  result.ok = result.pageStatus === 200 && first.nonBlank > 1000 && second.nonBlank > 1000 && changed > 0 &&
              [200, 409].includes(result.calibrationStatus) && result.errors.length === 0;
});
