// Exclusive prefix sum, hierarchical: scan_block scans 256-element blocks in place and writes each block's
// total to `sums`; after `sums` is scanned the same way, scan_add adds the block offsets back.
struct ScanParams {
    n: u32,
    wgx: u32,
    pad0: u32,
    pad1: u32,
};
@group(0) @binding(0) var<uniform> sc: ScanParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> sums: array<u32>;

var<workgroup> tmp: array<u32, 256>;

@compute @workgroup_size(256)
fn scan_block(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let block = wg.y * nwg.x + wg.x;
    let nblocks = (sc.n + 255u) / 256u;
    if (block >= nblocks) { return; }
    let i = block * 256u + li;
    var v = 0u;
    if (i < sc.n) { v = data[i]; }
    tmp[li] = v;
    workgroupBarrier();
    for (var off = 1u; off < 256u; off = off << 1u) {
        var add = 0u;
        if (li >= off) { add = tmp[li - off]; }
        workgroupBarrier();
        tmp[li] = tmp[li] + add;
        workgroupBarrier();
    }
    if (i < sc.n) { data[i] = tmp[li] - v; }
    if (li == 255u) { sums[block] = tmp[255]; }
}

@compute @workgroup_size(256)
fn scan_add(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let block = wg.y * nwg.x + wg.x;
    let i = block * 256u + li;
    if (i < sc.n) { data[i] = data[i] + sums[block]; }
}
