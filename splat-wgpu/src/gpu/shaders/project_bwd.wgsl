// VJP of the projection (mirrors project_vjp in src/cpu/project.rs), one thread per Gaussian of a chunk.
// Camera gradients are reduced per workgroup into cam_partial (12 floats: W rows 0..2, then t).
@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read> sh: array<f32>;
@group(0) @binding(3) var<storage, read> grad2d: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_params: array<f32>;
@group(0) @binding(5) var<storage, read_write> grad_sh: array<f32>;
@group(0) @binding(6) var<storage, read_write> cam_partial: array<f32>;

var<workgroup> s_cam: array<vec4<f32>, 768>;

fn sh_basis_grad(d: vec3<f32>, degree: u32) -> array<vec3<f32>, 16> {
    var g: array<vec3<f32>, 16>;
    let x = d.x; let y = d.y; let z = d.z;
    let c1 = 0.4886025119029199;
    if (degree >= 1u) {
        g[1] = vec3<f32>(0.0, -c1, 0.0);
        g[2] = vec3<f32>(0.0, 0.0, c1);
        g[3] = vec3<f32>(-c1, 0.0, 0.0);
    }
    let xx = x * x; let yy = y * y; let zz = z * z;
    let c2a = 1.0925484305920792; let c2c = 0.31539156525252005; let c2e = 0.5462742152960396;
    if (degree >= 2u) {
        g[4] = vec3<f32>(c2a * y, c2a * x, 0.0);
        g[5] = vec3<f32>(0.0, -c2a * z, -c2a * y);
        g[6] = vec3<f32>(-2.0 * c2c * x, -2.0 * c2c * y, 4.0 * c2c * z);
        g[7] = vec3<f32>(-c2a * z, 0.0, -c2a * x);
        g[8] = vec3<f32>(2.0 * c2e * x, -2.0 * c2e * y, 0.0);
    }
    let c30 = -0.5900435899266435; let c31 = 2.890611442640554; let c32 = -0.4570457994644658;
    let c33 = 0.3731763325901154; let c35 = 1.445305721320277;
    if (degree >= 3u) {
        g[9] = vec3<f32>(6.0 * c30 * x * y, 3.0 * c30 * (xx - yy), 0.0);
        g[10] = vec3<f32>(c31 * y * z, c31 * x * z, c31 * x * y);
        g[11] = vec3<f32>(-2.0 * c32 * x * y, c32 * (4.0 * zz - xx - 3.0 * yy), 8.0 * c32 * y * z);
        g[12] = vec3<f32>(-6.0 * c33 * x * z, -6.0 * c33 * y * z, c33 * (6.0 * zz - 3.0 * xx - 3.0 * yy));
        g[13] = vec3<f32>(c32 * (4.0 * zz - 3.0 * xx - yy), -2.0 * c32 * x * y, 8.0 * c32 * x * z);
        g[14] = vec3<f32>(2.0 * c35 * x * z, -2.0 * c35 * y * z, c35 * (xx - yy));
        g[15] = vec3<f32>(3.0 * c30 * (xx - yy), -6.0 * c30 * x * y, 0.0);
    }
    return g;
}

