// Screenshots of a report's viewer at given frames (the README's images).
// Usage: node screenshot.mjs REPORT.html OUT_PREFIX FRAME [FRAME ...]
// writes OUT_PREFIX<frame>.png: skeleton over voxels (ellipsoids hidden).
import { resolve } from 'node:path';
import { pathToFileURL } from 'node:url';
import { chromium } from 'playwright-core';

const [file, prefix, ...frames] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
    '--use-gl=angle', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
});
try {
  const page = await browser.newPage({ viewport: { width: 700, height: 800 } });
  await page.route(/^https?:/, (route) => route.abort());
  await page.goto(pathToFileURL(resolve(file)).href);
  await page.waitForFunction(() => window.mcubedViewer && window.mcubedViewer.ready);
  await page.evaluate(() => {
    if (window.mcubedViewer.playing) document.querySelector('#play').click();
    const box = document.querySelector('#show-ellipsoids');
    box.checked = false;
    box.dispatchEvent(new Event('change'));
  });
  for (const f of frames) {
    await page.evaluate((t) => window.mcubedViewer.setFrame(t), Number(f));
    await page.waitForTimeout(200);
    await page.locator('canvas').first().screenshot({ path: `${prefix}${f}.png` });
  }
} finally {
  await browser.close();
}
