// Drives Debian's chromium (headless, WebGL on SwiftShader) through playwright-core for
// tests/ground_station.rs: opens the viewer URL, prints the page's data attributes as one
// JSON line every 300 ms, and on stdin takes `click SELECTOR`, `fill SELECTOR TEXT`,
// `goto URL`, `screenshot PATH` and `quit`.
//
//   node tests/viewer/watch.mjs URL
import { createRequire } from 'node:module';
import path from 'node:path';
import readline from 'node:readline';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const require = createRequire(path.join(here, '..', '..', '.ci', 'package.json'));
const { chromium } = require('playwright-core');

const url = process.argv[2];
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--no-sandbox', '--use-gl=angle', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
    '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update',
    '--disable-sync'],
});
const page = await browser.newPage({ viewport: { width: 1200, height: 760 } });
page.on('pageerror', (e) => console.log(JSON.stringify({ pageerror: String(e) })));
page.on('console', (m) => { if (m.type() === 'error') console.log(JSON.stringify({ console: m.text() })); });
await page.goto(url);
let busy = false;
const timer = setInterval(async () => {
  if (busy) return;
  busy = true;
  try {
    const data = await page.evaluate(() => ({ ...document.body.dataset }));
    console.log(JSON.stringify({ data }));
  } catch (e) {
    console.log(JSON.stringify({ error: String(e) }));
  } finally {
    busy = false;
  }
}, 300);
const rl = readline.createInterface({ input: process.stdin });
for await (const line of rl) {
  const [cmd, arg, ...rest] = line.trim().split(/\s+/);
  if (cmd === 'goto') {
    await page.goto(arg);
    console.log(JSON.stringify({ went: arg }));
  } else if (cmd === 'fill') {
    await page.fill(arg, rest.join(' '));
    console.log(JSON.stringify({ filled: arg }));
  } else if (cmd === 'screenshot') {
    await page.screenshot({ path: arg });
    console.log(JSON.stringify({ screenshot: arg }));
  } else if (cmd === 'click') {
    const selector = [arg, ...rest].join(' ');
    await page.click(selector);
    console.log(JSON.stringify({ clicked: selector }));
  } else if (cmd === 'quit') {
    break;
  }
}
clearInterval(timer);
// Chromium may linger on the page's open event stream: give it 10 s, then leave anyway.
await Promise.race([browser.close(), new Promise((resolve) => setTimeout(resolve, 10000))]);
process.exit(0);
