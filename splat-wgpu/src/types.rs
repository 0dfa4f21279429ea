//! Public data types shared by the CPU reference and the GPU renderer.
use crate::real::Real;
use anyhow::{bail, Result};

/// Gaussians in gsplat's activated convention:
/// - `means`: world positions;
/// - `quats_wxyz`: rotation quaternions (w, x, y, z), need not be normalised;
/// - `scales`: **linear** per-axis standard deviations (not log);
/// - `opacities`: **activated** opacities in [0, 1] (not logit);
/// - `sh`: spherical-harmonic coefficients, `(sh_degree+1)^2` entries per Gaussian, each `[r, g, b]`,
///   laid out `[gaussian][coefficient]` (gsplat's `[N, K, 3]`), INRIA basis order; colour = SH + 0.5,
///   clamped at 0 before compositing.
#[derive(Clone, Debug, Default)]
pub struct GaussiansOf<T> {
    pub means: Vec<[T; 3]>,
    pub quats_wxyz: Vec<[T; 4]>,
    pub scales: Vec<[T; 3]>,
    pub opacities: Vec<T>,
    pub sh: Vec<[T; 3]>,
    pub sh_degree: u32,
}
pub type Gaussians = GaussiansOf<f32>;

/// Number of SH coefficients per colour channel for a degree.
pub fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// The SH degree-0 constant; `sh_dc = (rgb - 0.5) / SH_C0`.
pub const SH_C0: f64 = 0.282_094_791_773_878_14;

impl<T: Real> GaussiansOf<T> {
    pub fn len(&self) -> usize {
        self.means.len()
    }
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
    pub fn num_sh(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }
    /// Checks that every array has the length the number of means implies.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        if self.sh_degree > 3 {
            bail!("sh_degree {} is not supported (0..=3)", self.sh_degree);
        }
        if self.quats_wxyz.len() != n || self.scales.len() != n || self.opacities.len() != n {
            bail!(
                "Gaussians arrays disagree: {} means, {} quats, {} scales, {} opacities",
                n,
                self.quats_wxyz.len(),
                self.scales.len(),
                self.opacities.len()
            );
        }
        if self.sh.len() != n * self.num_sh() {
            bail!("Gaussians.sh has {} entries, expected {} ({} per Gaussian for degree {})", self.sh.len(), n * self.num_sh(), self.num_sh(), self.sh_degree);
        }
        Ok(())
    }
    pub fn cast<U: Real>(&self) -> GaussiansOf<U> {
        let c = |v: T| U::from_f64(v.to_f64());
        GaussiansOf {
            means: self.means.iter().map(|a| a.map(c)).collect(),
            quats_wxyz: self.quats_wxyz.iter().map(|a| a.map(c)).collect(),
            scales: self.scales.iter().map(|a| a.map(c)).collect(),
            opacities: self.opacities.iter().map(|&a| c(a)).collect(),
            sh: self.sh.iter().map(|a| a.map(c)).collect(),
            sh_degree: self.sh_degree,
        }
    }
}

/// A pinhole camera in OpenCV axes (x right, y down, z forward); pixel centres at +0.5.
/// `w2c` is the world-to-camera matrix, row-major; only its top three rows are used.
#[derive(Clone, Copy, Debug)]
pub struct CameraOf<T> {
    pub w2c: [[T; 4]; 4],
    pub fx: T,
    pub fy: T,
    pub cx: T,
    pub cy: T,
    pub width: u32,
    pub height: u32,
}
pub type Camera = CameraOf<f32>;

impl<T: Real> CameraOf<T> {
    pub fn cast<U: Real>(&self) -> CameraOf<U> {
        let c = |v: T| U::from_f64(v.to_f64());
        CameraOf { w2c: self.w2c.map(|r| r.map(c)), fx: c(self.fx), fy: c(self.fy), cx: c(self.cx), cy: c(self.cy), width: self.width, height: self.height }
    }
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            bail!("camera has an empty image ({}x{})", self.width, self.height);
        }
        let ok = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite()) && self.w2c.iter().flatten().all(|v| v.is_finite());
        if !ok || !(self.fx > T::zero()) || !(self.fy > T::zero()) {
            bail!("camera intrinsics/extrinsics must be finite with fx, fy > 0");
        }
        Ok(())
    }
    /// Camera centre in world coordinates, -R^T t.
    pub fn position(&self) -> [T; 3] {
        let m = &self.w2c;
        let mut p = [T::zero(); 3];
        for (i, pi) in p.iter_mut().enumerate() {
            *pi = -(m[0][i] * m[0][3] + m[1][i] * m[1][3] + m[2][i] * m[2][3]);
        }
        p
    }
}

