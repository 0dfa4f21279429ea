// WebGL2 Gaussian splatting (3DGS / gsplat rules, as splat-wgpu renders): one instanced quad per Gaussian, the
// EWA 2D covariance J W Sigma W^T J^T + 0.3 I with gsplat's clamped Jacobian, the opacity-aware 3.33-sigma
// extent, alpha = min(0.999, o exp(-sigma)) skipped below 1/255, colour = max(SH + 0.5, 0), composited back to
// front with premultiplied alpha.
import { eyeOf } from './math.js';

const SH_C0 = 0.28209479177387814;
const NEAR = 0.01;

// Gaussians from the columns of an INRIA 3DGS ply: { count, means, opacity, cov (6 per splat), sh, K }.
export function gaussiansFromPly({ count, columns: c }) {
  const need = (n) => { if (!c[n]) throw new Error(`gaussians.ply has no \`${n}\` property`); return c[n]; };
  const [x, y, z, op] = ['x', 'y', 'z', 'opacity'].map(need);
  const s = [0, 1, 2].map((i) => need(`scale_${i}`));
  const q = [0, 1, 2, 3].map((i) => need(`rot_${i}`));
  const dc = [0, 1, 2].map((i) => need(`f_dc_${i}`));
  const nRest = Object.keys(c).filter((k) => k.startsWith('f_rest_')).length;
  const K = { 0: 1, 9: 4, 24: 9, 45: 16 }[nRest];
  if (!K) throw new Error(`gaussians.ply has ${nRest} f_rest_* properties (SH degrees 0-3 need 0, 9, 24 or 45)`);
  const g = { count, K, means: new Float32Array(3 * count), opacity: new Float32Array(count), cov: new Float32Array(6 * count), sh: new Float32Array(3 * K * count) };
  for (let i = 0; i < count; i++) {
    g.means.set([x[i], y[i], z[i]], 3 * i);
    g.opacity[i] = 1 / (1 + Math.exp(-op[i]));
    covariance(g.cov, i, [q[0][i], q[1][i], q[2][i], q[3][i]], [Math.exp(s[0][i]), Math.exp(s[1][i]), Math.exp(s[2][i])]);
    for (let ch = 0; ch < 3; ch++) {
      g.sh[3 * K * i + ch] = dc[ch][i];
      for (let k = 1; k < K; k++) g.sh[3 * (K * i + k) + ch] = c[`f_rest_${ch * (K - 1) + k - 1}`][i]; // channel-major
    }
  }
  return g;
}

// Coloured points as small opaque isotropic splats of standard deviation `sigma`.
export function pointsFromPly({ count, columns: c, types }, sigma) {
  for (const n of ['x', 'y', 'z', 'red', 'green', 'blue']) if (!c[n]) throw new Error(`points.ply has no \`${n}\` property`);
  const maxOf = (t) => ({ uchar: 255, uint8: 255, char: 255, int8: 255, ushort: 65535, uint16: 65535, short: 65535, int16: 65535 })[t] ?? 1;
  const g = { count, K: 1, means: new Float32Array(3 * count), opacity: new Float32Array(count).fill(1), cov: new Float32Array(6 * count), sh: new Float32Array(3 * count) };
  const rgb = ['red', 'green', 'blue'].map((n) => [c[n], maxOf(types[n])]);
  for (let i = 0; i < count; i++) {
    g.means.set([c.x[i], c.y[i], c.z[i]], 3 * i);
    g.cov.set([sigma * sigma, 0, 0, sigma * sigma, 0, sigma * sigma], 6 * i);
    for (let ch = 0; ch < 3; ch++) g.sh[3 * i + ch] = (rgb[ch][0][i] / rgb[ch][1] - 0.5) / SH_C0;
  }
  return g;
}

// Sigma = M M^T with M = R(q) diag(s), stored as xx, xy, xz, yy, yz, zz.
function covariance(out, i, [w, x, y, z], s) {
  const n = Math.hypot(w, x, y, z) || 1;
  [w, x, y, z] = [w / n, x / n, y / n, z / n];
  const R = [
    1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
  ];
  const M = R.map((v, k) => v * s[k % 3]);
  const e = (a, b) => M[3 * a] * M[3 * b] + M[3 * a + 1] * M[3 * b + 1] + M[3 * a + 2] * M[3 * b + 2];
  out.set([e(0, 0), e(0, 1), e(0, 2), e(1, 1), e(1, 2), e(2, 2)], 6 * i);
}

