// Shared declarations: the frame uniforms and the EWA projection of one Gaussian (mirrors src/cpu/project.rs).
struct Frame {
    w0: vec4<f32>,      // w2c row 0 (R00 R01 R02 t0)
    w1: vec4<f32>,
    w2: vec4<f32>,
    campos: vec4<f32>,  // camera centre in world
    intr: vec4<f32>,    // fx fy cx cy
    lim: vec4<f32>,     // Jacobian clamp: x_pos x_neg y_pos y_neg
    img: vec4<f32>,     // width height near far
    opt: vec4<f32>,     // eps2d alpha_min alpha_max t_min
    opt2: vec4<f32>,    // extent_sigma radius_clip antialiased opacity_aware
    bg: vec4<f32>,
    dims: vec4<u32>,    // width height tiles_x tiles_y
    counts: vec4<u32>,  // chunk_len chunk_base sh_k sh_degree
    band: vec4<u32>,    // ty0 ty1 n_total band_intersections
};

const TILE: u32 = 16u;
const PARAM_STRIDE: u32 = 12u;  // mean xyz, quat wxyz, scale xyz, opacity, pad
const PROJ_STRIDE: u32 = 12u;   // x y ca cb cc opacity r g b depth rx ry (rx < 0: culled)

fn w_mat() -> mat3x3<f32> {
    // Columns of W are the first three entries of each column of the rows.
    return transpose(mat3x3<f32>(frame.w0.xyz, frame.w1.xyz, frame.w2.xyz));
}

fn is_finite(v: f32) -> bool {
    // NaN fails both comparisons; +-inf fails the bound.
    return abs(v) <= 3.4028234e38;
}

fn clamp_tile(v: f32, hi: u32) -> u32 {
    if (v <= 0.0) { return 0u; }
    if (v >= f32(hi)) { return hi; }
    return u32(v);
}

// Linear id of a workgroup in a 2D dispatch (x is capped at 65535 workgroups).
fn wg_linear(wg: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wg.y * nwg.x + wg.x;
}
