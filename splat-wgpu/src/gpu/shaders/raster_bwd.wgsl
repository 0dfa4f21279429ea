// Backward of the compositing, tile-parallel. One workgroup per tile; its 256 threads form 8 groups of 32,
// each group owning 32 pixels of the tile. Gaussians are taken in batches of 32 from the back; in a batch,
// thread t of a group owns Gaussian t and meets pixel p at step p + t (diagonal schedule), so every pixel
// still sees the batch back to front while each thread sums its Gaussian's gradient over the group's
// pixels in registers. T is recovered by division. The 8 groups' sums of a Gaussian are then added in
// workgroup memory in a fixed order (group 0 to 7) and written, without atomics, to isect_grad at the
// intersection's position in the band's tile-sorted list (stride 10: xy, conic abc, opacity, rgb, depth).
// Every position belongs to one tile and one batch, so each is written once; positions a tile never reaches
// stay as the host cleared them (zero). grad_reduce.wgsl then sums each Gaussian's positions in list order,
// so the backward is bit-deterministic.
@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> proj: array<f32>;
@group(0) @binding(2) var<storage, read> isect_gid: array<u32>;
@group(0) @binding(3) var<storage, read> ranges: array<u32>;
@group(0) @binding(4) var<storage, read> state: array<u32>;
@group(0) @binding(5) var<storage, read> grad_out: array<f32>;   // per pixel: rgb, alpha, depth
@group(0) @binding(6) var<storage, read_write> isect_grad: array<f32>;  // 10 per intersection of the band

const BATCH: u32 = 32u;

// Per pixel of the tile: current T, the running sum behind it, and the pixel's constants.
var<workgroup> px_t: array<f32, 256>;
var<workgroup> px_s: array<f32, 256>;
var<workgroup> px_last: array<u32, 256>;
var<workgroup> px_g: array<vec4<f32>, 256>;     // g_rgb, g_depth
var<workgroup> px_tail: array<f32, 256>;
// The batch's Gaussians.
var<workgroup> s_xy: array<vec2<f32>, BATCH>;
var<workgroup> s_conic_op: array<vec4<f32>, BATCH>;
var<workgroup> s_color_depth: array<vec4<f32>, BATCH>;
// The fixed-order sum over the 8 groups, 5 components at a time (about 14.3 KiB of workgroup memory in all,
// under the 16 KiB WebGPU default).
var<workgroup> s_red4: array<vec4<f32>, 256>;
var<workgroup> s_red1: array<f32, 256>;

