// One 4-bit pass of a stable LSD radix sort of (key, value) pairs, blocks of 256 elements.
// sort_count: per-block digit histograms, stored digit-major (hist[d * nblocks + block]) so that an
// exclusive scan of `hist` gives every block's output offset per digit.
// sort_scatter: stable scatter using each element's rank among equal digits earlier in its block.
struct SortParams {
    n: u32,
    shift: u32,
    nblocks: u32,
    wgx: u32,
};
@group(0) @binding(0) var<uniform> sp: SortParams;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;
@group(0) @binding(3) var<storage, read> vals_in: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> vals_out: array<u32>;

var<workgroup> local_hist: array<atomic<u32>, 16>;
var<workgroup> ranks: array<vec4<u32>, 256>;

@compute @workgroup_size(256)
fn sort_count(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let block = wg.y * nwg.x + wg.x;
    if (block >= sp.nblocks) { return; }
    if (li < 16u) { atomicStore(&local_hist[li], 0u); }
    workgroupBarrier();
    let i = block * 256u + li;
    if (i < sp.n) {
        atomicAdd(&local_hist[(keys_in[i] >> sp.shift) & 15u], 1u);
    }
    workgroupBarrier();
    if (li < 16u) {
        hist[li * sp.nblocks + block] = atomicLoad(&local_hist[li]);
    }
}

// One-hot of a digit packed as 16 8-bit fields in a vec4<u32>.
fn one_hot(d: u32) -> vec4<u32> {
    var v = vec4<u32>(0u);
    if (d < 16u) { v[d >> 2u] = 1u << ((d & 3u) * 8u); }
    return v;
}

@compute @workgroup_size(256)
fn sort_scatter(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let block = wg.y * nwg.x + wg.x;
    if (block >= sp.nblocks) { return; }
    let i = block * 256u + li;
    var digit = 16u;
    var key = 0u;
    if (i < sp.n) {
        key = keys_in[i];
        digit = (key >> sp.shift) & 15u;
    }
    let own = one_hot(digit);
    ranks[li] = own;
    workgroupBarrier();
    // Hillis-Steele inclusive scan; the packed fields may wrap mod 2^32 but the exclusive result fits.
    for (var off = 1u; off < 256u; off = off << 1u) {
        var add = vec4<u32>(0u);
        if (li >= off) { add = ranks[li - off]; }
        workgroupBarrier();
        ranks[li] = ranks[li] + add;
        workgroupBarrier();
    }
    if (i < sp.n) {
        let excl = ranks[li] - own;
        let rank = (excl[digit >> 2u] >> ((digit & 3u) * 8u)) & 255u;
        let dst = hist[digit * sp.nblocks + block] + rank;
        keys_out[dst] = key;
        vals_out[dst] = vals_in[i];
    }
}
