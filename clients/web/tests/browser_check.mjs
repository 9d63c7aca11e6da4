// The one harness of the viewer's browser checks: headless Chromium (Debian's /usr/bin/chromium,
// or BODYCAP_CHROMIUM) through playwright-core in a throw-away profile.  runCheck(result, body)
// opens a page (page errors go into result.errors), awaits body(page), and whatever happens
// closes the browser, removes its profile, prints result as one JSON line and exits 0 when
// result.ok is true.  A check must never leave the browser or its profile directory behind.
import { chromium } from 'playwright-core';
import { mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

export async function runCheck(result, body) {
  const executablePath = process.env.BODYCAP_CHROMIUM || '/usr/bin/chromium';
  const profile = mkdtempSync(join(tmpdir(), 'bodycap-chromium-'));
  result.errors = result.errors || [];
  let context;
  try {
    context = await chromium.launchPersistentContext(profile, {
      executablePath, headless: true, viewport: { width: 1600, height: 900 },
      args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
             '--disable-background-networking', '--disable-component-update', '--disable-sync'],
    });
    const page = await context.newPage();
    page.on('pageerror', (err) => result.errors.push(`pageerror: ${err.message}`));
    await body(page);
  } catch (err) {
    result.ok = false;
    result.errors.push(`check failed: ${err.message}`);
  } finally {
    if (context) await context.close().catch(() => {});
    rmSync(profile, { recursive: true, force: true });
  }
  console.log(JSON.stringify(result));
  process.exit(result.ok ? 0 : 1);
}