// Lane `lane`'s five partial gradients summed over the 256 / BATCH groups in a fixed order (group 0 first), written to
// isect_grad[at..at + 5]: no float atomics, so a backward is bit-reproducible.
fn store_group_sum(lane: u32, at: u32) {
    var a = s_red4[lane];
    var b = s_red1[lane];
    for (var k = 1u; k < 256u / BATCH; k++) {
        a += s_red4[k * BATCH + lane];
        b += s_red1[k * BATCH + lane];
    }
    isect_grad[at] = a.x;
    isect_grad[at + 1u] = a.y;
    isect_grad[at + 2u] = a.z;
    isect_grad[at + 3u] = a.w;
    isect_grad[at + 4u] = b;
}
var<workgroup> max_last: atomic<u32>;
var<workgroup> s_flag: u32;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let t = wg.y * frame.dims.z + wg.x;
    let start = ranges[2u * t];
    let end = ranges[2u * t + 1u];
    let amin = frame.opt.y;
    let amax = frame.opt.z;
    // This thread's own pixel: load its state into workgroup memory.
    {
        let px = wg.x * TILE + li % TILE;
        let py = (frame.band.x + wg.y) * TILE + li / TILE;
        var tr = 1.0;
        var last = 0u;
        var g = vec4<f32>(0.0);
        var g_a = 0.0;
        if (px < frame.dims.x && py < frame.dims.y) {
            let p = py * frame.dims.x + px;
            tr = bitcast<f32>(state[2u * p]);
            last = state[2u * p + 1u];
            g = vec4<f32>(grad_out[5u * p], grad_out[5u * p + 1u], grad_out[5u * p + 2u], grad_out[5u * p + 4u]);
            g_a = grad_out[5u * p + 3u];
        }
        px_t[li] = tr;
        px_s[li] = 0.0;
        px_last[li] = last;
        px_g[li] = g;
        px_tail[li] = dot(g.xyz, frame.bg.xyz) * tr - g_a * tr;
        if (li == 0u) { atomicStore(&max_last, 0u); }
        workgroupBarrier();
        atomicMax(&max_last, last);
    }
    workgroupBarrier();
    if (li == 0u) { s_flag = atomicLoad(&max_last); }
    let stop = min(workgroupUniformLoad(&s_flag), end);
    if (stop <= start) { return; }
    let group = li / BATCH;
    let lane = li % BATCH;
    // Batches [lo, hi) from the back of the used part of the range.
    var hi = stop;
    loop {
        if (hi <= start) { break; }
        let lo = max(start, select(0u, hi - BATCH, hi >= BATCH));
        let count = hi - lo;
        workgroupBarrier();
        if (li < count) {
            let gid = isect_gid[hi - 1u - li];  // lane 0 = back-most
            let o = gid * PROJ_STRIDE;
            s_xy[li] = vec2<f32>(proj[o], proj[o + 1u]);
            s_conic_op[li] = vec4<f32>(proj[o + 2u], proj[o + 3u], proj[o + 4u], proj[o + 5u]);
            s_color_depth[li] = vec4<f32>(proj[o + 6u], proj[o + 7u], proj[o + 8u], proj[o + 9u]);
        }
        workgroupBarrier();
        let j = hi - 1u - lane;  // index of this lane's Gaussian in the intersection list
        let mine = lane < count;
        var xy = vec2<f32>(0.0);
        var co = vec4<f32>(0.0);
        var cd = vec4<f32>(0.0);
        if (mine) { xy = s_xy[lane]; co = s_conic_op[lane]; cd = s_color_depth[lane]; }
        let used = max(cd.xyz, vec3<f32>(0.0));
        var g_xy = vec2<f32>(0.0);
        var g_con = vec3<f32>(0.0);
        var g_op = 0.0;
        var g_col = vec3<f32>(0.0);
        var g_dep = 0.0;
        for (var step = 0u; step < 2u * BATCH - 1u; step++) {
            if (mine && step >= lane && step - lane < BATCH) {
                let q = group * BATCH + (step - lane);  // pixel index in the tile
                if (j < px_last[q]) {
                    let pix = vec2<f32>(f32(wg.x * TILE + q % TILE) + 0.5, f32((frame.band.x + wg.y) * TILE + q / TILE) + 0.5);
                    let delta = xy - pix;
                    let sigma = 0.5 * (co.x * delta.x * delta.x + co.z * delta.y * delta.y) + co.y * delta.x * delta.y;
                    let vis = exp(-sigma);
                    let raw = co.w * vis;
                    let alpha = min(amax, raw);
                    if (sigma >= 0.0 && alpha >= amin) {
                        let one_m = 1.0 - alpha;
                        let tj = px_t[q] / one_m;
                        let w = alpha * tj;
                        let g = px_g[q];
                        g_col += select(vec3<f32>(0.0), g.xyz * w, cd.xyz > vec3<f32>(0.0));
                        g_dep += g.w * w;
                        let own = dot(g.xyz, used) + g.w * cd.w;
                        let g_alpha = tj * own - (px_s[q] + px_tail[q]) / one_m;
                        px_s[q] = px_s[q] + own * w;
                        px_t[q] = tj;
                        if (raw <= amax) {
                            g_op += vis * g_alpha;
                            let g_s = -raw * g_alpha;
                            g_con += vec3<f32>(0.5 * g_s * delta.x * delta.x, g_s * delta.x * delta.y, 0.5 * g_s * delta.y * delta.y);
                            g_xy += g_s * vec2<f32>(co.x * delta.x + co.y * delta.y, co.y * delta.x + co.z * delta.y);
                        }
                    }
                }
            }
            workgroupBarrier();
        }
        // Sum over the groups in a fixed order: thread `lane` of group 0 adds groups 0..7 of its lane.
        s_red4[li] = vec4<f32>(g_xy, g_con.xy);
        s_red1[li] = g_con.z;
        workgroupBarrier();
        let ob = 10u * j;  // used where li < count, i.e. li == lane in group 0: j is that Gaussian's position
        if (li < count) {
            store_group_sum(li, ob);
        }
        workgroupBarrier();
        s_red4[li] = vec4<f32>(g_op, g_col);
        s_red1[li] = g_dep;
        workgroupBarrier();
        if (li < count) {
            store_group_sum(li, ob + 5u);
        }
        hi = lo;
    }
}
