// Build the viewer: copy src/ and the parts of three.js it imports into dist/ (no bundler).
// It must never fetch anything: three comes from node_modules (npm install).
import { cpSync, existsSync, mkdirSync, rmSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const three = join(here, 'node_modules', 'three');
const dist = join(here, 'dist');
if (!existsSync(join(three, 'build', 'three.module.js'))) {
  console.error('three is not installed: run `npm install` in clients/web first');
  process.exit(1);
}
rmSync(dist, { recursive: true, force: true });
mkdirSync(join(dist, 'vendor', 'addons', 'controls'), { recursive: true });
cpSync(join(here, 'src'), dist, { recursive: true });
for (const file of ['three.module.js', 'three.core.js']) {
  const from = join(three, 'build', file);
  if (existsSync(from)) cpSync(from, join(dist, 'vendor', file));
}
cpSync(join(three, 'examples', 'jsm', 'controls', 'OrbitControls.js'),
       join(dist, 'vendor', 'addons', 'controls', 'OrbitControls.js'));
console.log(`web viewer built into ${dist}`);
