// The page: loads the scene and cameras OUT holds, draws them, and snaps to a camera on a click (frustum or
// list) or from the URL. URL parameters: camera=NAME (start looking through that camera), ui=0 (no panel and
// no frusta: a clean image), bg=R,G,B (background in [0, 1], as `render --background`), click=X,Y (once the first
// frame is drawn, click there: the pointer events a click sends to whatever element is at that CSS pixel).
// When the first frame is drawn, window.ready is true and the title, "nodrift3r view: CAMERA (ready)", names the
// camera looked through (or "free view") from then on; on failure the title starts with "error:".
import { parsePly } from './ply.js';
import { gaussiansFromPly, pointsFromPly, SplatRenderer } from './splats.js';
import { Frusta } from './frusta.js';
import { Controls } from './controls.js';
import { add, axesOf, dot, eyeOf, fitted, lookAt, norm, scale, sub } from './math.js';

const params = new URLSearchParams(location.search);
const showUi = params.get('ui') !== '0';
const background = (params.get('bg') || '0,0,0').split(',').map(Number);

async function fetchOk(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r;
}

// cameras.json record -> view
const cameraView = (c) => ({
  name: c.name,
  R: [...c.w2c[0].slice(0, 3), ...c.w2c[1].slice(0, 3), ...c.w2c[2].slice(0, 3)],
  t: [c.w2c[0][3], c.w2c[1][3], c.w2c[2][3]],
  K: { fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy, width: c.width, height: c.height },
});

// Robust centre (per-axis median) and radius (90th percentile distance), as `render --orbit` measures them.
function extent({ count, columns: c }) {
  const q = (values, f) => Float32Array.from(values).sort()[Math.min(values.length - 1, Math.floor(f * values.length))] ?? 0;
  const center = [c.x, c.y, c.z].map((v) => q(v, 0.5));
  const d = new Float32Array(count).map((_, i) => norm(sub([c.x[i], c.y[i], c.z[i]], center)));
  return { center, radius: Math.max(q(d, 0.9), 1e-3) };
}

// Frusta half as deep as the typical spacing of the cameras, and never more than a tenth of the scene.
function frustumSize(cameras, radius) {
  const eyes = cameras.map(eyeOf);
  const nearest = eyes.map((e, i) => Math.min(...eyes.filter((_, j) => j !== i).map((f) => norm(sub(e, f)))));
  const spacing = nearest.filter(Number.isFinite).sort((a, b) => a - b)[Math.floor(nearest.length / 2)];
  return Math.min(0.1 * radius, spacing > 0 ? 0.5 * spacing : Infinity);
}

