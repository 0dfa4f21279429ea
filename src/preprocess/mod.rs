//! The reference's input pipeline (`depth_anything_3/utils/io/input_processor.py`), bit-faithful:
//! load as RGB8, boundary resize, make both sides multiples of 14 (resize or centre crop), centre-crop a
//! mixed-size batch to the smallest size, adjust user intrinsics, and normalise with ImageNet statistics.
//!
//! Resizes are exact re-implementations of `cv2.resize` as shipped in the opencv-python 4.11 wheel
//! (INTER_CUBIC through IPP, INTER_AREA through OpenCV's own code), see [`cv_resize`].

mod area;
mod cubic;
mod load;

use anyhow::{bail, ensure, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;
use rayon::prelude::*;
use std::fmt;
use std::str::FromStr;

pub use load::{load_rgb8, to_rgb8_like_pil, IMAGE_EXTENSIONS};

/// The reference's `PATCH_SIZE`: both output sides are multiples of it.
pub const PATCH: usize = 14;
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `process_res_method` of the reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResizeMethod {
    /// Longest side to `process_res`, then round each side to the nearest multiple of 14 by resizing.
    UpperBoundResize,
    /// Longest side to `process_res`, then floor each side to a multiple of 14 by centre cropping.
    UpperBoundCrop,
    /// Shortest side to `process_res`, then round to multiples of 14 by resizing.
    LowerBoundResize,
    /// Shortest side to `process_res`, then centre crop to multiples of 14.
    LowerBoundCrop,
}

impl ResizeMethod {
    pub const ALL: [ResizeMethod; 4] =
        [Self::UpperBoundResize, Self::UpperBoundCrop, Self::LowerBoundResize, Self::LowerBoundCrop];

    pub fn name(self) -> &'static str {
        match self {
            Self::UpperBoundResize => "upper_bound_resize",
            Self::UpperBoundCrop => "upper_bound_crop",
            Self::LowerBoundResize => "lower_bound_resize",
            Self::LowerBoundCrop => "lower_bound_crop",
        }
    }

    fn upper_bound(self) -> bool {
        matches!(self, Self::UpperBoundResize | Self::UpperBoundCrop)
    }

    fn crops(self) -> bool {
        matches!(self, Self::UpperBoundCrop | Self::LowerBoundCrop)
    }
}

impl FromStr for ResizeMethod {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            anyhow::anyhow!(
                "unknown process_res_method {s:?}; expected one of {}",
                Self::ALL.map(|m| m.name()).join(", ")
            )
        })
    }
}

impl fmt::Display for ResizeMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The interpolation `cv2.resize` is asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interp {
    Cubic,
    Area,
}

/// Exact `cv2.resize(img, (w, h), interpolation)` for RGB8 (opencv-python 4.11 wheel, x86-64 with IPP).
pub fn cv_resize(img: &RgbImage, w: usize, h: usize, interp: Interp) -> RgbImage {
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    if (sw, sh) == (w, h) {
        return img.clone(); // cv::resize copies when the size does not change
    }
    let raw = match interp {
        Interp::Cubic => cubic::resize_cubic(img.as_raw(), sw, sh, 3, w, h),
        Interp::Area => area::resize_area(img.as_raw(), sw, sh, 3, w, h),
    };
    RgbImage::from_raw(w as u32, h as u32, raw).expect("resize output has w*h*3 bytes")
}

/// The reference's interpolation rule: bicubic when any side grows, area otherwise.
fn interp_for(grows: bool) -> Interp {
    if grows {
        Interp::Cubic
    } else {
        Interp::Area
    }
}

/// Python's `max(1, int(round(x)))` with round-half-to-even.
fn py_round_at_least_1(x: f64) -> usize {
    (x.round_ties_even() as i64).max(1) as usize
}

/// Size after the boundary resize (`_resize_longest_side` / `_resize_shortest_side`) and the scale used, or
/// None when the bound side already equals `target` (the reference then skips the resize).
pub fn boundary_size(w: usize, h: usize, target: usize, method: ResizeMethod) -> Option<(usize, usize, f64)> {
    let side = if method.upper_bound() { w.max(h) } else { w.min(h) };
    if side == target {
        return None;
    }
    let scale = target as f64 / side as f64;
    Some((py_round_at_least_1(w as f64 * scale), py_round_at_least_1(h as f64 * scale), scale))
}

/// Nearest multiple of `p`; a tie goes up (`up if |up - x| <= |x - down|`), and never below 1.
pub fn nearest_multiple(x: usize, p: usize) -> usize {
    let down = x / p * p;
    let up = down + p;
    if up - x <= x - down {
        up
    } else {
        down.max(1)
    }
}

/// K rows scaled by the resize ratios (row 0 by new_w/old_w, row 1 by new_h/old_h), as `_resize_ixt`.
fn resize_k(k: &mut [[f64; 3]; 3], old: (usize, usize), new: (usize, usize)) {
    let sx = new.0 as f64 / old.0 as f64;
    let sy = new.1 as f64 / old.1 as f64;
    k[0].iter_mut().for_each(|v| *v *= sx);
    k[1].iter_mut().for_each(|v| *v *= sy);
}

fn crop(img: &RgbImage, left: usize, top: usize, w: usize, h: usize) -> RgbImage {
    image::imageops::crop_imm(img, left as u32, top as u32, w as u32, h as u32).to_image()
}

