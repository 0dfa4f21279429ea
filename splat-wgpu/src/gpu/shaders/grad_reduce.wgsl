// Deterministic per-Gaussian sum of the rasterizer backward's per-intersection gradients, one band at a time.
// grad_iota: order[i] = i for the band's m intersections, the values carried by the stable radix sort of the
// band's Gaussian ids (a copy of isect_gid). tile_ranges (bin.wgsl) then writes each id's [start, end) of the
// sorted ids into gid_ranges. grad_reduce: one thread per Gaussian adds its intersections' 10 floats in list
// order (ascending position = tile order) to grad2d. Bands run one after another, so grad2d[i] is owned by
// thread i alone: no atomics, and the same inputs give the same bits.
@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> gid_ranges: array<u32>;
@group(0) @binding(2) var<storage, read_write> order: array<u32>;
@group(0) @binding(3) var<storage, read> isect_grad: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad2d: array<f32>;

@compute @workgroup_size(256)
fn grad_iota(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = wg_linear(wg, nwg) * 256u + li;
    if (i < frame.band.w) { order[i] = i; }
}

@compute @workgroup_size(256)
fn grad_reduce(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = wg_linear(wg, nwg) * 256u + li;
    if (i >= frame.band.z) { return; }
    let r0 = gid_ranges[2u * i];
    let r1 = gid_ranges[2u * i + 1u];
    if (r1 <= r0) { return; }
    let gb = 10u * i;
    var a = vec4<f32>(grad2d[gb], grad2d[gb + 1u], grad2d[gb + 2u], grad2d[gb + 3u]);
    var b = vec4<f32>(grad2d[gb + 4u], grad2d[gb + 5u], grad2d[gb + 6u], grad2d[gb + 7u]);
    var c = vec2<f32>(grad2d[gb + 8u], grad2d[gb + 9u]);
    for (var k = r0; k < r1; k++) {
        let o = 10u * order[k];
        a += vec4<f32>(isect_grad[o], isect_grad[o + 1u], isect_grad[o + 2u], isect_grad[o + 3u]);
        b += vec4<f32>(isect_grad[o + 4u], isect_grad[o + 5u], isect_grad[o + 6u], isect_grad[o + 7u]);
        c += vec2<f32>(isect_grad[o + 8u], isect_grad[o + 9u]);
    }
    grad2d[gb] = a.x; grad2d[gb + 1u] = a.y; grad2d[gb + 2u] = a.z; grad2d[gb + 3u] = a.w;
    grad2d[gb + 4u] = b.x; grad2d[gb + 5u] = b.y; grad2d[gb + 6u] = b.z; grad2d[gb + 7u] = b.w;
    grad2d[gb + 8u] = c.x; grad2d[gb + 9u] = c.y;
}
