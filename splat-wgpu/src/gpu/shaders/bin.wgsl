// Tile binning of depth-sorted Gaussians for one band of tile rows [band.x, band.y).
@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> proj: array<f32>;
@group(0) @binding(2) var<storage, read> sorted_gid: array<u32>;
@group(0) @binding(3) var<storage, read_write> counts: array<u32>;    // band_count: out; map: scanned offsets
@group(0) @binding(4) var<storage, read_write> isect_tile: array<u32>;
@group(0) @binding(5) var<storage, read_write> isect_gid: array<u32>;

// Tile rectangle of a projected Gaussian clipped to the band; empty when culled.
fn band_rect(gid: u32) -> vec4<u32> {
    let o = gid * PROJ_STRIDE;
    let rx = proj[o + 10u];
    let ry = proj[o + 11u];
    if (rx < 0.0) { return vec4<u32>(0u); }
    let x = proj[o]; let y = proj[o + 1u];
    let t = f32(TILE);
    let x0 = clamp_tile(floor(x / t - rx / t), frame.dims.z);
    let x1 = clamp_tile(ceil(x / t + rx / t), frame.dims.z);
    let y0 = max(clamp_tile(floor(y / t - ry / t), frame.dims.w), frame.band.x);
    let y1 = min(clamp_tile(ceil(y / t + ry / t), frame.dims.w), frame.band.y);
    if (x1 <= x0 || y1 <= y0) { return vec4<u32>(0u); }
    return vec4<u32>(x0, x1, y0, y1);
}

// Mirrors tile_hit in src/cpu/raster.rs: can any pixel centre of tile (tx, ty) reach alpha >= alpha_min?
fn tile_hit(gid: u32, tx: u32, ty: u32) -> bool {
    let o = gid * PROJ_STRIDE;
    let m = vec2<f32>(proj[o], proj[o + 1u]);
    let a = proj[o + 2u]; let b = proj[o + 3u]; let c = proj[o + 4u];
    let t = f32(TILE);
    let x0 = f32(tx) * t + 0.5;
    let x1 = x0 + t - 1.0;
    let y0 = f32(ty) * t + 0.5;
    let y1 = y0 + t - 1.0;
    if (m.x >= x0 && m.x <= x1 && m.y >= y0 && m.y <= y1) { return true; }
    let thr = log(proj[o + 5u] / frame.opt.y) + 1e-3;
    var best = 3.4e38;
    for (var e = 0u; e < 2u; e++) {
        let dx = m.x - select(x0, x1, e == 1u);
        let dy = min(max(-(b * dx) / c, m.y - y1), m.y - y0);
        best = min(best, 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy);
        let dy2 = m.y - select(y0, y1, e == 1u);
        let dx2 = min(max(-(b * dy2) / a, m.x - x1), m.x - x0);
        best = min(best, 0.5 * (a * dx2 * dx2 + c * dy2 * dy2) + b * dx2 * dy2);
    }
    return !(best > thr);
}

@compute @workgroup_size(256)
fn band_count(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = wg_linear(wg, nwg) * 256u + li;
    if (i > frame.band.z) { return; }
    if (i == frame.band.z) { counts[i] = 0u; return; }  // extra slot: its exclusive sum is the total
    let gid = sorted_gid[i];
    let r = band_rect(gid);
    var n = 0u;
    for (var ty = r.z; ty < r.w; ty++) {
        for (var tx = r.x; tx < r.y; tx++) {
            if (tile_hit(gid, tx, ty)) { n++; }
        }
    }
    counts[i] = n;
}

@compute @workgroup_size(256)
fn map_isect(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = wg_linear(wg, nwg) * 256u + li;
    if (i >= frame.band.z) { return; }
    let gid = sorted_gid[i];
    let r = band_rect(gid);
    var o = counts[i];
    for (var ty = r.z; ty < r.w; ty++) {
        for (var tx = r.x; tx < r.y; tx++) {
            if (tile_hit(gid, tx, ty)) {
                isect_tile[o] = (ty - frame.band.x) * frame.dims.z + tx;
                isect_gid[o] = gid;
                o++;
            }
        }
    }
}

// ranges[2 t], ranges[2 t + 1]: [start, end) of band-local tile t in the tile-sorted intersections.
@compute @workgroup_size(256)
fn tile_ranges(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = wg_linear(wg, nwg) * 256u + li;
    let m = frame.band.w;
    if (i >= m) { return; }
    let t = isect_tile[i];
    if (i == 0u || isect_tile[i - 1u] != t) { counts[2u * t] = i; }
    if (i == m - 1u || isect_tile[i + 1u] != t) { counts[2u * t + 1u] = i + 1u; }
}
