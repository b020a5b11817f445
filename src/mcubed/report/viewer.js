// The report's 3D viewer: voxels, ellipsoids of each stage and the skeleton
// over time. Reads the JSON in #mcubed-data (mcubed.report.data.viewer_data);
// exposes window.mcubedViewer for scripts and tests.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const data = JSON.parse(document.getElementById('mcubed-data').textContent);

function decode(text, Type) {
  const bin = atob(text);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}

const T = data.frames;
const J = data.names.length;
const joints = decode(data.joints, Float32Array); // [T, J, 3]
const colour = (b) => new THREE.Color(b >= 0 && b < data.palette.length ? data.palette[b] : '#888888');

const wrap = document.getElementById('canvas-wrap');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(wrap.clientWidth, wrap.clientHeight);
wrap.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color('#f4f4f2');
scene.add(new THREE.HemisphereLight('#ffffff', '#666666', 2.0));
const sun = new THREE.DirectionalLight('#ffffff', 1.5);
sun.position.set(1, 2, 3);
scene.add(sun);

// Frame the subject: the box of every joint over the whole sequence.
const box = new THREE.Box3();
const v = new THREE.Vector3();
for (let i = 0; i < T * J; i++) box.expandByPoint(v.fromArray(joints, 3 * i));
const centre = box.getCenter(new THREE.Vector3());
const extent = Math.max(box.getSize(new THREE.Vector3()).length(), 20 * data.voxelSize);
const camera = new THREE.PerspectiveCamera(40, wrap.clientWidth / wrap.clientHeight, extent / 100, extent * 100);
// In front of the subject, a little to its left and above (Y is up).
const forward = new THREE.Vector3().fromArray(data.forward).setY(0).normalize();
const left = new THREE.Vector3(0, 1, 0).cross(forward);
camera.position.copy(centre).addScaledVector(forward, 1.4 * extent).addScaledVector(left, 0.5 * extent)
  .add(new THREE.Vector3(0, 0.35 * extent, 0));
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.copy(centre);
controls.update();
const grid = new THREE.GridHelper(2 * extent, 20, '#bbbbbb', '#dddddd');
grid.position.set(centre.x, box.min.y, centre.z);
scene.add(grid);

// Voxels: all frames in one buffer; each frame is a draw range.
let voxels = null;
const starts = [0];
if (data.voxels) {
  const ijk = decode(data.voxels.ijk, Int16Array);
  const body = decode(data.voxels.body, Int16Array);
  const [L, o] = [data.voxels.linear, data.voxels.offset];
  const n = body.length;
  const pos = new Float32Array(3 * n);
  const col = new Float32Array(3 * n);
  for (let i = 0; i < n; i++) {
    const [a, b, c] = [ijk[3 * i], ijk[3 * i + 1], ijk[3 * i + 2]];
    for (let r = 0; r < 3; r++) pos[3 * i + r] = L[r][0] * a + L[r][1] * b + L[r][2] * c + o[r];
    colour(body[i]).toArray(col, 3 * i);
  }
  for (const c of data.voxels.counts) starts.push(starts[starts.length - 1] + c);
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(pos, 3));
  geometry.setAttribute('color', new THREE.BufferAttribute(col, 3));
  voxels = new THREE.Points(geometry, new THREE.PointsMaterial({ size: 1.2 * data.voxelSize, vertexColors: true }));
  scene.add(voxels);
}

// Ellipsoids of every stage, one instanced mesh each; the selected one is shown.
const sphere = new THREE.SphereGeometry(1, 20, 14);
const stages = data.stages.map((s, k) => {
  const mesh = new THREE.InstancedMesh(sphere, new THREE.MeshLambertMaterial({
    transparent: true, opacity: 0.45, depthWrite: false }), s.count);
  s.body.forEach((b, i) => mesh.setColorAt(i, colour(b)));
  mesh.visible = k === 0;
  mesh.frustumCulled = false;
  scene.add(mesh);
  return { mesh, values: decode(s.data, Float32Array), count: s.count };
});

// Skeleton: a sphere per joint and a line per bone, drawn over everything.
const jointMesh = new THREE.InstancedMesh(new THREE.SphereGeometry(1.6 * data.voxelSize, 12, 8),
  new THREE.MeshBasicMaterial({ color: '#111111', depthTest: false }), J);
