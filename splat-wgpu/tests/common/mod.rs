//! Random test scenes and the JSON fixture readers shared by the integration tests.
#![allow(dead_code)]
use serde_json::Value;
use splat_wgpu::{sh_coeffs, Camera, CameraOf, Gaussians, GaussiansOf, OutputGradsOf, Real};

/// Small deterministic generator (SplitMix64) so the tests need no extra crates.
pub struct Rng(u64);
impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uni(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32)
    }
}

/// A camera looking roughly down +z with a small rotation and an off-centre principal point.
pub fn camera(rng: &mut Rng, width: u32, height: u32) -> Camera {
    let (ax, ay, az) = (rng.uni(-0.1, 0.1), rng.uni(-0.1, 0.1), rng.uni(-0.1, 0.1));
    // Rotation from a small axis-angle via a unit quaternion.
    let th = (ax * ax + ay * ay + az * az).sqrt();
    let (s, c) = ((th / 2.0).sin() / th, (th / 2.0).cos());
    let (w, x, y, z) = (c, ax * s, ay * s, az * s);
    let r = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ];
    let t = [rng.uni(-0.2, 0.2), rng.uni(-0.2, 0.2), rng.uni(-0.2, 0.2)];
    let f = 0.9 * width as f32;
    Camera {
        w2c: [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ],
        fx: f,
        fy: f * 1.05,
        cx: width as f32 * rng.uni(0.4, 0.6),
        cy: height as f32 * rng.uni(0.4, 0.6),
        width,
        height,
    }
}

/// Random Gaussians: overlapping, large, tiny, edge-crossing, behind-camera and a few degenerate ones.
/// `max_opacity` < 0.999 keeps the alpha clamp inactive (finite differences need smoothness).
pub fn scene(rng: &mut Rng, n: usize, degree: u32, max_opacity: f32, degenerate: bool) -> Gaussians {
    let k = sh_coeffs(degree);
    let mut g = Gaussians { sh_degree: degree, ..Default::default() };
    for i in 0..n {
        let z = rng.uni(1.5, 6.0);
        let kind = i % 10;
        let spread = if kind == 3 { 0.75 } else { 0.5 }; // kind 3: near or beyond the image edge
        let mut mean = [rng.uni(-spread, spread) * z, rng.uni(-spread, spread) * z * 0.75, z];
        if kind == 7 {
            mean[2] = -rng.uni(0.5, 3.0); // behind the camera
        }
        let base = match kind {
            0 => 0.4,   // large
            1 => 0.002, // tiny (sub-pixel)
            _ => rng.uni(0.02, 0.15),
        };
        let scales = [base * rng.uni(0.3, 1.5), base * rng.uni(0.3, 1.5), base * rng.uni(0.3, 1.5)];
        g.means.push(mean);
        g.scales.push(scales);
        g.quats_wxyz.push([rng.uni(-1.0, 1.0), rng.uni(-1.0, 1.0), rng.uni(-1.0, 1.0), rng.uni(-1.0, 1.0)]);
        g.opacities.push(rng.uni(0.05, max_opacity));
        for j in 0..k {
            let a = if j == 0 { 1.2 } else { 0.3 };
            g.sh.push([rng.uni(-a, a), rng.uni(-a, a), rng.uni(-a, a)]);
        }
    }
    if degenerate && n >= 3 {
        g.means[0][1] = f32::NAN;
        g.quats_wxyz[1] = [0.0; 4];
        g.scales[2][0] = f32::INFINITY;
    }
    g
}

/// Random output gradients (the weights of a linear loss).
pub fn out_grads<T: Real>(rng: &mut Rng, npix: usize) -> OutputGradsOf<T> {
    let mut go = OutputGradsOf::zeros(npix);
    for i in 0..npix {
        go.rgb[i] = [0, 1, 2].map(|_| T::from_f64(rng.uni(-1.0, 1.0) as f64));
        go.alpha[i] = T::from_f64(rng.uni(-1.0, 1.0) as f64);
        go.depth[i] = T::from_f64(rng.uni(-0.3, 0.3) as f64);
    }
    go
}

/// All numbers of a (nested) JSON array, flattened.
pub fn arr(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().flat_map(|x| if x.is_array() { arr(x) } else { vec![x.as_f64().unwrap()] }).collect()
}

/// A (nested) JSON array as rows of K numbers.
pub fn chunks<const K: usize>(v: &Value) -> Vec<[f64; K]> {
    arr(v).chunks(K).map(|c| c.try_into().unwrap()).collect()
}

/// A fixture camera: `{w2c: 4x4, fx, fy, cx, cy, width, height}`.
pub fn json_camera(c: &Value) -> CameraOf<f64> {
    let w2c = chunks::<4>(&c["w2c"]);
    CameraOf::<f64> {
        w2c: [w2c[0], w2c[1], w2c[2], w2c[3]],
        fx: c["fx"].as_f64().unwrap(),
        fy: c["fy"].as_f64().unwrap(),
        cx: c["cx"].as_f64().unwrap(),
        cy: c["cy"].as_f64().unwrap(),
        width: c["width"].as_u64().unwrap() as u32,
        height: c["height"].as_u64().unwrap() as u32,
    }
}

/// A fixture scene's Gaussians: `{means, quats_wxyz, scales, opacities, sh, sh_degree}`.
pub fn json_gaussians(s: &Value) -> GaussiansOf<f64> {
    GaussiansOf::<f64> {
        means: chunks(&s["means"]),
        quats_wxyz: chunks(&s["quats_wxyz"]),
        scales: chunks(&s["scales"]),
        opacities: arr(&s["opacities"]),
        sh: chunks(&s["sh"]),
        sh_degree: s["sh_degree"].as_u64().unwrap() as u32,
    }
}

/// Every gradient (Gaussians and w2c) as raw f32 bits, NaN-safe, for bit-for-bit comparisons of GPU backwards.
pub fn grad_bits(g: &splat_wgpu::Gradients) -> Vec<u32> {
    g.means
        .iter()
        .flatten()
        .chain(g.quats_wxyz.iter().flatten())
        .chain(g.scales.iter().flatten())
        .chain(g.opacities.iter())
        .chain(g.sh.iter().flatten())
        .chain(g.w2c.iter().flatten())
        .map(|v| v.to_bits())
        .collect()
}

/// Panics with the number of differing entries (and the first) unless two backwards agree bit for bit.
pub fn assert_same_bits(a: &splat_wgpu::Gradients, b: &splat_wgpu::Gradients, what: &str) {
    let (x, y) = (grad_bits(a), grad_bits(b));
    assert_eq!(x.len(), y.len(), "{what}: gradient sizes differ");
    let diff: Vec<usize> = (0..x.len()).filter(|&i| x[i] != y[i]).collect();
    if let Some(&i) = diff.first() {
        panic!(
            "{what}: {} of {} gradient entries differ in their bits; first at {i}: {:e} vs {:e}",
            diff.len(),
            x.len(),
            f32::from_bits(x[i]),
            f32::from_bits(y[i])
        );
    }
}