// Per-splat texels of the data texture: mean+opacity, covariance (2), then one rgb texel per SH coefficient.
const VERTEX = `#version 300 es
precision highp float;
precision highp int;
uniform highp sampler2D u_data;
uniform int u_width, u_K;
uniform mat3 u_R;
uniform vec3 u_t, u_eye;
uniform vec2 u_focal, u_principal, u_viewport;
uniform vec4 u_lim; // gsplat's Jacobian clamp: x+, x-, y+, y- (tangent units)
in vec2 a_corner;
in uint a_index;
out vec3 v_color;
out vec3 v_conic;
out vec2 v_offset;
out float v_opacity;

vec4 texel(int i) { return texelFetch(u_data, ivec2(i % u_width, i / u_width), 0); }

vec3 shColor(int at, vec3 d) {
  vec3 c = 0.28209479177387814 * texel(at).rgb;
  if (u_K > 1) {
    float x = d.x, y = d.y, z = d.z;
    c += 0.4886025119029199 * (-y * texel(at + 1).rgb + z * texel(at + 2).rgb - x * texel(at + 3).rgb);
    if (u_K > 4) {
      float xx = x * x, yy = y * y, zz = z * z;
      c += 1.0925484305920792 * x * y * texel(at + 4).rgb - 1.0925484305920792 * y * z * texel(at + 5).rgb
         + 0.31539156525252005 * (2.0 * zz - xx - yy) * texel(at + 6).rgb - 1.0925484305920792 * x * z * texel(at + 7).rgb
         + 0.5462742152960396 * (xx - yy) * texel(at + 8).rgb;
      if (u_K > 9) {
        c += -0.5900435899266435 * y * (3.0 * xx - yy) * texel(at + 9).rgb + 2.890611442640554 * x * y * z * texel(at + 10).rgb
           - 0.4570457994644658 * y * (4.0 * zz - xx - yy) * texel(at + 11).rgb
           + 0.3731763325901154 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * texel(at + 12).rgb
           - 0.4570457994644658 * x * (4.0 * zz - xx - yy) * texel(at + 13).rgb
           + 1.445305721320277 * z * (xx - yy) * texel(at + 14).rgb - 0.5900435899266435 * x * (xx - 3.0 * yy) * texel(at + 15).rgb;
      }
    }
  }
  return max(c + 0.5, 0.0);
}

void main() {
  gl_Position = vec4(0.0, 0.0, 2.0, 1.0); // outside the clip volume: dropped unless set below
  int base = int(a_index) * (3 + u_K);
  vec4 m = texel(base);
  vec3 pc = u_R * m.xyz + u_t;
  if (pc.z < ${NEAR} || m.w < 1.0 / 255.0) return;
  vec4 c0 = texel(base + 1), c1 = texel(base + 2);
  mat3 cov = mat3(c0.x, c0.y, c0.z, c0.y, c0.w, c1.x, c0.z, c1.x, c1.y);
  mat3 covc = u_R * cov * transpose(u_R);
  float rz = 1.0 / pc.z;
  vec2 u = pc.xy * rz;
  vec2 uc = clamp(u, -u_lim.yw, u_lim.xz);
  vec3 j0 = vec3(u_focal.x * rz, 0.0, -u_focal.x * uc.x * rz);
  vec3 j1 = vec3(0.0, u_focal.y * rz, -u_focal.y * uc.y * rz);
  float xx = dot(j0, covc * j0) + 0.3, xy = dot(j0, covc * j1), yy = dot(j1, covc * j1) + 0.3;
  float det = xx * yy - xy * xy;
  if (!(det > 0.0)) return;
  float extent = min(3.33, sqrt(2.0 * log(m.w * 255.0)));
  vec2 radius = ceil(extent * sqrt(vec2(xx, yy)));
  vec2 offset = a_corner * radius;
  vec2 px = u_focal * u + u_principal + offset; // OpenCV pixels (y down)
  gl_Position = vec4(2.0 * px.x / u_viewport.x - 1.0, 1.0 - 2.0 * px.y / u_viewport.y, 0.0, 1.0);
  v_offset = offset;
  v_conic = vec3(yy, -xy, xx) / det;
  v_opacity = m.w;
  v_color = shColor(base + 3, normalize(m.xyz - u_eye));
}`;

const FRAGMENT = `#version 300 es
precision highp float;
in vec3 v_color;
in vec3 v_conic;
in vec2 v_offset;
in float v_opacity;
out vec4 fragColor;
void main() {
  vec2 d = v_offset;
  float sigma = 0.5 * (v_conic.x * d.x * d.x + v_conic.z * d.y * d.y) + v_conic.y * d.x * d.y;
  float alpha = min(0.999, v_opacity * exp(-sigma));
  if (sigma < 0.0 || alpha < 1.0 / 255.0) discard;
  fragColor = vec4(v_color * alpha, alpha);
}`;

export function program(gl, vs, fs) {
  const p = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(s)}`);
    gl.attachShader(p, s);
  }
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(p)}`);
  return p;
}

// Uniforms of a camera shared by the splat and line programs: R (row-major), t, fitted intrinsics, viewport.
export function setCamera(gl, p, view, intr, W, H) {
  const u = (n) => gl.getUniformLocation(p, n);
  gl.uniformMatrix3fv(u('u_R'), true, view.R);
  gl.uniform3fv(u('u_t'), view.t);
  gl.uniform2f(u('u_focal'), intr.fx, intr.fy);
  gl.uniform2f(u('u_principal'), intr.cx, intr.cy);
  gl.uniform2f(u('u_viewport'), W, H);
}

