// EWA projection of one Gaussian (mirrors src/cpu/project.rs); needs `frame`, `params` and `sh`.
struct Inter {
    valid: bool,
    xy: vec2<f32>,
    conic: vec3<f32>,
    opacity: f32,
    color: vec3<f32>,
    depth: f32,
    radius: vec2<f32>,
    rect: vec4<u32>,    // x0 x1 y0 y1
    qn: vec4<f32>,
    qlen: f32,
    rot: mat3x3<f32>,
    scale: vec3<f32>,
    m: mat3x3<f32>,
    cov3: mat3x3<f32>,
    covc: mat3x3<f32>,
    pc: vec3<f32>,
    unclamped: vec2<bool>,
    jac: mat3x2<f32>,
    cov2: vec3<f32>,
    covb: vec3<f32>,
    det_b: f32,
    comp: f32,
    opacity_raw: f32,
    mean: vec3<f32>,
};



fn quat_to_rot(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x; let x = q.y; let y = q.z; let z = q.w;
    let r0 = vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y));
    let r1 = vec3<f32>(2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x));
    let r2 = vec3<f32>(2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y));
    return transpose(mat3x3<f32>(r0, r1, r2));
}

// SH basis values (degree <= 3) at unit direction d.
fn sh_basis(d: vec3<f32>, degree: u32) -> array<f32, 16> {
    var b: array<f32, 16>;
    let x = d.x; let y = d.y; let z = d.z;
    b[0] = 0.28209479177387814;
    if (degree >= 1u) {
        b[1] = -0.4886025119029199 * y;
        b[2] = 0.4886025119029199 * z;
        b[3] = -0.4886025119029199 * x;
    }
    let xx = x * x; let yy = y * y; let zz = z * z;
    if (degree >= 2u) {
        b[4] = 1.0925484305920792 * x * y;
        b[5] = -1.0925484305920792 * y * z;
        b[6] = 0.31539156525252005 * (2.0 * zz - xx - yy);
        b[7] = -1.0925484305920792 * x * z;
        b[8] = 0.5462742152960396 * (xx - yy);
    }
    if (degree >= 3u) {
        b[9] = -0.5900435899266435 * y * (3.0 * xx - yy);
        b[10] = 2.890611442640554 * x * y * z;
        b[11] = -0.4570457994644658 * y * (4.0 * zz - xx - yy);
        b[12] = 0.3731763325901154 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
        b[13] = -0.4570457994644658 * x * (4.0 * zz - xx - yy);
        b[14] = 1.445305721320277 * z * (xx - yy);
        b[15] = -0.5900435899266435 * x * (xx - 3.0 * yy);
    }
    return b;
}

fn normalize_or_zero(v: vec3<f32>) -> vec4<f32> {
    let n = sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    if (!(n > 1e-12)) {
        return vec4<f32>(0.0, 0.0, 0.0, n);
    }
    return vec4<f32>(v / n, n);
}