/// Rendering rules. The defaults are those of gsplat 1.5.x (the version DA3's Gaussian head was trained with):
/// alpha clamp 0.999, opacity-aware 3.33-sigma extent, skip alpha < 1/255, stop at T <= 1e-4, near 0.01.
#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    /// RGB used where the splats leave transmittance.
    pub background: [f32; 3],
    /// Added to the 2D covariance diagonal (px^2): anti-aliasing low-pass filter.
    pub eps2d: f32,
    /// gsplat "antialiased" mode: opacity *= sqrt(det(cov) / det(cov + eps2d I)).
    pub antialiased: bool,
    /// Gaussians with camera-space z outside [near, far] are culled.
    pub near: f32,
    pub far: f32,
    /// Alphas below this are skipped (and define the opacity-aware extent).
    pub alpha_min: f32,
    /// Alphas are clamped to this.
    pub alpha_max: f32,
    /// A pixel stops when the transmittance after a Gaussian would be <= this (that Gaussian is excluded).
    pub transmittance_min: f32,
    /// Maximum extent in standard deviations (gsplat's 3.33), shrunk by opacity to sqrt(2 ln(o / alpha_min)).
    pub extent_sigma: f32,
    /// Shrink the extent with opacity (gsplat >= 1.5 CUDA); false gives the fixed `extent_sigma` of gsplat's
    /// pure-torch reference.
    pub opacity_aware_extent: bool,
    /// Gaussians whose radii are both <= this (pixels) are culled; 0 keeps all.
    pub radius_clip: f32,
    /// The 1.3-tan-fov style frustum factor of the Jacobian clamp (0.3 => 1.3 x tan(fov/2) with centred cx).
    pub jacobian_clamp: f32,
    /// Testing/limits: cap on tile intersections processed in one pass (the GPU path splits the image into
    /// bands of tile rows when a pass would exceed it or the device's storage-buffer limit). None = device limit.
    pub max_intersections_per_pass: Option<usize>,
}

impl RenderOptions {
    /// Rejects settings the pipeline cannot honour (depth keys need near > 0; the extent needs alpha_min > 0).
    pub fn validate(&self) -> Result<()> {
        if !(self.near > 0.0 && self.far > self.near) {
            bail!("RenderOptions: need 0 < near < far (got near {}, far {})", self.near, self.far);
        }
        if !(self.alpha_min > 0.0 && self.alpha_min < self.alpha_max && self.alpha_max < 1.0) {
            bail!("RenderOptions: need 0 < alpha_min < alpha_max < 1 (got {} and {})", self.alpha_min, self.alpha_max);
        }
        if !(self.eps2d >= 0.0 && self.extent_sigma > 0.0 && self.transmittance_min >= 0.0 && self.transmittance_min < 1.0) {
            bail!("RenderOptions: eps2d, extent_sigma and transmittance_min are out of range");
        }
        Ok(())
    }
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            background: [0.0; 3],
            eps2d: 0.3,
            antialiased: false,
            near: 0.01,
            far: 1e10,
            alpha_min: 1.0 / 255.0,
            alpha_max: 0.999,
            transmittance_min: 1e-4,
            extent_sigma: 3.33,
            opacity_aware_extent: true,
            radius_clip: 0.0,
            jacobian_clamp: 0.3,
            max_intersections_per_pass: None,
        }
    }
}

/// Tile edge in pixels (fixed: one workgroup of 256 threads per tile).
pub const TILE: u32 = 16;

/// Rendered images, row-major, `width * height` pixels.
/// `depth` is the alpha-weighted depth sum `sum_i z_i alpha_i T_i` (no background term); the expected depth is
/// `depth / alpha`, see [`RenderOutputOf::expected_depth`].
#[derive(Clone, Debug, Default)]
pub struct RenderOutputOf<T> {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<[T; 3]>,
    pub alpha: Vec<T>,
    pub depth: Vec<T>,
}
pub type RenderOutput = RenderOutputOf<f32>;