export class SplatRenderer {
  constructor(gl, g) {
    this.gl = gl;
    this.g = g;
    this.prog = program(gl, VERTEX, FRAGMENT);
    this.texWidth = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    this.uploadTexture();
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    const quad = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, quad);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
    const corner = gl.getAttribLocation(this.prog, 'a_corner');
    gl.enableVertexAttribArray(corner);
    gl.vertexAttribPointer(corner, 2, gl.FLOAT, false, 0, 0);
    this.order = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.order);
    const index = gl.getAttribLocation(this.prog, 'a_index');
    gl.enableVertexAttribArray(index);
    gl.vertexAttribIPointer(index, 1, gl.UNSIGNED_INT, 0, 0);
    gl.vertexAttribDivisor(index, 1);
    gl.bindVertexArray(null);
    this.visible = 0;
  }

  uploadTexture() {
    const { gl, g } = this;
    const stride = 3 + g.K;
    const rows = Math.ceil((g.count * stride) / this.texWidth) || 1;
    if (rows > this.texWidth) throw new Error(`${g.count} splats do not fit in one ${this.texWidth}^2 float texture`);
    const data = new Float32Array(this.texWidth * rows * 4);
    for (let i = 0; i < g.count; i++) {
      const o = 4 * stride * i, c = g.cov.subarray(6 * i, 6 * i + 6);
      data.set([g.means[3 * i], g.means[3 * i + 1], g.means[3 * i + 2], g.opacity[i], c[0], c[1], c[2], c[3], c[4], c[5]], o);
      for (let k = 0; k < g.K; k++) data.set(g.sh.subarray(3 * (g.K * i + k), 3 * (g.K * i + k) + 3), o + 12 + 4 * k);
    }
    this.tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, this.texWidth, rows, 0, gl.RGBA, gl.FLOAT, data);
  }

  // Splats in front of the near plane, farthest first (exact: a radix sort of the depths' float bits).
  sort(view) {
    const { g } = this;
    const [r0, r1, r2] = view.R.slice(6, 9);
    const keys = new Uint32Array(g.count), ids = new Uint32Array(g.count);
    const f = new Float32Array(1), b = new Uint32Array(f.buffer);
    let n = 0;
    for (let i = 0; i < g.count; i++) {
      const z = r0 * g.means[3 * i] + r1 * g.means[3 * i + 1] + r2 * g.means[3 * i + 2] + view.t[2];
      if (!(z >= NEAR)) continue;
      f[0] = z;
      keys[n] = ~b[0] >>> 0; // z > 0: larger z, smaller key
      ids[n++] = i;
    }
    this.visible = n;
    const sorted = radixSort(keys.subarray(0, n), ids.subarray(0, n));
    this.gl.bindBuffer(this.gl.ARRAY_BUFFER, this.order);
    this.gl.bufferData(this.gl.ARRAY_BUFFER, sorted, this.gl.DYNAMIC_DRAW);
  }

  draw(view, intr, W, H) {
    const { gl, prog } = this;
    gl.useProgram(prog);
    setCamera(gl, prog, view, intr, W, H);
    const u = (n) => gl.getUniformLocation(prog, n);
    const [tx, ty] = [(0.5 * W) / intr.fx, (0.5 * H) / intr.fy];
    gl.uniform4f(u('u_lim'), (W - intr.cx) / intr.fx + 0.3 * tx, intr.cx / intr.fx + 0.3 * tx, (H - intr.cy) / intr.fy + 0.3 * ty, intr.cy / intr.fy + 0.3 * ty);
    gl.uniform3fv(u('u_eye'), eyeOf(view));
    gl.uniform1i(u('u_width'), this.texWidth);
    gl.uniform1i(u('u_K'), this.g.K);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.uniform1i(u('u_data'), 0);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    gl.bindVertexArray(this.vao);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, this.visible);
    gl.bindVertexArray(null);
  }
}

// LSD radix sort of `ids` by unsigned `keys`, 3 passes of 11 bits; ties keep their order (stable).
function radixSort(keys, ids) {
  let k = keys, v = ids, k2 = new Uint32Array(k.length), v2 = new Uint32Array(k.length);
  const count = new Uint32Array(2048);
  for (let shift = 0; shift < 32; shift += 11) {
    count.fill(0);
    for (let i = 0; i < k.length; i++) count[(k[i] >>> shift) & 2047]++;
    for (let i = 0, sum = 0; i < 2048; i++) { const c = count[i]; count[i] = sum; sum += c; }
    for (let i = 0; i < k.length; i++) {
      const d = (k[i] >>> shift) & 2047, at = count[d]++;
      k2[at] = k[i];
      v2[at] = v[i];
    }
    [k, k2] = [k2, k];
    [v, v2] = [v2, v];
  }
  return v;
}
