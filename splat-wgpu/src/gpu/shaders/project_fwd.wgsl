@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read> sh: array<f32>;
@group(0) @binding(3) var<storage, read_write> proj: array<f32>;
@group(0) @binding(4) var<storage, read_write> keys: array<u32>;
@group(0) @binding(5) var<storage, read_write> vals: array<u32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = wg_linear(wg, nwg) * 256u + li;
    if (i >= frame.counts.x) { return; }
    let gid = frame.counts.y + i;
    let it = load_project(i);
    let o = gid * PROJ_STRIDE;
    vals[gid] = gid;
    if (!it.valid) {
        keys[gid] = 0xffffffffu;
        proj[o + 10u] = -1.0;
        proj[o + 11u] = -1.0;
        return;
    }
    keys[gid] = bitcast<u32>(it.depth);
    proj[o] = it.xy.x; proj[o + 1u] = it.xy.y;
    proj[o + 2u] = it.conic.x; proj[o + 3u] = it.conic.y; proj[o + 4u] = it.conic.z;
    proj[o + 5u] = it.opacity;
    proj[o + 6u] = it.color.x; proj[o + 7u] = it.color.y; proj[o + 8u] = it.color.z;
    proj[o + 9u] = it.depth;
    proj[o + 10u] = it.radius.x; proj[o + 11u] = it.radius.y;
}