impl<T: Real> RenderOutputOf<T> {
    /// Expected depth `depth / alpha`; 0 where alpha < 1e-6.
    pub fn expected_depth(&self) -> Vec<T> {
        let eps = T::from_f64(1e-6);
        self.depth.iter().zip(&self.alpha).map(|(&d, &a)| if a < eps { T::zero() } else { d / a }).collect()
    }
}

/// Gradients of a scalar loss with respect to the outputs (same layout as [`RenderOutputOf`]).
#[derive(Clone, Debug, Default)]
pub struct OutputGradsOf<T> {
    pub rgb: Vec<[T; 3]>,
    pub alpha: Vec<T>,
    pub depth: Vec<T>,
}
pub type OutputGrads = OutputGradsOf<f32>;

impl<T: Real> OutputGradsOf<T> {
    pub fn zeros(npix: usize) -> Self {
        Self { rgb: vec![[T::zero(); 3]; npix], alpha: vec![T::zero(); npix], depth: vec![T::zero(); npix] }
    }
    /// Adds the chain rule of a gradient given for the expected depth `depth / alpha` (same cut-off as
    /// [`RenderOutputOf::expected_depth`]).
    pub fn add_expected_depth_grad(&mut self, out: &RenderOutputOf<T>, g_expected: &[T]) {
        let eps = T::from_f64(1e-6);
        for i in 0..g_expected.len() {
            let a = out.alpha[i];
            if a < eps {
                continue;
            }
            self.depth[i] += g_expected[i] / a;
            self.alpha[i] -= g_expected[i] * out.depth[i] / (a * a);
        }
    }
    pub fn validate(&self, npix: usize) -> Result<()> {
        if self.rgb.len() != npix || self.alpha.len() != npix || self.depth.len() != npix {
            bail!("output gradients must have {} pixels (rgb {}, alpha {}, depth {})", npix, self.rgb.len(), self.alpha.len(), self.depth.len());
        }
        Ok(())
    }
}

/// Gradients of the loss for every Gaussian parameter (same conventions as [`GaussiansOf`]: linear scales,
/// activated opacities, unnormalised quaternions) and for the camera's `w2c` (top three rows; the bottom
/// row is zero). [`GradientsOf::w2c_tangent`] converts the latter to a 6-dof pose gradient.
#[derive(Clone, Debug, Default)]
pub struct GradientsOf<T> {
    pub means: Vec<[T; 3]>,
    pub quats_wxyz: Vec<[T; 4]>,
    pub scales: Vec<[T; 3]>,
    pub opacities: Vec<T>,
    pub sh: Vec<[T; 3]>,
    pub w2c: [[T; 4]; 4],
}
pub type Gradients = GradientsOf<f32>;

impl<T: Real> GradientsOf<T> {
    pub fn zeros(n: usize, k: usize) -> Self {
        Self {
            means: vec![[T::zero(); 3]; n],
            quats_wxyz: vec![[T::zero(); 4]; n],
            scales: vec![[T::zero(); 3]; n],
            opacities: vec![T::zero(); n],
            sh: vec![[T::zero(); 3]; n * k],
            w2c: [[T::zero(); 4]; 4],
        }
    }
    /// Gradient for a left-multiplied pose update `w2c' = exp([rho; omega]) * w2c` at zero,
    /// returned as `[rho_x, rho_y, rho_z, omega_x, omega_y, omega_z]` (translation first):
    /// d w2c = [[omega]x, rho; 0, 0] * w2c.
    pub fn w2c_tangent(&self, camera: &CameraOf<T>) -> [T; 6] {
        let g = &self.w2c;
        let m = &camera.w2c;
        // dL = sum_ij G_ij (A m)_ij with A the generator; so dL/dA = G m^T (top 3 rows).
        let mut gm = [[T::zero(); 4]; 3];
        for i in 0..3 {
            for j in 0..4 {
                let mut s = T::zero();
                // The bottom row is taken as [0, 0, 0, 1] whatever the caller stored there.
                let row = if j == 3 { [T::zero(), T::zero(), T::zero(), T::one()] } else { m[j] };
                for k in 0..4 {
                    s += g[i][k] * row[k];
                }
                gm[i][j] = s;
            }
        }
        // A = [[0,-wz,wy,rx],[wz,0,-wx,ry],[-wy,wx,0,rz]].
        [
            gm[0][3],
            gm[1][3],
            gm[2][3],
            gm[2][1] - gm[1][2],
            gm[0][2] - gm[2][0],
            gm[1][0] - gm[0][1],
        ]
    }
}
