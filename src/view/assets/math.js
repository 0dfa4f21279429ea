// Small 3x3 helpers (row-major arrays of 9) and the pinhole camera the page draws with.
// A view is { R, t, K }: world-to-camera rotation R and translation t in OpenCV axes (x right, y down,
// z forward), and intrinsics K = { fx, fy, cx, cy, width, height } in pixels of a width x height image.

export const mul = (a, b) => {
  const o = new Array(9);
  for (let i = 0; i < 3; i++)
    for (let j = 0; j < 3; j++) o[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
  return o;
};
export const transpose = (a) => [a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8]];
export const apply = (a, v) => [
  a[0] * v[0] + a[1] * v[1] + a[2] * v[2],
  a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
  a[6] * v[0] + a[7] * v[1] + a[8] * v[2],
];
export const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
export const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
export const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
export const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
export const norm = (a) => Math.sqrt(dot(a, a));
export const normalize = (a) => scale(a, 1 / (norm(a) || 1));

// Rotation by `angle` about the unit `axis` (Rodrigues).
export function rotation(axis, angle) {
  const [x, y, z] = normalize(axis);
  const c = Math.cos(angle), s = Math.sin(angle), k = 1 - c;
  return [
    c + x * x * k, x * y * k - z * s, x * z * k + y * s,
    y * x * k + z * s, c + y * y * k, y * z * k - x * s,
    z * x * k - y * s, z * y * k + x * s, c + z * z * k,
  ];
}

// Camera centre in the world: -R^T t.
export const eyeOf = (view) => scale(apply(transpose(view.R), view.t), -1);
// Camera axes in world coordinates (rows of R): right, down, forward.
export const axesOf = (view) => [view.R.slice(0, 3), view.R.slice(3, 6), view.R.slice(6, 9)];
// The view with rotation R placed at `eye`.
export const placed = (R, eye, K) => ({ R, t: scale(apply(R, eye), -1), K });

// Rotates the camera by the world rotation Q about the world point `pivot` (orbit), or about its eye (look).
export function rotatedAbout(view, Q, pivot) {
  const eye = add(pivot, apply(Q, sub(eyeOf(view), pivot)));
  return placed(mul(view.R, transpose(Q)), eye, view.K);
}

// Intrinsics of `K` on a W x H canvas: the camera's whole image, scaled to fit and centred (exact when the
// canvas has the camera's size).
export function fitted(K, W, H) {
  const s = Math.min(W / K.width, H / K.height);
  return { fx: K.fx * s, fy: K.fy * s, cx: K.cx * s + (W - K.width * s) / 2, cy: K.cy * s + (H - K.height * s) / 2 };
}

// Look-at view (OpenCV axes) from `eye` towards `target` with `down` as the image's down direction.
export function lookAt(eye, target, down, K) {
  const z = normalize(sub(target, eye));
  const x = normalize(cross(down, z));
  const y = cross(z, x);
  return placed([...x, ...y, ...z], eye, K);
}
export const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
