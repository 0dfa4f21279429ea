//! Image metrics of novel-view synthesis: PSNR, SSIM and LPIPS (VGG, AlexNet), in f64 on RGB images in [0,1].
//!
//! The conventions are those of pixelSplat / MVSplat / NoPoSplat / YoNoSplat evaluations:
//! - PSNR = 10·log10(1 / MSE) over all pixels and channels (`skimage.metrics.peak_signal_noise_ratio(gt, pred,
//!   data_range=1.0)`); identical images give +inf.
//! - SSIM exactly as `skimage.metrics.structural_similarity(gt, pred, win_size=11, gaussian_weights=True,
//!   channel_axis=-1, data_range=1.0)` (scikit-image 0.22): per channel, local statistics from
//!   `scipy.ndimage.gaussian_filter(σ = 1.5, truncate = 3.5)` (an 11-tap kernel, `mode='reflect'`, axis 0 then
//!   axis 1), sample covariance (× 121/120), K1 = 0.01, K2 = 0.03, the SSIM map cropped by 5 pixels on every side
//!   and averaged; then the mean over the three channels. Both sides must be at least 11 pixels. The sums are done
//!   in numpy's order (the symmetric correlation of `NI_Correlate1D`, numpy's pairwise summation), so the values
//!   agree with scikit-image to a few ulp.
//! - LPIPS v0.1 through [`crate::lpips::Lpips`], which takes images in [0,1] and maps them to [-1,1] itself
//!   (the package's `normalize=True`). AlexNet needs sides of at least 31 pixels, VGG at least 16.

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use serde::Serialize;

use crate::lpips::{default_weights_dir, Lpips, Net};

/// An RGB image, row-major interleaved (`data[(y * width + x) * 3 + c]`), values nominally in [0,1].
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImageF64 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f64>,
}

impl RgbImageF64 {
    pub fn new(width: usize, height: usize, data: Vec<f64>) -> Result<Self> {
        ensure!(width > 0 && height > 0, "image of zero size ({width}x{height})");
        ensure!(
            data.len() == width * height * 3,
            "an RGB image of {width}x{height} needs {} values, got {}",
            width * height * 3,
            data.len()
        );
        Ok(Self { width, height, data })
    }

    /// u8 → value / 255 (what `img.astype(np.float64) / 255` gives).
    pub fn from_rgb8(img: &image::RgbImage) -> Self {
        let data = img.as_raw().iter().map(|&v| v as f64 / 255.0).collect();
        Self { width: img.width() as usize, height: img.height() as usize, data }
    }

    /// Loads an image file (PNG, JPEG, ... as `PIL.Image.open(path).convert("RGB")` reads it) into [0,1].
    pub fn load(path: &Path) -> Result<Self> {
        Ok(Self::from_rgb8(&crate::preprocess::load_rgb8(path)?))
    }

    /// From planar [3, H, W] values (a rendered image).
    pub fn from_chw(chw: &[f32], height: usize, width: usize) -> Result<Self> {
        ensure!(chw.len() == 3 * height * width, "a [3, {height}, {width}] image needs {} values", 3 * height * width);
        let plane = height * width;
        let mut data = vec![0.0; 3 * plane];
        for c in 0..3 {
            for i in 0..plane {
                data[i * 3 + c] = chw[c * plane + i] as f64;
            }
        }
        Self::new(width, height, data)
    }

    /// From a [3, H, W] or [1, 3, H, W] tensor of any float dtype.
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let t = match t.dims().len() {
            4 if t.dim(0)? == 1 => t.squeeze(0)?,
            3 => t.clone(),
            _ => bail!("expected a [3, H, W] or [1, 3, H, W] image tensor, got {:?}", t.shape()),
        };
        let (c, h, w) = t.dims3()?;
        ensure!(c == 3, "expected 3 channels, got {:?}", t.shape());
        let v: Vec<f64> = t.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let plane = h * w;
        let mut data = vec![0.0; 3 * plane];
        for c in 0..3 {
            for i in 0..plane {
                data[i * 3 + c] = v[c * plane + i];
            }
        }
        Self::new(w, h, data)
    }

    /// One channel as a row-major [H, W] plane.
    pub fn channel(&self, c: usize) -> Vec<f64> {
        self.data.iter().skip(c).step_by(3).copied().collect()
    }

    /// [1, 3, H, W] in `dtype` on the CPU.
    pub fn to_tensor(&self, dtype: DType) -> Result<Tensor> {
        let planar: Vec<f64> = (0..3).flat_map(|c| self.channel(c)).collect();
        Ok(Tensor::from_vec(planar, (1, 3, self.height, self.width), &Device::Cpu)?.to_dtype(dtype)?)
    }

    fn size(&self) -> String {
        format!("{}x{}", self.width, self.height)
    }
}

