// Backward of the compositing, tile-parallel: each pixel replays its Gaussians back to front (recovering T by
// division) and adds its share of every Gaussian's 2D gradient with float atomics into grad2d (stride 10:
// xy, conic abc, opacity, rgb, depth).
@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> proj: array<f32>;
@group(0) @binding(2) var<storage, read> isect_gid: array<u32>;
@group(0) @binding(3) var<storage, read> ranges: array<u32>;
@group(0) @binding(4) var<storage, read> state: array<u32>;
@group(0) @binding(5) var<storage, read> grad_out: array<f32>;   // per pixel: rgb, alpha, depth
// binding 6 (grad2d) and add_grad() are prepended by the host: native atomic<f32> or a CAS loop.

var<workgroup> s_xy: array<vec2<f32>, 256>;
var<workgroup> s_conic_op: array<vec4<f32>, 256>;
var<workgroup> s_color_depth: array<vec4<f32>, 256>;
var<workgroup> s_gid: array<u32, 256>;
var<workgroup> max_last: atomic<u32>;
var<workgroup> s_flag: u32;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let px = wg.x * TILE + li % TILE;
    let py = (frame.band.x + wg.y) * TILE + li / TILE;
    let inside = px < frame.dims.x && py < frame.dims.y;
    let t = wg.y * frame.dims.z + wg.x;
    let start = ranges[2u * t];
    let end = ranges[2u * t + 1u];
    let pix = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let amin = frame.opt.y;
    let amax = frame.opt.z;
    var tr = 1.0;
    var last = 0u;
    var g_c = vec3<f32>(0.0);
    var g_a = 0.0;
    var g_d = 0.0;
    if (inside) {
        let p = py * frame.dims.x + px;
        tr = bitcast<f32>(state[2u * p]);
        last = state[2u * p + 1u];
        g_c = vec3<f32>(grad_out[5u * p], grad_out[5u * p + 1u], grad_out[5u * p + 2u]);
        g_a = grad_out[5u * p + 3u];
        g_d = grad_out[5u * p + 4u];
    }
    let t_n = tr;
    let tail = dot(g_c, frame.bg.xyz) * t_n - g_a * t_n;
    var s_c = 0.0;
    if (li == 0u) { atomicStore(&max_last, 0u); }
    workgroupBarrier();
    atomicMax(&max_last, last);
    workgroupBarrier();
    if (li == 0u) { s_flag = atomicLoad(&max_last); }
    let stop = workgroupUniformLoad(&s_flag);
    let nb = (end - start + 255u) / 256u;
    for (var bb = 0u; bb < nb; bb++) {
        let base = start + (nb - 1u - bb) * 256u;
        if (base >= stop) { continue; }
        let idx = base + li;
        workgroupBarrier();
        if (idx < end) {
            let gid = isect_gid[idx];
            let o = gid * PROJ_STRIDE;
            s_gid[li] = gid;
            s_xy[li] = vec2<f32>(proj[o], proj[o + 1u]);
            s_conic_op[li] = vec4<f32>(proj[o + 2u], proj[o + 3u], proj[o + 4u], proj[o + 5u]);
            s_color_depth[li] = vec4<f32>(proj[o + 6u], proj[o + 7u], proj[o + 8u], proj[o + 9u]);
        }
        workgroupBarrier();
        let count = min(256u, end - base);
        for (var kk = count; kk > 0u; kk--) {
            let k = kk - 1u;
            if (base + k >= last) { continue; }
            let delta = s_xy[k] - pix;
            let co = s_conic_op[k];
            let sigma = 0.5 * (co.x * delta.x * delta.x + co.z * delta.y * delta.y) + co.y * delta.x * delta.y;
            if (sigma < 0.0) { continue; }
            let vis = exp(-sigma);
            let raw = co.w * vis;
            let alpha = min(amax, raw);
            if (alpha < amin) { continue; }
            let one_m = 1.0 - alpha;
            let tj = tr / one_m;
            let w = alpha * tj;
            let cd = s_color_depth[k];
            let used = max(cd.xyz, vec3<f32>(0.0));
            let gb = s_gid[k] * 10u;
            for (var ch = 0u; ch < 3u; ch++) {
                if (cd[ch] > 0.0) { add_grad(gb + 6u + ch, g_c[ch] * w); }
            }
            add_grad(gb + 9u, g_d * w);
            let own = dot(g_c, used) + g_d * cd.w;
            let g_alpha = tj * own - (s_c + tail) / one_m;
            s_c += own * w;
            tr = tj;
            if (raw <= amax) {
                add_grad(gb + 5u, vis * g_alpha);
                let g_s = -raw * g_alpha;
                add_grad(gb + 2u, 0.5 * g_s * delta.x * delta.x);
                add_grad(gb + 3u, g_s * delta.x * delta.y);
                add_grad(gb + 4u, 0.5 * g_s * delta.y * delta.y);
                add_grad(gb, g_s * (co.x * delta.x + co.y * delta.y));
                add_grad(gb + 1u, g_s * (co.y * delta.x + co.z * delta.y));
            }
        }
    }
}
