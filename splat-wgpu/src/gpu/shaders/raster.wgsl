// Front-to-back compositing: one workgroup per 16x16 tile of the band, one thread per pixel; Gaussians are
// loaded in batches of 256 into workgroup memory.
@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> proj: array<f32>;
@group(0) @binding(2) var<storage, read> isect_gid: array<u32>;
@group(0) @binding(3) var<storage, read> ranges: array<u32>;
@group(0) @binding(4) var<storage, read_write> out_rgba: array<f32>;
@group(0) @binding(5) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(6) var<storage, read_write> state: array<u32>;   // per pixel: bits of T, end of last contributor

var<workgroup> s_xy: array<vec2<f32>, 256>;
var<workgroup> s_conic_op: array<vec4<f32>, 256>;
var<workgroup> s_color_depth: array<vec4<f32>, 256>;
// sigma beyond which alpha is surely below alpha_min: ln(o / alpha_min) plus a margin, so that the exact
// test below still decides every case near the threshold (the CPU reference makes the same decisions).
var<workgroup> s_sigma_skip: array<f32, 256>;
var<workgroup> done_count: atomic<u32>;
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
    let tmin = frame.opt.w;
    var tr = 1.0;
    var c = vec3<f32>(0.0);
    var d = 0.0;
    var last = 0u;
    var done = !inside;
    if (li == 0u) { atomicStore(&done_count, 0u); }
    workgroupBarrier();
    if (done) { atomicAdd(&done_count, 1u); }
    let nb = (end - start + 255u) / 256u;
    for (var b = 0u; b < nb; b++) {
        if (li == 0u) { s_flag = atomicLoad(&done_count); }
        let all_done = workgroupUniformLoad(&s_flag);
        if (all_done >= 256u) { break; }
        let base = start + b * 256u;
        let idx = base + li;
        if (idx < end) {
            let o = isect_gid[idx] * PROJ_STRIDE;
            s_xy[li] = vec2<f32>(proj[o], proj[o + 1u]);
            s_conic_op[li] = vec4<f32>(proj[o + 2u], proj[o + 3u], proj[o + 4u], proj[o + 5u]);
            s_color_depth[li] = vec4<f32>(proj[o + 6u], proj[o + 7u], proj[o + 8u], proj[o + 9u]);
            s_sigma_skip[li] = log(proj[o + 5u] / amin) + 1e-3;
        }
        workgroupBarrier();
        let count = min(256u, end - base);
        for (var k = 0u; k < count; k++) {
            if (done) { break; }
            let delta = s_xy[k] - pix;
            let co = s_conic_op[k];
            let sigma = 0.5 * (co.x * delta.x * delta.x + co.z * delta.y * delta.y) + co.y * delta.x * delta.y;
            if (sigma < 0.0 || sigma > s_sigma_skip[k]) { continue; }
            let alpha = min(amax, co.w * exp(-sigma));
            if (alpha < amin) { continue; }
            let next_t = tr * (1.0 - alpha);
            if (next_t <= tmin) {
                done = true;
                atomicAdd(&done_count, 1u);
                break;
            }
            let w = alpha * tr;
            let cd = s_color_depth[k];
            c += max(cd.xyz, vec3<f32>(0.0)) * w;
            d += cd.w * w;
            tr = next_t;
            last = base + k + 1u;
        }
        workgroupBarrier();
    }
    if (inside) {
        let p = py * frame.dims.x + px;
        let rgb = c + tr * frame.bg.xyz;
        out_rgba[4u * p] = rgb.x;
        out_rgba[4u * p + 1u] = rgb.y;
        out_rgba[4u * p + 2u] = rgb.z;
        out_rgba[4u * p + 3u] = 1.0 - tr;
        out_depth[p] = d;
        state[2u * p] = bitcast<u32>(tr);
        state[2u * p + 1u] = last;
    }
}