async function main() {
  const manifest = await (await fetchOk('scene.json')).json();
  const [buffer, camFile] = await Promise.all([
    fetchOk(manifest.scene).then((r) => r.arrayBuffer()),
    manifest.cameras ? fetchOk(manifest.cameras).then((r) => r.json()) : null,
  ]);
  const cameras = (camFile?.cameras ?? []).map(cameraView);
  const ply = parsePly(buffer);
  const { center, radius } = extent(ply);
  const scene = manifest.kind === 'points' ? pointsFromPly(ply, 0.002 * radius) : gaussiansFromPly(ply);

  const canvas = document.getElementById('view');
  const gl = canvas.getContext('webgl2', { antialias: false, alpha: false, preserveDrawingBuffer: true });
  if (!gl) throw new Error('this browser has no WebGL2');
  const splats = new SplatRenderer(gl, scene);
  const frusta = new Frusta(gl, cameras, frustumSize(cameras, radius));
  const size = () => [Math.round(canvas.clientWidth * devicePixelRatio), Math.round(canvas.clientHeight * devicePixelRatio)];

  // snapped: the camera looked through (until the view moves); selected: the last one snapped to
  const state = { view: null, snapped: -1, selected: -1, sorted: null, pending: false, last: 0 };
  const [W0, H0] = size();
  const f0 = W0 / 2 / Math.tan(Math.PI / 6); // a 60 degree default view
  state.view = lookAt(sub(center, [0, 0, 2.5 * radius]), center, [0, 1, 0], { fx: f0, fy: f0, cx: W0 / 2, cy: H0 / 2, width: W0, height: H0 });
  const worldUp = cameras.length ? scale(axesOf(cameras[0])[1], -1) : [0, -1, 0];
  const controls = new Controls(canvas, {
    getView: () => state.view,
    setView: (v) => { state.view = v; state.snapped = -1; showTitle(); request(); },
    onClick: (x, y) => {
      const [W, H] = size();
      const i = frusta.pick(state.view, fitted(state.view.K, W, H), x * devicePixelRatio, y * devicePixelRatio, state.snapped);
      if (i >= 0 && showUi) snapTo(i);
    },
    worldUp,
    radius,
  });

  function snapTo(i) {
    const c = cameras[i];
    state.view = { R: [...c.R], t: [...c.t], K: { ...c.K } };
    state.snapped = state.selected = i;
    const ahead = dot(sub(center, eyeOf(c)), axesOf(c)[2]);
    controls.resetPivot(ahead > 0 ? ahead : radius);
    document.querySelectorAll('#cameras button').forEach((b, j) => b.classList.toggle('on', j === i));
    showTitle();
    request();
  }

  // (set at once, not on the next frame: headless browsers may draw no further frame once the page is idle)
  function showTitle() {
    if (window.ready) document.title = `nodrift3r view: ${state.snapped >= 0 ? cameras[state.snapped].name : 'free view'} (ready)`;
  }

  function request() {
    if (!state.pending) {
      state.pending = true;
      requestAnimationFrame((now) => { state.pending = false; frame(now); });
    }
  }

  function frame(now) {
    const dt = state.last ? Math.min(0.1, (now - state.last) / 1000) : 0;
    state.last = now;
    if (controls.tick(dt)) request(); else state.last = 0;
    const [W, H] = size();
    if (canvas.width !== W || canvas.height !== H) [canvas.width, canvas.height] = [W, H];
    const intr = fitted(state.view.K, W, H);
    if (state.sorted !== state.view) { splats.sort(state.view); state.sorted = state.view; }
    gl.viewport(0, 0, W, H);
    gl.clearColor(background[0], background[1], background[2], 1);
    gl.clear(gl.COLOR_BUFFER_BIT);
    splats.draw(state.view, intr, W, H);
    if (showUi) frusta.draw(state.view, intr, W, H, state.selected, state.snapped);
    if (!window.ready) {
      window.ready = true;
      showTitle();
      if (params.has('click')) replayClick(params.get('click').split(',').map(Number));
    }
  }

  const toggleMode = buildPanel(manifest, cameras, snapTo, controls);
  window.addEventListener('resize', request);
  window.addEventListener('keydown', (e) => {
    if (e.key === 'f') toggleMode();
    request();
  });
  const wanted = params.get('camera');
  const start = wanted === null ? 0 : cameras.findIndex((c) => c.name === wanted);
  if (start < 0) throw new Error(`no camera named "${wanted}" (cameras: ${cameras.map((c) => c.name).join(', ') || 'none'})`);
  if (cameras.length) snapTo(start);
  // The first frame at once rather than on an animation frame: a headless browser may find the page idle and
  // end its virtual-time budget before the first animation frame comes (seen in 4 of 270 runs).
  frame(performance.now());
}

// A press and release at CSS pixel (x, y) on the element there, as a user's click without moving.
function replayClick([x, y]) {
  const target = document.elementFromPoint(x, y) ?? document.body;
  const at = { clientX: x, clientY: y, button: 0, buttons: 1, pointerId: 1, isPrimary: true, bubbles: true };
  target.dispatchEvent(new PointerEvent('pointerdown', at));
  target.dispatchEvent(new PointerEvent('pointerup', { ...at, buttons: 0 }));
}

// The camera list and the mode button; returns the mode toggle.
function buildPanel(manifest, cameras, snapTo, controls) {
  const panel = document.getElementById('panel');
  panel.hidden = !showUi;
  document.getElementById('info').textContent = `${manifest.count} ${manifest.kind}, ${cameras.length} cameras`;
  const list = document.getElementById('cameras');
  cameras.forEach((c, i) => {
    const b = document.createElement('button');
    b.textContent = c.name;
    b.onclick = () => snapTo(i);
    list.appendChild(b);
  });
  const mode = document.getElementById('mode');
  const show = () => (mode.textContent = `mode: ${controls.mode} (F)`);
  const toggle = () => { controls.mode = controls.mode === 'orbit' ? 'fly' : 'orbit'; show(); };
  mode.onclick = toggle;
  show();
  return toggle;
}

main().catch((e) => {
  document.title = `error: ${e.message}`;
  const box = document.getElementById('error');
  box.textContent = e.message;
  box.hidden = false;
  console.error(e);
});