// G given by entries G_ij = g[j][i] (WGSL matrices are column-major).
fn quat_to_rot_vjp(q: vec4<f32>, g: mat3x3<f32>) -> vec4<f32> {
    let w = q.x; let x = q.y; let y = q.z; let z = q.w;
    let g00 = g[0][0]; let g01 = g[1][0]; let g02 = g[2][0];
    let g10 = g[0][1]; let g11 = g[1][1]; let g12 = g[2][1];
    let g20 = g[0][2]; let g21 = g[1][2]; let g22 = g[2][2];
    let gw = 2.0 * (-z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21);
    let gx = 2.0 * (y * g01 + z * g02 + y * g10 - 2.0 * x * g11 - w * g12 + z * g20 + w * g21 - 2.0 * x * g22);
    let gy = 2.0 * (-2.0 * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21 - 2.0 * y * g22);
    let gz = 2.0 * (-2.0 * z * g00 - w * g01 + x * g02 + w * g10 - 2.0 * z * g11 + y * g12 + x * g20 + y * g21);
    return vec4<f32>(gw, gx, gy, gz);
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let wid = wg_linear(wg, nwg);
    let i = wid * 256u + li;
    var cam_w0 = vec3<f32>(0.0);
    var cam_w1 = vec3<f32>(0.0);
    var cam_w2 = vec3<f32>(0.0);
    var cam_t = vec3<f32>(0.0);
    let k = frame.counts.z;
    if (i < frame.counts.x) {
        let it = load_project(i);
        var gm = vec3<f32>(0.0);
        var gq = vec4<f32>(0.0);
        var gsc = vec3<f32>(0.0);
        var gop = 0.0;
        let shb = i * 3u * k;
        for (var j = 0u; j < 3u * k; j++) { grad_sh[shb + j] = 0.0; }
        if (it.valid) {
            let gb = (frame.counts.y + i) * 10u;
            let gxy = vec2<f32>(grad2d[gb], grad2d[gb + 1u]);
            let gcon = vec3<f32>(grad2d[gb + 2u], grad2d[gb + 3u], grad2d[gb + 4u]);
            let gopac = grad2d[gb + 5u];
            let gcol = vec3<f32>(grad2d[gb + 6u], grad2d[gb + 7u], grad2d[gb + 8u]);
            let gdep = grad2d[gb + 9u];
            let w = w_mat();
            let tv = vec3<f32>(frame.w0.w, frame.w1.w, frame.w2.w);
            let mean = it.mean;

            // SH colour -> coefficients and view direction.
            let dn = normalize_or_zero(mean - frame.campos.xyz);
            let b = sh_basis(dn.xyz, frame.counts.w);
            let db = sh_basis_grad(dn.xyz, frame.counts.w);
            var g_d = vec3<f32>(0.0);
            for (var kk = 0u; kk < k; kk++) {
                let o = shb + 3u * kk;
                grad_sh[o] = b[kk] * gcol.x;
                grad_sh[o + 1u] = b[kk] * gcol.y;
                grad_sh[o + 2u] = b[kk] * gcol.z;
                let cdot = sh[o] * gcol.x + sh[o + 1u] * gcol.y + sh[o + 2u] * gcol.z;
                g_d += db[kk] * cdot;
            }
            var g_v = vec3<f32>(0.0);
            if (dn.w > 1e-12) {
                let d = dn.xyz;
                g_v = (g_d - d * dot(d, g_d)) / dn.w;
            }
            gm = g_v;
            cam_w0 += tv.x * g_v;
            cam_w1 += tv.y * g_v;
            cam_w2 += tv.z * g_v;
            cam_t += w * g_v;

            // Opacity and antialiasing compensation.
            gop = gopac * it.comp;
            var gc2 = vec3<f32>(0.0);
            if (frame.opt2.z > 0.5 && it.comp > 0.0) {
                let g_comp = gopac * it.opacity_raw;
                let det_o = it.cov2.x * it.cov2.z - it.cov2.y * it.cov2.y;
                let f = g_comp / (2.0 * it.comp);
                let a1 = f / it.det_b;
                let a2 = f * det_o / (it.det_b * it.det_b);
                gc2 = vec3<f32>(a1 * it.cov2.z - a2 * it.covb.z, -a1 * it.cov2.y + a2 * it.covb.y, a1 * it.cov2.x - a2 * it.covb.x);
            }
            // Conic = inverse(covb).
            let q = mat2x2<f32>(vec2<f32>(it.conic.x, it.conic.y), vec2<f32>(it.conic.y, it.conic.z));
            let gqm = mat2x2<f32>(vec2<f32>(gcon.x, 0.5 * gcon.y), vec2<f32>(0.5 * gcon.y, gcon.z));
            let gs = mat2x2<f32>(vec2<f32>(gc2.x, gc2.y), vec2<f32>(gc2.y, gc2.z)) - q * gqm * q;
            let g_j = 2.0 * (gs * it.jac * it.covc);
            let g_covc = transpose(it.jac) * gs * it.jac;

            // Camera-space mean.
            let pc = it.pc;
            let fx = frame.intr.x; let fy = frame.intr.y;
            let rz = 1.0 / pc.z;
            let rz2 = rz * rz;
            var g_pc = vec3<f32>(0.0, 0.0, gdep);
            g_pc.x += gxy.x * fx * rz;
            g_pc.y += gxy.y * fy * rz;
            g_pc.z -= (gxy.x * fx * pc.x + gxy.y * fy * pc.y) * rz2;
            g_pc.z -= (g_j[0][0] * fx + g_j[1][1] * fy) * rz2;
            let uxc = min(max(pc.x * rz, -frame.lim.y), frame.lim.x);
            let uyc = min(max(pc.y * rz, -frame.lim.w), frame.lim.z);
            let gj02 = g_j[2][0];
            let gj12 = g_j[2][1];
            g_pc.z += gj02 * fx * uxc * rz2 + gj12 * fy * uyc * rz2;
            if (it.unclamped.x) {
                g_pc.x -= gj02 * fx * rz2;
                g_pc.z += gj02 * fx * pc.x * rz2 * rz;
            }
            if (it.unclamped.y) {
                g_pc.y -= gj12 * fy * rz2;
                g_pc.z += gj12 * fy * pc.y * rz2 * rz;
            }

            // covc = W cov3 W^T; pc = W mean + t.
            let gw_cov = transpose(g_covc * (w * it.cov3));  // rows of g_covc W cov3
            cam_w0 += 2.0 * gw_cov[0] + g_pc.x * mean;
            cam_w1 += 2.0 * gw_cov[1] + g_pc.y * mean;
            cam_w2 += 2.0 * gw_cov[2] + g_pc.z * mean;
            cam_t += g_pc;
            gm += transpose(w) * g_pc;
            let g_cov3 = transpose(w) * g_covc * w;

            // cov3 = M M^T with M = R S.
            let g_m = g_cov3 * it.m;
            let s = it.scale;
            let g_rot = 2.0 * (g_m * mat3x3<f32>(vec3<f32>(s.x, 0.0, 0.0), vec3<f32>(0.0, s.y, 0.0), vec3<f32>(0.0, 0.0, s.z)));
            gsc = 2.0 * vec3<f32>(dot(g_m[0], it.rot[0]), dot(g_m[1], it.rot[1]), dot(g_m[2], it.rot[2]));
            let g_qn = quat_to_rot_vjp(it.qn, g_rot);
            gq = (g_qn - it.qn * dot(it.qn, g_qn)) / it.qlen;
        }
        let o = i * PARAM_STRIDE;
        grad_params[o] = gm.x; grad_params[o + 1u] = gm.y; grad_params[o + 2u] = gm.z;
        grad_params[o + 3u] = gq.x; grad_params[o + 4u] = gq.y; grad_params[o + 5u] = gq.z; grad_params[o + 6u] = gq.w;
        grad_params[o + 7u] = gsc.x; grad_params[o + 8u] = gsc.y; grad_params[o + 9u] = gsc.z;
        grad_params[o + 10u] = gop; grad_params[o + 11u] = 0.0;
    }
    s_cam[3u * li] = vec4<f32>(cam_w0, cam_w1.x);
    s_cam[3u * li + 1u] = vec4<f32>(cam_w1.yz, cam_w2.xy);
    s_cam[3u * li + 2u] = vec4<f32>(cam_w2.z, cam_t);
    workgroupBarrier();
    for (var stride = 128u; stride > 0u; stride = stride >> 1u) {
        if (li < stride) {
            for (var r = 0u; r < 3u; r++) {
                s_cam[3u * li + r] = s_cam[3u * li + r] + s_cam[3u * (li + stride) + r];
            }
        }
        workgroupBarrier();
    }
    if (li == 0u) {
        for (var r = 0u; r < 3u; r++) {
            let v = s_cam[r];
            cam_partial[12u * wid + 4u * r] = v.x;
            cam_partial[12u * wid + 4u * r + 1u] = v.y;
            cam_partial[12u * wid + 4u * r + 2u] = v.z;
            cam_partial[12u * wid + 4u * r + 3u] = v.w;
        }
    }
}