// `p` holds the 12 parameter floats; `sh_base` indexes the SH array of this chunk.
fn project_one(mean: vec3<f32>, q: vec4<f32>, s: vec3<f32>, op: f32, sh_base: u32) -> Inter {
    var it: Inter;
    it.valid = false;
    var fin = is_finite(op);
    for (var a = 0u; a < 3u; a++) { fin = fin && is_finite(mean[a]) && is_finite(s[a]); }
    for (var a = 0u; a < 4u; a++) { fin = fin && is_finite(q[a]); }
    if (!fin) { return it; }
    it.mean = mean;
    let w = w_mat();
    let pc = w * mean + vec3<f32>(frame.w0.w, frame.w1.w, frame.w2.w);
    let z = pc.z;
    if (!(z >= frame.img.z && z <= frame.img.w)) { return it; }
    let q2 = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
    if (!(q2 > 1e-12)) { return it; }
    let qlen = sqrt(q2);
    let qn = q / qlen;
    let rot = quat_to_rot(qn);
    let m = rot * mat3x3<f32>(vec3<f32>(s.x, 0.0, 0.0), vec3<f32>(0.0, s.y, 0.0), vec3<f32>(0.0, 0.0, s.z));
    let cov3 = m * transpose(m);
    let covc = w * cov3 * transpose(w);
    let fx = frame.intr.x; let fy = frame.intr.y;
    let rz = 1.0 / z;
    let ux = pc.x * rz;
    let uy = pc.y * rz;
    let uxc = min(max(ux, -frame.lim.y), frame.lim.x);
    let uyc = min(max(uy, -frame.lim.w), frame.lim.z);
    let jac = mat3x2<f32>(vec2<f32>(fx * rz, 0.0), vec2<f32>(0.0, fy * rz), vec2<f32>(-fx * uxc * rz, -fy * uyc * rz));
    let c2 = jac * covc * transpose(jac);
    let cov2 = vec3<f32>(c2[0][0], c2[1][0], c2[1][1]);
    let eps = frame.opt.x;
    let covb = vec3<f32>(cov2.x + eps, cov2.y, cov2.z + eps);
    let det_o = cov2.x * cov2.z - cov2.y * cov2.y;
    let det_b = covb.x * covb.z - covb.y * covb.y;
    if (!(det_b > 0.0)) { return it; }
    var comp = 1.0;
    if (frame.opt2.z > 0.5) { comp = sqrt(max(det_o / det_b, 0.0)); }
    let conic = vec3<f32>(covb.z / det_b, -covb.y / det_b, covb.x / det_b);
    let opacity = op * comp;
    let amin = frame.opt.y;
    if (!(opacity >= amin)) { return it; }
    var extent = frame.opt2.x;
    if (frame.opt2.w > 0.5) { extent = min(extent, sqrt(2.0 * log(opacity / amin))); }
    let radius = vec2<f32>(ceil(extent * sqrt(covb.x)), ceil(extent * sqrt(covb.z)));
    if (radius.x <= frame.opt2.y && radius.y <= frame.opt2.y) { return it; }
    let xy = vec2<f32>(fx * pc.x * rz + frame.intr.z, fy * pc.y * rz + frame.intr.w);
    if (!(xy.x + radius.x > 0.0 && xy.x - radius.x < frame.img.x && xy.y + radius.y > 0.0 && xy.y - radius.y < frame.img.y)) { return it; }
    let t = f32(TILE);
    let rect = vec4<u32>(
        clamp_tile(floor(xy.x / t - radius.x / t), frame.dims.z),
        clamp_tile(ceil(xy.x / t + radius.x / t), frame.dims.z),
        clamp_tile(floor(xy.y / t - radius.y / t), frame.dims.w),
        clamp_tile(ceil(xy.y / t + radius.y / t), frame.dims.w));
    if (rect.y <= rect.x || rect.w <= rect.z) { return it; }
    let dn = normalize_or_zero(mean - frame.campos.xyz);
    let b = sh_basis(dn.xyz, frame.counts.w);
    var color = vec3<f32>(0.5);
    for (var k = 0u; k < frame.counts.z; k++) {
        let o = sh_base + 3u * k;
        color += b[k] * vec3<f32>(sh[o], sh[o + 1u], sh[o + 2u]);
    }
    var ok = is_finite(opacity);
    for (var a = 0u; a < 3u; a++) { ok = ok && is_finite(conic[a]) && is_finite(color[a]); }
    ok = ok && is_finite(xy.x) && is_finite(xy.y);
    if (!ok) { return it; }
    it.valid = true;
    it.xy = xy; it.conic = conic; it.opacity = opacity; it.color = color; it.depth = z;
    it.radius = radius; it.rect = rect;
    it.qn = qn; it.qlen = qlen; it.rot = rot; it.scale = s; it.m = m; it.cov3 = cov3; it.covc = covc;
    it.pc = pc;
    it.unclamped = vec2<bool>(ux >= -frame.lim.y && ux <= frame.lim.x, uy >= -frame.lim.w && uy <= frame.lim.z);
    it.jac = jac; it.cov2 = cov2; it.covb = covb; it.det_b = det_b; it.comp = comp; it.opacity_raw = op;
    return it;
}

fn load_project(i: u32) -> Inter {
    let p = i * PARAM_STRIDE;
    let mean = vec3<f32>(params[p], params[p + 1u], params[p + 2u]);
    let q = vec4<f32>(params[p + 3u], params[p + 4u], params[p + 5u], params[p + 6u]);
    let s = vec3<f32>(params[p + 7u], params[p + 8u], params[p + 9u]);
    return project_one(mean, q, s, params[p + 10u], i * 3u * frame.counts.z);
}

