// The cameras as wireframe frusta (apex at the camera centre, the image rectangle at depth `size`), drawn as
// lines with the viewing camera's pinhole projection, and picked by a click near one of their edges.
import { add, apply, eyeOf, transpose } from './math.js';
import { program, setCamera } from './splats.js';

const VERTEX = `#version 300 es
precision highp float;
uniform mat3 u_R;
uniform vec3 u_t;
uniform vec2 u_focal, u_principal, u_viewport;
in vec3 a_pos;
in vec3 a_color;
out vec3 v_color;
void main() {
  vec3 p = u_R * a_pos + u_t;
  // clip coordinates with w = z, so the GPU clips lines at the near plane (z = 0.01)
  vec2 px = u_focal * p.xy + u_principal * p.z;
  gl_Position = vec4(2.0 * px.x / u_viewport.x - p.z, p.z - 2.0 * px.y / u_viewport.y, p.z - 0.02, p.z);
  v_color = a_color;
}`;
const FRAGMENT = `#version 300 es
precision highp float;
in vec3 v_color;
out vec4 fragColor;
void main() { fragColor = vec4(v_color, 1.0); }`;

export const COLOR = [1.0, 0.8, 0.0];
const SELECTED = [0.0, 0.9, 1.0];

// World-space segments [a, b] of one camera's frustum.
export function segments(cam, size) {
  const C = transpose(cam.R), eye = eyeOf(cam);
  const K = cam.K;
  const corner = (u, v) => add(eye, apply(C, [((u - K.cx) / K.fx) * size, ((v - K.cy) / K.fy) * size, size]));
  const c = [corner(0, 0), corner(K.width, 0), corner(K.width, K.height), corner(0, K.height)];
  const top = add(eye, apply(C, [0, ((-0.15 * K.height - K.cy) / K.fy) * size, size])); // marks the image's top
  return [
    ...c.map((p) => [eye, p]),
    ...c.map((p, i) => [p, c[(i + 1) % 4]]),
    [c[0], top], [top, c[1]],
  ];
}

export class Frusta {
  constructor(gl, cameras, size) {
    this.gl = gl;
    this.cameras = cameras;
    this.size = size;
    this.prog = program(gl, VERTEX, FRAGMENT);
    this.vao = gl.createVertexArray();
    this.buffer = gl.createBuffer();
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    for (const [name, offset] of [['a_pos', 0], ['a_color', 12]]) {
      const loc = gl.getAttribLocation(this.prog, name);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 24, offset);
    }
    gl.bindVertexArray(null);
  }

  // `hidden`: the camera being looked through (its frustum would only outline the screen).
  draw(view, intr, W, H, selected, hidden) {
    const { gl } = this;
    const verts = [];
    this.cameras.forEach((cam, i) => {
      if (i === hidden) return;
      const color = i === selected ? SELECTED : COLOR;
      for (const [a, b] of segments(cam, this.size)) verts.push(...a, ...color, ...b, ...color);
    });
    if (!verts.length) return;
    gl.useProgram(this.prog);
    setCamera(gl, this.prog, view, intr, W, H);
    gl.disable(gl.BLEND);
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buffer);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(verts), gl.DYNAMIC_DRAW);
    gl.drawArrays(gl.LINES, 0, verts.length / 6);
    gl.bindVertexArray(null);
  }

  // Index of the camera with an edge within `tolerance` pixels of canvas point (x, y), or -1.
  pick(view, intr, x, y, hidden, tolerance = 6) {
    const project = (p) => {
      const q = add(apply(view.R, p), view.t);
      return q[2] > 0.01 ? [intr.fx * q[0] / q[2] + intr.cx, intr.fy * q[1] / q[2] + intr.cy] : null;
    };
    let best = -1, bestDist = tolerance;
    this.cameras.forEach((cam, i) => {
      if (i === hidden) return;
      for (const [a, b] of segments(cam, this.size)) {
        const [pa, pb] = [project(a), project(b)];
        if (!pa || !pb) continue;
        const d = pointSegment([x, y], pa, pb);
        if (d < bestDist) [best, bestDist] = [i, d];
      }
    });
    return best;
  }
}

function pointSegment(p, a, b) {
  const [dx, dy] = [b[0] - a[0], b[1] - a[1]];
  const len2 = dx * dx + dy * dy;
  const s = len2 > 0 ? Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2)) : 0;
  return Math.hypot(p[0] - a[0] - s * dx, p[1] - a[1] - s * dy);
}
