// Drive the built viewer in headless Chromium (the browser_check.mjs harness) on a walking suit:
// once its frames carry a root from foot contacts, the drawn pelvis follows the frame's pelvis
// across the ground (≥ 1 m); with "keep centred" ticked it is drawn over the origin while the
// frames' pelvis keeps travelling.  Prints one JSON line; exit 0 when all hold.
// Usage: node tests/translation_check.mjs URL SUIT SCREENSHOT.png
import { runCheck } from './browser_check.mjs';

const [url, suit = 's1', screenshot = 'translation.png'] = process.argv.slice(2);
const result = { url, suit, errors: [] };

// the newest frame's pelvis, where it was drawn, and the card's note on the root
function state(s) {
  const b = window.bodycap;
  const note = document.querySelector(`section[data-suit="${s}"] .root-note`)?.textContent || '';
  return { root: b.roots[s] || null, drawn: b.drawn[s] || null, note };
}

const horizontal = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1]);

await runCheck(result, async (page) => {
  page.on('console', (msg) => { if (msg.type() === 'error') result.errors.push(`console: ${msg.text()}`); });
  const response = await page.goto(url, { waitUntil: 'load', timeout: 20000 });
  result.pageStatus = response ? response.status() : null;
  await page.waitForFunction((s) => {
    const b = window.bodycap;
    const note = document.querySelector(`section[data-suit="${s}"] .root-note`)?.textContent || '';
    return b.roots[s] && note.includes('foot contacts');
  }, suit, { timeout: 60000, polling: 100 });
  const start = await page.evaluate(state, suit);
  result.note = start.note;
  await page.waitForFunction(([s, r0]) => {
    const r = window.bodycap.roots[s];
    return r && Math.hypot(r[0] - r0[0], r[1] - r0[1]) >= 1.0;
  }, [suit, start.root], { timeout: 40000, polling: 100 });
  const followed = await page.evaluate(state, suit);
  result.followTravelM = horizontal(followed.root, start.root);
  result.followDrawnOffsetM = horizontal(followed.drawn, followed.root);  // follow: drawn where the frame says

  await page.locator(`section[data-suit="${suit}"] input.keep-centred`).check();
  const before = await page.evaluate(state, suit);
  await page.waitForFunction(([s, r0]) => {
    const r = window.bodycap.roots[s];
    return r && Math.hypot(r[0] - r0[0], r[1] - r0[1]) >= 0.5;
  }, [suit, before.root], { timeout: 30000, polling: 100 });
  const centred = await page.evaluate(state, suit);
  result.centredTravelM = horizontal(centred.root, before.root);
  result.centredDrawnFromOriginM = Math.hypot(centred.drawn[0], centred.drawn[1]);
  await page.screenshot({ path: screenshot });
  result.screenshot = screenshot;
  result.ok = result.pageStatus === 200 && result.followTravelM >= 1.0 && result.followDrawnOffsetM < 1e-6 &&
              result.centredTravelM >= 0.5 && result.centredDrawnFromOriginM < 1e-6 && result.errors.length === 0;
});