jointMesh.renderOrder = 2;
jointMesh.frustumCulled = false;
scene.add(jointMesh);
const bonePositions = new Float32Array(6 * Math.max(J - 1, 1));
const boneGeometry = new THREE.BufferGeometry();
boneGeometry.setAttribute('position', new THREE.BufferAttribute(bonePositions, 3));
const bones = new THREE.LineSegments(boneGeometry, new THREE.LineBasicMaterial({ color: '#d62728', depthTest: false }));
bones.renderOrder = 3;
bones.frustumCulled = false;
scene.add(bones);

const slider = document.getElementById('frame');
const label = document.getElementById('time');
const m = new THREE.Matrix4();
const q = new THREE.Quaternion();
const s3 = new THREE.Vector3();
let frame = 0;

function setFrame(t) {
  frame = Math.max(0, Math.min(T - 1, Math.round(t)));
  const base = 3 * J * frame;
  for (let j = 0; j < J; j++) jointMesh.setMatrixAt(j, m.makeTranslation(joints[base + 3 * j],
    joints[base + 3 * j + 1], joints[base + 3 * j + 2]));
  jointMesh.instanceMatrix.needsUpdate = true;
  let k = 0;
  for (let j = 1; j < J; j++) {
    const p = data.parents[j];
    for (const idx of [p, j]) for (let r = 0; r < 3; r++) bonePositions[k++] = joints[base + 3 * idx + r];
  }
  boneGeometry.attributes.position.needsUpdate = true;
  for (const st of stages) {
    if (!st.mesh.visible) continue;
    for (let i = 0; i < st.count; i++) {
      const o = 10 * (frame * st.count + i);
      const e = st.values;
      q.set(e[o + 6], e[o + 7], e[o + 8], e[o + 9]);
      m.compose(v.set(e[o], e[o + 1], e[o + 2]), q, s3.set(e[o + 3], e[o + 4], e[o + 5]));
      st.mesh.setMatrixAt(i, m);
    }
    st.mesh.instanceMatrix.needsUpdate = true;
  }
  if (voxels) voxels.geometry.setDrawRange(starts[frame], starts[frame + 1] - starts[frame]);
  slider.value = String(frame);
  label.textContent = `frame ${frame + 1} / ${T}, ${(frame / data.fps).toFixed(2)} s`;
}

let playing = true;
let clock = performance.now();
let position = 0;
const play = document.getElementById('play');
play.addEventListener('click', () => {
  playing = !playing;
  play.textContent = playing ? 'Pause' : 'Play';
  clock = performance.now();
  position = frame;
});
slider.max = String(T - 1);
slider.addEventListener('input', () => {
  setFrame(Number(slider.value));
  position = frame;
});
const stageSelect = document.getElementById('stage');
data.stages.forEach((s, k) => stageSelect.add(new Option(`${s.name}: ${s.count} ellipsoids`, String(k))));
stageSelect.addEventListener('change', () => {
  stages.forEach((st, k) => { st.mesh.visible = String(k) === stageSelect.value && showEllipsoids.checked; });
  setFrame(frame);
});
const showVoxels = document.getElementById('show-voxels');
const showEllipsoids = document.getElementById('show-ellipsoids');
const showSkeleton = document.getElementById('show-skeleton');
if (!voxels) showVoxels.parentElement.title = 'no input given: voxels not available';
showVoxels.disabled = !voxels;
showVoxels.addEventListener('change', () => { if (voxels) voxels.visible = showVoxels.checked; });
showEllipsoids.addEventListener('change', () => stageSelect.dispatchEvent(new Event('change')));
showSkeleton.addEventListener('change', () => { jointMesh.visible = bones.visible = showSkeleton.checked; });

window.addEventListener('resize', () => {
  camera.aspect = wrap.clientWidth / wrap.clientHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(wrap.clientWidth, wrap.clientHeight);
});

function loop(now) {
  if (playing && T > 1) {
    position = (position + ((now - clock) / 1000) * data.fps) % T;
    if (Math.floor(position) !== frame) setFrame(Math.floor(position));
  }
  clock = now;
  controls.update();
  renderer.render(scene, camera);
  requestAnimationFrame(loop);
}
setFrame(0);
requestAnimationFrame(loop);

window.mcubedViewer = {
  ready: true,
  frameCount: T,
  jointCount: J,
  movingJoint: data.movingJoint,
  get frame() { return frame; },
  get playing() { return playing; },
  setFrame(t) { setFrame(t); renderer.render(scene, camera); },
  // Where the drawn skeleton has joint j now (read back from the scene).
  jointPosition(j) {
    jointMesh.getMatrixAt(j, m);
    return new THREE.Vector3().setFromMatrixPosition(m).toArray();
  },
};
