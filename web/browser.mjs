// Load mcubed's outputs in a real client: three.js in headless Chromium.
//
// Usage:
//   node browser.mjs bvh FILE.bvh [TIME ...]   BVHLoader parses it; bone world positions at each TIME (s)
//   node browser.mjs gltf FILE.glb [TIME ...]  GLTFLoader loads it, an AnimationMixer plays its clip;
//                                              joint world positions at each TIME (s)
//   node browser.mjs page FILE.html [OUT.png]  opens a page (the report) from file:// with the
//                                              network refused, pauses it and drags its timeline;
//                                              a screenshot of its canvas to OUT.png
//
// Prints one JSON object on stdout: {ok, consoleErrors, ...what the page measured}.
// Files are served from a local HTTP server on 127.0.0.1 (three.js from
// node_modules, the file's folder under /data/); nothing is fetched from outside.
// CHROMIUM (default /usr/bin/chromium) is the browser; no browser is downloaded.
import { createServer } from 'node:http';
import { readFile, writeFile } from 'node:fs/promises';
import { dirname, basename, extname, join, resolve, normalize, sep } from 'node:path';
import { fileURLToPath, pathToFileURL } from 'node:url';
import { chromium } from 'playwright-core';

const here = dirname(fileURLToPath(import.meta.url));
const [mode, file, ...rest] = process.argv.slice(2);
if (!['bvh', 'gltf', 'page'].includes(mode) || !file) {
  console.error('usage: node browser.mjs bvh|gltf|page FILE [TIME ... | OUT.png]');
  process.exit(2);
}
const dataDir = dirname(resolve(file));
const roots = { '/three/': join(here, 'node_modules', 'three'), '/data/': dataDir };
const types = {
  '.js': 'text/javascript', '.mjs': 'text/javascript', '.html': 'text/html', '.json': 'application/json',
  '.bvh': 'text/plain', '.glb': 'model/gltf-binary', '.png': 'image/png', '.svg': 'image/svg+xml',
};

const harness = `<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">{"imports": {"three": "/three/build/three.module.js",
 "three/addons/": "/three/examples/jsm/"}}</script></head><body></body></html>`;

const server = createServer(async (req, res) => {
  const url = decodeURIComponent(new URL(req.url, 'http://x').pathname);
  if (url === '/favicon.ico') { res.writeHead(204); return res.end(); }
  if (url === '/harness.html') {
    res.writeHead(200, { 'content-type': 'text/html' });
    return res.end(harness);
  }
  for (const [prefix, root] of Object.entries(roots)) {
    if (!url.startsWith(prefix)) continue;
    const path = normalize(join(root, url.slice(prefix.length)));
    if (!path.startsWith(root + sep) && path !== root) break;
    try {
      const body = await readFile(path);
      res.writeHead(200, { 'content-type': types[extname(path)] ?? 'application/octet-stream' });
      return res.end(body);
    } catch {
      break;
    }
  }
  res.writeHead(404);
  res.end();
});
await new Promise((ok) => server.listen(0, '127.0.0.1', ok));
const base = `http://127.0.0.1:${server.address().port}`;

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
    '--use-gl=angle', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
});
let out;
const consoleErrors = [];
try {
  const page = await browser.newPage({ viewport: { width: 1100, height: 800 } });
  page.on('console', (m) => { if (m.type() === 'error') consoleErrors.push(m.text()); });
  page.on('pageerror', (e) => consoleErrors.push(String(e)));
  page.on('requestfailed', (r) => consoleErrors.push(`request failed: ${r.url()}`));
  const times = rest.map(Number);
  if (mode === 'bvh') {
    await page.goto(`${base}/harness.html`);
    out = await page.evaluate(async ({ url, times }) => {
      const THREE = await import('three');
      const { BVHLoader } = await import('three/addons/loaders/BVHLoader.js');
      const text = await (await fetch(url)).text();
      const result = new BVHLoader().parse(text);
      const bones = result.skeleton.bones.filter((b) => b.name !== 'ENDSITE');
      const root = result.skeleton.bones[0];
      const group = new THREE.Group();
      group.add(root);
      const mixer = new THREE.AnimationMixer(group);
      mixer.clipAction(result.clip).play();
      const v = new THREE.Vector3();
      const positions = times.map((t) => {
        mixer.setTime(t);
        group.updateMatrixWorld(true);
        return bones.map((b) => b.getWorldPosition(v).toArray());
      });
      return { names: bones.map((b) => b.name), duration: result.clip.duration,
        tracks: result.clip.tracks.length, positions };
    }, { url: `/data/${basename(file)}`, times });
  } else if (mode === 'gltf') {
    await page.goto(`${base}/harness.html`);
    out = await page.evaluate(async ({ url, times }) => {
      const THREE = await import('three');
      const { GLTFLoader } = await import('three/addons/loaders/GLTFLoader.js');
      const gltf = await new GLTFLoader().loadAsync(url);
      let skinned = null;
      gltf.scene.traverse((o) => { if (o.isSkinnedMesh) skinned = o; });
      const mixer = new THREE.AnimationMixer(gltf.scene);
      const clip = gltf.animations[0];
      mixer.clipAction(clip).play();
      const bones = skinned.skeleton.bones;
      const count = skinned.geometry.attributes.position.count;
      const sample = Array.from({ length: 64 }, (_, i) => Math.floor((i * count) / 64));
      const v = new THREE.Vector3();
      const positions = [];
      const skinnedVertices = [];
      for (const t of times) {
        mixer.setTime(t);
        gltf.scene.updateMatrixWorld(true);
        skinned.skeleton.update();
        positions.push(bones.map((b) => b.getWorldPosition(v).toArray()));
        // Vertices as three.js's skinning deforms them (SkinnedMesh.getVertexPosition).
        skinnedVertices.push(sample.map((i) => skinned.getVertexPosition(i, v).toArray()));
      }
      return { names: bones.map((b) => b.name), animations: gltf.animations.length,
        duration: clip.duration, tracks: clip.tracks.length, vertices: count, positions,
        sample, skinnedVertices };
    }, { url: `/data/${basename(file)}`, times });
  } else {
    const shot = rest[0];
    // Offline: opened from file://, every http(s) request refused (and counted).
    await page.route(/^https?:/, (route) => { consoleErrors.push(`network request: ${route.request().url()}`); route.abort(); });
    await page.goto(pathToFileURL(resolve(file)).href);
    await page.waitForFunction(() => window.mcubedViewer && window.mcubedViewer.ready, null, { timeout: 30000 });
    out = await page.evaluate(async () => {
      // Through the page's own controls: pause, then drag the timeline.
      const viewer = window.mcubedViewer;
      if (viewer.playing) document.querySelector('#play').click();
      const slider = document.querySelector('#frame');
      const at = (t) => {
        slider.value = String(t);
        slider.dispatchEvent(new Event('input'));
        return { frame: viewer.frame, joint: viewer.jointPosition(viewer.movingJoint) };
      };
      const first = at(0);
      const last = at(viewer.frameCount - 1);
      at(Math.floor(viewer.frameCount / 2));
      return { frames: viewer.frameCount, joints: viewer.jointCount, playing: viewer.playing,
        first, last, title: document.title, images: document.images.length };
    });
    await page.waitForTimeout(300);
    if (shot) await page.locator('canvas').first().screenshot({ path: shot });
  }
  out.ok = consoleErrors.length === 0;
} catch (e) {
  out = { ok: false, error: String(e && e.stack || e) };
} finally {
  await browser.close();
  server.close();
}
console.log(JSON.stringify({ ...out, consoleErrors }));
process.exit(out.ok ? 0 : 1);