fn same_size(gt: &RgbImageF64, pred: &RgbImageF64) -> Result<()> {
    ensure!(
        gt.width == pred.width && gt.height == pred.height,
        "images differ in size: ground truth {} vs prediction {} (width x height)",
        gt.size(),
        pred.size()
    );
    Ok(())
}

/// numpy's `pairwise_sum` (the summation of `np.sum` / `np.mean` along a contiguous axis).
pub fn numpy_pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= 128 {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - n % 8 {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        numpy_pairwise_sum(&a[..n2]) + numpy_pairwise_sum(&a[n2..])
    }
}

/// Mean squared error over all pixels and channels.
pub fn mse(gt: &RgbImageF64, pred: &RgbImageF64) -> Result<f64> {
    same_size(gt, pred)?;
    let sq: Vec<f64> = gt.data.iter().zip(&pred.data).map(|(a, b)| (a - b) * (a - b)).collect();
    Ok(numpy_pairwise_sum(&sq) / sq.len() as f64)
}

/// PSNR in dB for a data range of 1 (+inf for identical images).
pub fn psnr(gt: &RgbImageF64, pred: &RgbImageF64) -> Result<f64> {
    Ok(10.0 * (1.0 / mse(gt, pred)?).log10())
}

/// The settings of `structural_similarity`; `Default` is the evaluation setting described in the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct SsimOptions {
    pub sigma: f64,
    pub truncate: f64,
    /// crop and covariance-normalisation window (odd)
    pub win_size: usize,
    pub k1: f64,
    pub k2: f64,
    pub data_range: f64,
    pub use_sample_covariance: bool,
}

impl Default for SsimOptions {
    fn default() -> Self {
        SsimOptions { sigma: 1.5, truncate: 3.5, win_size: 11, k1: 0.01, k2: 0.03, data_range: 1.0, use_sample_covariance: true }
    }
}

/// scipy's `_gaussian_kernel1d(sigma, 0, int(truncate * sigma + 0.5))`.
pub fn gaussian_kernel(sigma: f64, truncate: f64) -> Vec<f64> {
    let radius = (truncate * sigma + 0.5) as i64;
    let sigma2 = sigma * sigma;
    let phi: Vec<f64> = (-radius..=radius).map(|x| (-0.5 / sigma2 * (x * x) as f64).exp()).collect();
    let sum = numpy_pairwise_sum(&phi);
    phi.iter().map(|v| v / sum).collect()
}

/// scipy.ndimage `mode='reflect'` (half-sample symmetric: d c b a | a b c d | d c b a) for any offset.
fn reflect(i: isize, n: usize) -> usize {
    let n2 = 2 * n as isize;
    let m = i.rem_euclid(n2);
    if m < n as isize {
        m as usize
    } else {
        (n2 - 1 - m) as usize
    }
}

/// `correlate1d` with a symmetric kernel along `axis` (0: down the columns, 1: along the rows) of an [h, w] plane,
/// summed as scipy does: `x[0]·w[0] + Σ_{j=r..1} (x[-j] + x[j])·w[j]`.
fn correlate_symmetric(src: &[f64], h: usize, w: usize, kernel: &[f64], axis: usize) -> Vec<f64> {
    let r = kernel.len() / 2;
    let (len, lines) = if axis == 0 { (h, w) } else { (w, h) };
    let at = |line: usize, k: usize| if axis == 0 { src[k * w + line] } else { src[line * w + k] };
    let mut out = vec![0.0; h * w];
    let mut buf = vec![0.0; len + 2 * r];
    for line in 0..lines {
        for (k, b) in buf.iter_mut().enumerate() {
            *b = at(line, reflect(k as isize - r as isize, len));
        }
        for i in 0..len {
            let c = i + r;
            let mut acc = buf[c] * kernel[r];
            for j in (1..=r).rev() {
                acc += (buf[c - j] + buf[c + j]) * kernel[r - j];
            }
            if axis == 0 {
                out[i * w + line] = acc;
            } else {
                out[line * w + i] = acc;
            }
        }
    }
    out
}

fn gaussian_filter(src: &[f64], h: usize, w: usize, kernel: &[f64]) -> Vec<f64> {
    let tmp = correlate_symmetric(src, h, w, kernel, 0);
    correlate_symmetric(&tmp, h, w, kernel, 1)
}

