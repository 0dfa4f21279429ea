// Orbit and fly navigation. Both change the view's pose only (the intrinsics stay those of the last camera
// snapped to). Orbit: drag rotates about the pivot, right/shift-drag pans, the wheel dollies. Fly: drag looks
// around, W/A/S/D move, Q/E go down/up (Shift: faster). `worldUp` is the world's up (the first camera's -y).
import { add, axesOf, eyeOf, norm, placed, rotatedAbout, rotation, scale, sub } from './math.js';

export class Controls {
  constructor(canvas, { getView, setView, onClick, worldUp, radius }) {
    Object.assign(this, { canvas, getView, setView, onClick, worldUp, radius, mode: 'orbit', pivot: [0, 0, 0], keys: new Set() });
    canvas.addEventListener('contextmenu', (e) => e.preventDefault());
    canvas.addEventListener('pointerdown', (e) => this.down(e));
    window.addEventListener('pointermove', (e) => this.move(e));
    window.addEventListener('pointerup', (e) => this.release(e));
    canvas.addEventListener('wheel', (e) => this.wheel(e), { passive: false });
    window.addEventListener('keydown', (e) => this.keys.add(e.key.toLowerCase()));
    window.addEventListener('keyup', (e) => this.keys.delete(e.key.toLowerCase()));
    window.addEventListener('blur', () => this.keys.clear());
  }

  // After a snap: orbit about the point `distance` ahead of the camera.
  resetPivot(distance) {
    const v = this.getView();
    this.pivot = add(eyeOf(v), scale(axesOf(v)[2], distance));
  }

  down(e) {
    this.drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey, moved: 0 };
  }

  move(e) {
    if (!this.drag) return;
    const dx = e.clientX - this.drag.x, dy = e.clientY - this.drag.y;
    this.drag.x = e.clientX;
    this.drag.y = e.clientY;
    this.drag.moved += Math.abs(dx) + Math.abs(dy);
    const v = this.getView();
    if (this.drag.pan && this.mode === 'orbit') {
      const [right, down] = axesOf(v);
      const k = norm(sub(this.pivot, eyeOf(v))) / this.canvas.clientHeight;
      const shift = add(scale(right, -dx * k), scale(down, -dy * k));
      this.pivot = add(this.pivot, shift);
      return this.setView(placed(v.R, add(eyeOf(v), shift), v.K));
    }
    // yaw about the world's up, then pitch about the camera's (new) x axis, both through the pivot or the eye
    const about = this.mode === 'orbit' ? this.pivot : eyeOf(v);
    const yawed = rotatedAbout(v, rotation(this.worldUp, -dx * 0.005), about);
    this.setView(rotatedAbout(yawed, rotation(axesOf(yawed)[0], dy * 0.005), about));
  }

  wheel(e) {
    e.preventDefault();
    const v = this.getView(), eye = eyeOf(v);
    const f = Math.exp(Math.sign(e.deltaY) * 0.1);
    const target = this.mode === 'orbit' ? this.pivot : add(eye, scale(axesOf(v)[2], this.radius));
    this.setView(placed(v.R, add(target, scale(sub(eye, target), f)), v.K));
  }

  // A press and release without dragging is a click (it may pick a camera).
  release(e) {
    if (this.drag && this.drag.moved < 3) {
      const r = this.canvas.getBoundingClientRect();
      this.onClick(e.clientX - r.left, e.clientY - r.top);
    }
    this.drag = null;
  }

  // Fly keys, applied every frame; returns whether the view moved.
  tick(dt) {
    const dirs = { w: [0, 0, 1], s: [0, 0, -1], a: [-1, 0, 0], d: [1, 0, 0], q: [0, 1, 0], e: [0, -1, 0] };
    let step = [0, 0, 0];
    for (const [k, d] of Object.entries(dirs)) if (this.keys.has(k)) step = add(step, d);
    if (!norm(step)) return false;
    const v = this.getView();
    const [right, down, fwd] = axesOf(v);
    const speed = this.radius * 0.5 * dt * (this.keys.has('shift') ? 4 : 1);
    const move = scale(add(add(scale(right, step[0]), scale(down, step[1])), scale(fwd, step[2])), speed);
    this.pivot = add(this.pivot, move);
    this.setView(placed(v.R, add(eyeOf(v), move), v.K));
    return true;
  }
}