/// One image through `_process_one`: boundary resize, then multiples of 14.
fn process_one(
    img: &RgbImage,
    k: Option<[[f64; 3]; 3]>,
    process_res: usize,
    method: ResizeMethod,
) -> Result<(RgbImage, Option<[[f64; 3]; 3]>)> {
    let (w0, h0) = (img.width() as usize, img.height() as usize);
    ensure!(w0 > 0 && h0 > 0, "image has zero size ({w0}x{h0})");
    let mut k = k;
    let mut cur = match boundary_size(w0, h0, process_res, method) {
        Some((w, h, scale)) => cv_resize(img, w, h, interp_for(scale > 1.0)),
        None => img.clone(),
    };
    let (w, h) = (cur.width() as usize, cur.height() as usize);
    if let Some(k) = k.as_mut() {
        resize_k(k, (w0, h0), (w, h));
    }
    if method.crops() {
        let (nw, nh) = (w / PATCH * PATCH, h / PATCH * PATCH);
        if nw == 0 || nh == 0 {
            bail!("image of {w0}x{h0} becomes {w}x{h} at process_res {process_res}, too small to crop to multiples of {PATCH}");
        }
        if (nw, nh) != (w, h) {
            let (left, top) = ((w - nw) / 2, (h - nh) / 2);
            cur = crop(&cur, left, top, nw, nh);
            if let Some(k) = k.as_mut() {
                k[0][2] -= left as f64;
                k[1][2] -= top as f64;
            }
        }
    } else {
        let (nw, nh) = (nearest_multiple(w, PATCH), nearest_multiple(h, PATCH));
        if (nw, nh) != (w, h) {
            cur = cv_resize(&cur, nw, nh, interp_for(nw > w || nh > h));
            if let Some(k) = k.as_mut() {
                resize_k(k, (w, h), (nw, nh));
            }
        }
    }
    Ok((cur, k))
}

/// The processed batch: uint8 images (all the same size), that size, and the adjusted intrinsics.
#[derive(Clone, Debug)]
pub struct Preprocessed {
    pub images_u8: Vec<RgbImage>,
    pub height: usize,
    pub width: usize,
    pub intrinsics: Option<Vec<[[f64; 3]; 3]>>,
}

/// The reference `InputProcessor.__call__` for RGB8 images (already loaded, e.g. with [`load_rgb8`]).
/// Intrinsics are computed in f64 (the reference computes in the input's dtype and returns float32).
pub fn preprocess(
    images: &[RgbImage],
    intrinsics: Option<&[[[f64; 3]; 3]]>,
    process_res: usize,
    method: ResizeMethod,
) -> Result<Preprocessed> {
    ensure!(!images.is_empty(), "no images to preprocess");
    ensure!(process_res > 0, "process_res must be positive");
    if let Some(ks) = intrinsics {
        ensure!(
            ks.len() == images.len(),
            "{} intrinsics given for {} images; the counts must match",
            ks.len(),
            images.len()
        );
    }
    let done: Vec<(RgbImage, Option<[[f64; 3]; 3]>)> = images
        .par_iter()
        .enumerate()
        .map(|(i, img)| {
            process_one(img, intrinsics.map(|ks| ks[i]), process_res, method)
                .map_err(|e| e.context(format!("preprocessing image {i}")))
        })
        .collect::<Result<_>>()?;
    let min_h = done.iter().map(|(im, _)| im.height() as usize).min().unwrap();
    let min_w = done.iter().map(|(im, _)| im.width() as usize).min().unwrap();
    let mut out_imgs = Vec::with_capacity(done.len());
    let mut out_ks = intrinsics.map(|_| Vec::with_capacity(done.len()));
    for (im, k) in done {
        let (h, w) = (im.height() as usize, im.width() as usize);
        // torchvision's CenterCrop rounds (d / 2) half to even; the reference shifts K by d // 2.
        let im = if (h, w) != (min_h, min_w) {
            let top = ((h - min_h) as f64 / 2.0).round_ties_even() as usize;
            let left = ((w - min_w) as f64 / 2.0).round_ties_even() as usize;
            crop(&im, left, top, min_w, min_h)
        } else {
            im
        };
        if let (Some(ks), Some(mut k)) = (out_ks.as_mut(), k) {
            k[0][2] -= ((w - min_w) / 2) as f64;
            k[1][2] -= ((h - min_h) / 2) as f64;
            ks.push(k);
        }
        out_imgs.push(im);
    }
    Ok(Preprocessed { images_u8: out_imgs, height: min_h, width: min_w, intrinsics: out_ks })
}

/// ToTensor + Normalize in the reference's f32 op order: `((u8 / 255) - mean) / std`.
pub fn normalize_value(v: u8, channel: usize) -> f32 {
    (v as f32 / 255.0 - IMAGENET_MEAN[channel]) / IMAGENET_STD[channel]
}

/// The network input `[1, N, 3, H, W]` f32.
pub fn to_normalized_tensor(p: &Preprocessed, device: &Device) -> candle_core::Result<Tensor> {
    let (h, w, n) = (p.height, p.width, p.images_u8.len());
    if let Some(bad) = p.images_u8.iter().find(|im| (im.width() as usize, im.height() as usize) != (w, h)) {
        candle_core::bail!("preprocessed image of {}x{} in a batch of {w}x{h}", bad.width(), bad.height());
    }
    let mut data = vec![0f32; n * 3 * h * w];
    data.par_chunks_mut(3 * h * w).zip(&p.images_u8).for_each(|(dst, img)| {
        for (i, px) in img.as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                dst[c * h * w + i] = normalize_value(px[c], c);
            }
        }
    });
    Tensor::from_vec(data, (1, n, 3, h, w), device)
}