/// SSIM of one [h, w] plane (skimage's single-channel path).
pub fn ssim_plane(x: &[f64], y: &[f64], h: usize, w: usize, o: &SsimOptions) -> Result<f64> {
    ensure!(x.len() == h * w && y.len() == h * w, "ssim_plane: planes must hold {h}x{w} values");
    ensure!(o.win_size % 2 == 1, "SSIM window size must be odd, got {}", o.win_size);
    ensure!(
        h >= o.win_size && w >= o.win_size,
        "SSIM with an {0}x{0} window needs images of at least {0}x{0} pixels, got {w}x{h} (width x height)",
        o.win_size
    );
    let kernel = gaussian_kernel(o.sigma, o.truncate);
    let np = (o.win_size * o.win_size) as f64;
    let cov_norm = if o.use_sample_covariance { np / (np - 1.0) } else { 1.0 };
    let prod = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<f64>>();
    let ux = gaussian_filter(x, h, w, &kernel);
    let uy = gaussian_filter(y, h, w, &kernel);
    let uxx = gaussian_filter(&prod(x, x), h, w, &kernel);
    let uyy = gaussian_filter(&prod(y, y), h, w, &kernel);
    let uxy = gaussian_filter(&prod(x, y), h, w, &kernel);
    let c1 = (o.k1 * o.data_range).powi(2);
    let c2 = (o.k2 * o.data_range).powi(2);
    let pad = (o.win_size - 1) / 2;
    let mut total = 0.0;
    let mut row = Vec::with_capacity(w);
    for i in pad..h - pad {
        row.clear();
        for j in pad..w - pad {
            let k = i * w + j;
            let (mx, my) = (ux[k], uy[k]);
            let vx = cov_norm * (uxx[k] - mx * mx);
            let vy = cov_norm * (uyy[k] - my * my);
            let vxy = cov_norm * (uxy[k] - mx * my);
            let a1 = 2.0 * mx * my + c1;
            let a2 = 2.0 * vxy + c2;
            let b1 = mx * mx + my * my + c1;
            let b2 = vx + vy + c2;
            row.push((a1 * a2) / (b1 * b2));
        }
        total += numpy_pairwise_sum(&row);
    }
    Ok(total / ((h - 2 * pad) * (w - 2 * pad)) as f64)
}

/// SSIM with the evaluation settings ([`SsimOptions::default`]).
pub fn ssim(gt: &RgbImageF64, pred: &RgbImageF64) -> Result<f64> {
    ssim_with(gt, pred, &SsimOptions::default())
}

/// Mean over the three channels of [`ssim_plane`].
pub fn ssim_with(gt: &RgbImageF64, pred: &RgbImageF64, o: &SsimOptions) -> Result<f64> {
    same_size(gt, pred)?;
    let per: Vec<f64> = (0..3)
        .map(|c| ssim_plane(&gt.channel(c), &pred.channel(c), gt.height, gt.width, o))
        .collect::<Result<_>>()?;
    Ok(numpy_pairwise_sum(&per) / 3.0)
}

/// The smallest image side each LPIPS backbone accepts (AlexNet: the stride-4 11x11 conv and two 3/2 pools;
/// VGG16: four 2x2 pools).
pub fn lpips_min_side(net: Net) -> usize {
    match net {
        Net::Alex => 31,
        Net::Vgg => 16,
    }
}

/// An LPIPS network with the dtype its weights were loaded in.
#[derive(Debug, Clone)]
pub struct LpipsMetric {
    pub model: Lpips,
    pub dtype: DType,
}

impl LpipsMetric {
    pub fn new(model: Lpips, dtype: DType) -> Self {
        Self { model, dtype }
    }

    /// `<dir>/{alex,vgg}.safetensors` in `dtype` (f32 is what the commands use; f64 for reference checks).
    pub fn load(net: Net, dir: &Path, dtype: DType) -> Result<Self> {
        Ok(Self { model: Lpips::load(net, dir, dtype, &Device::Cpu)?, dtype })
    }

    /// f32 weights from [`default_weights_dir`] (errors name the fetch script when they are missing).
    pub fn load_default(net: Net) -> Result<Self> {
        Self::load(net, &default_weights_dir(), DType::F32)
    }

    pub fn net(&self) -> Net {
        self.model.net()
    }

    /// LPIPS distance between two images in [0,1].
    pub fn distance(&self, gt: &RgbImageF64, pred: &RgbImageF64) -> Result<f64> {
        same_size(gt, pred)?;
        let net = self.net();
        let min = lpips_min_side(net);
        ensure!(
            gt.width >= min && gt.height >= min,
            "LPIPS ({}) needs images of at least {min}x{min} pixels, got {}",
            net.name(),
            gt.size()
        );
        let d = self.model.forward(&gt.to_tensor(self.dtype)?, &pred.to_tensor(self.dtype)?)?;
        let v: Vec<f64> = d.to_dtype(DType::F64)?.to_vec1()?;
        Ok(v[0])
    }
}

