// closecap 3D viewer: plays the animated scene (scene.glb) of a capture in the browser.
// Source of src/closecap/viz/assets/viewer.bundle.js (built by tools/build_viewer.sh with
// three.js 0.170.0, MIT). Works offline and from file:// (classic script, scene embedded).
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';

function b64ToArrayBuffer(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out.buffer;
}

function setStatus(el, fields) {
  for (const [k, v] of Object.entries(fields)) el.dataset[k] = String(v);
  el.textContent = Object.entries(fields).map(([k, v]) => `${k}: ${v}`).join(' | ');
}

function cameraGlyph(cam, size, color) {
  // A pyramid from the camera centre along its viewing axes (world frame, metres).
  const c = new THREE.Vector3(...cam.center);
  const R = cam.R; // rows = camera axes in world
  const ax = (i) => new THREE.Vector3(R[i][0], R[i][1], R[i][2]);
  const x = ax(0).multiplyScalar(size * 0.6), y = ax(1).multiplyScalar(size * 0.45);
  const z = ax(2).multiplyScalar(size);
  const corners = [[1, 1], [1, -1], [-1, -1], [-1, 1]].map(([a, b]) =>
    c.clone().add(z).add(x.clone().multiplyScalar(a)).add(y.clone().multiplyScalar(b)));
  const pts = [];
  for (const k of corners) pts.push(c, k);
  for (let i = 0; i < 4; i++) pts.push(corners[i], corners[(i + 1) % 4]);
  const geom = new THREE.BufferGeometry().setFromPoints(pts);
  return new THREE.LineSegments(geom, new THREE.LineBasicMaterial({ color }));
}

export function startViewer(container, data) {
  const status = document.getElementById('viewer-status') || document.createElement('div');
  setStatus(status, { ready: 0 });
  const width = container.clientWidth || 800, height = container.clientHeight || 500;
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(width, height);
  renderer.setClearColor(0x20242b);
  container.appendChild(renderer.domElement);

  const scene = new THREE.Scene();
  const up = new THREE.Vector3(...(data.up || [0, 0, 1])).normalize();
  const view = new THREE.PerspectiveCamera(45, width / height, 0.05, 200);
  view.up.copy(up);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 2.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  sun.position.copy(up.clone().multiplyScalar(10).add(new THREE.Vector3(3, 2, 1)));
  scene.add(sun);

  const controls = new OrbitControls(view, renderer.domElement);
  const clock = new THREE.Clock();
  let mixer = null, action = null, duration = 0, playing = true;
  const slider = document.getElementById('viewer-frame');
  const playBtn = document.getElementById('viewer-play');
  const fps = data.fps || 30;

  const loader = new GLTFLoader();
  loader.parse(b64ToArrayBuffer(data.scene_glb_b64), '', (gltf) => {
    const root = gltf.scene;
    scene.add(root);
    let meshes = 0;
    root.traverse((o) => { if (o.isMesh) { meshes++; o.frustumCulled = false; } });
    mixer = new THREE.AnimationMixer(root);
    if (gltf.animations.length) {
      action = mixer.clipAction(gltf.animations[0]);
      action.play();
      duration = gltf.animations[0].duration;
    }
    mixer.update(0);
    root.updateMatrixWorld(true);
    // Frame the people: centre of the first frame's bodies.
    const box = new THREE.Box3();
    root.traverse((o) => { if (o.isSkinnedMesh) { o.computeBoundingBox(); box.expandByObject(o); } });
    const centre = data.centre ? new THREE.Vector3(...data.centre) : box.getCenter(new THREE.Vector3());
    const radius = data.radius || 3.0;
    // Ground grid at the floor, perpendicular to up.
    const grid = new THREE.GridHelper(Math.max(8, radius * 4), Math.max(8, Math.round(radius * 4)),
      0x556070, 0x363c46);
    grid.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), up);
    const floor = data.floor !== undefined ? data.floor : 0;
    grid.position.copy(up.clone().multiplyScalar(floor));
    scene.add(grid);
    for (const cam of data.cameras || []) scene.add(cameraGlyph(cam, radius * 0.12, 0xf0c040));
    const side = new THREE.Vector3(1, 0, 0);
    if (Math.abs(side.dot(up)) > 0.9) side.set(0, 1, 0);
    side.sub(up.clone().multiplyScalar(side.dot(up))).normalize();
    view.position.copy(centre).add(side.multiplyScalar(radius * 1.6)).add(up.clone().multiplyScalar(radius * 0.6));
    controls.target.copy(centre);
    controls.update();
    if (slider) {
      slider.max = String(Math.max(0, (data.frames || 1) - 1));
      slider.addEventListener('input', () => {
        playing = false;
        if (playBtn) playBtn.textContent = 'Play';
        if (action) { action.time = Number(slider.value) / fps; mixer.update(0); }
      });
    }
    if (playBtn) playBtn.addEventListener('click', () => {
      playing = !playing;
      playBtn.textContent = playing ? 'Pause' : 'Play';
    });
    renderer.render(scene, view);
    // Self-check for tests and users: how many pixels differ from the background.
    const gl = renderer.getContext();
    const px = new Uint8Array(width * height * 4);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let body = 0;
    for (let i = 0; i < px.length; i += 4) {
      const r = px[i], g = px[i + 1], b = px[i + 2];
      // Person colours are saturated; background and grid are grey.
      if (Math.max(r, g, b) - Math.min(r, g, b) > 60) body++;
    }
    setStatus(status, { ready: 1, meshes, frames: data.frames || 0, bodyPixels: body,
      duration: duration.toFixed(2) });
  }, (err) => setStatus(status, { ready: -1, error: String(err) }));

  function animate() {
    requestAnimationFrame(animate);
    const dt = clock.getDelta();
    if (mixer && playing) {
      mixer.update(dt);
      if (slider && action) slider.value = String(Math.floor(action.time * fps));
    }
    controls.update();
    renderer.render(scene, view);
  }
  animate();
}

window.closecapStartViewer = startViewer;
