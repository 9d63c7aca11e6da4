// Drive the built viewer in headless Chromium (Debian's /usr/bin/chromium) with playwright-core:
// the suit's card appears, a label typed and the Mark button clicked post a marker to the API,
// and the card shows the answer.  Prints one JSON line with the findings; exit 0 when the API
// answered 201 and the card says so.  Usage: node tests/mark_check.mjs URL SUIT LABEL
// It must never leave the browser or its profile directory behind.
import { runCheck } from './browser_check.mjs';

const [url, suit = 's1', label = 'mark'] = process.argv.slice(2);
const result = { url, suit, label, errors: [] };

await runCheck(result, async (page) => {
  const response = await page.goto(url, { waitUntil: 'load', timeout: 20000 });
  result.pageStatus = response ? response.status() : null;
  const card = page.locator(`section[data-suit="${suit}"]`);
  await card.waitFor({ timeout: 20000 });
  await card.locator('.mark-label').fill(label);
  const [answer] = await Promise.all([
    page.waitForResponse((r) => r.url().includes(`/api/v1/suits/${suit}/events`) && r.request().method() === 'POST',
                         { timeout: 20000 }),
    card.locator('button.mark').click(),
  ]);
  result.markStatus = answer.status();
  await page.waitForFunction(() => window.bodycap.markers.length > 0, null, { timeout: 5000 });
  result.markText = await card.locator('.mark-result').textContent();
  result.fieldAfter = await card.locator('.mark-label').inputValue();
  result.ok = result.pageStatus === 200 && result.markStatus === 201 && result.markText.includes(label) &&
              result.errors.length === 0;
});