/// The metrics of one image pair. A value is `None` when that metric was not run (LPIPS without weights) or the
/// image is too small for it ([`ImageEvaluator::too_small_for`]).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageMetrics {
    pub psnr: f64,
    pub ssim: Option<f64>,
    pub lpips_vgg: Option<f64>,
    pub lpips_alex: Option<f64>,
}

/// PSNR + SSIM + the LPIPS networks it holds; reusable across many pairs (the networks are loaded once).
#[derive(Debug, Clone, Default)]
pub struct ImageEvaluator {
    pub vgg: Option<LpipsMetric>,
    pub alex: Option<LpipsMetric>,
}

/// The smallest side SSIM takes with the evaluation window.
pub const SSIM_MIN_SIDE: usize = 11;

impl ImageEvaluator {
    /// PSNR and SSIM only.
    pub fn without_lpips() -> Self {
        Self::default()
    }

    /// Both LPIPS networks in f32 from the default weights folder.
    pub fn load_default() -> Result<Self> {
        Ok(Self {
            vgg: Some(LpipsMetric::load_default(Net::Vgg).context("loading LPIPS (VGG)")?),
            alex: Some(LpipsMetric::load_default(Net::Alex).context("loading LPIPS (AlexNet)")?),
        })
    }

    /// The metrics this evaluator would run that a `width`×`height` image is too small for, with the smallest
    /// side each needs: their values are `None` (one small image must not stop a folder's evaluation).
    pub fn too_small_for(&self, width: usize, height: usize) -> Vec<(&'static str, usize)> {
        let side = width.min(height);
        let mut out = Vec::new();
        if side < SSIM_MIN_SIDE {
            out.push(("ssim", SSIM_MIN_SIDE));
        }
        for (m, key) in [(&self.vgg, "lpips_vgg"), (&self.alex, "lpips_alex")] {
            if let Some(m) = m.as_ref().filter(|m| side < lpips_min_side(m.net())) {
                out.push((key, lpips_min_side(m.net())));
            }
        }
        out
    }

    pub fn evaluate(&self, gt: &RgbImageF64, pred: &RgbImageF64) -> Result<ImageMetrics> {
        same_size(gt, pred)?;
        let skipped = self.too_small_for(gt.width, gt.height);
        let fits = |key: &str| !skipped.iter().any(|(k, _)| *k == key);
        let lp = |m: &Option<LpipsMetric>, key: &str| m.as_ref().filter(|_| fits(key)).map(|m| m.distance(gt, pred)).transpose();
        Ok(ImageMetrics {
            psnr: psnr(gt, pred)?,
            ssim: fits("ssim").then(|| ssim(gt, pred)).transpose()?,
            lpips_vgg: lp(&self.vgg, "lpips_vgg")?,
            lpips_alex: lp(&self.alex, "lpips_alex")?,
        })
    }
}

/// How many images each mean of [`MeanMetrics`] covers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct MetricCounts {
    pub psnr: usize,
    pub ssim: usize,
    pub lpips_vgg: usize,
    pub lpips_alex: usize,
}

/// Per-metric means over the images that have the metric (`None` where none has it), and how many those are.
#[derive(Clone, Debug, PartialEq)]
pub struct MeanMetrics {
    pub psnr: f64,
    pub ssim: Option<f64>,
    pub lpips_vgg: Option<f64>,
    pub lpips_alex: Option<f64>,
    pub counts: MetricCounts,
}

/// The per-metric mean of several pairs' metrics, each over the pairs that have that value.
/// PSNR is averaged per image (the pixelSplat-family convention), so one identical pair makes it +inf.
pub fn mean_metrics(all: &[ImageMetrics]) -> Option<MeanMetrics> {
    if all.is_empty() {
        return None;
    }
    let mean_of = |f: &dyn Fn(&ImageMetrics) -> Option<f64>| {
        let v: Vec<f64> = all.iter().filter_map(f).collect();
        ((!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64), v.len())
    };
    let (ssim, n_ssim) = mean_of(&|m| m.ssim);
    let (lpips_vgg, n_vgg) = mean_of(&|m| m.lpips_vgg);
    let (lpips_alex, n_alex) = mean_of(&|m| m.lpips_alex);
    Some(MeanMetrics {
        psnr: all.iter().map(|m| m.psnr).sum::<f64>() / all.len() as f64,
        ssim,
        lpips_vgg,
        lpips_alex,
        counts: MetricCounts { psnr: all.len(), ssim: n_ssim, lpips_vgg: n_vgg, lpips_alex: n_alex },
    })
}
