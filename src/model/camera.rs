//! Camera decoder (cam token -> 9-value pose encoding, spec d.1) and camera encoder (pose encoding -> conditioning
//! token, spec d.2). The geometry of the encoding (quaternions, FoV <-> focal) lives in `crate::geometry`; the two
//! helpers at the end only move it between tensors and nalgebra matrices.

use anyhow::{ensure, Context};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use nalgebra::{Matrix3, Matrix3x4};

use super::block::{Block, BlockOptions};
use super::ops::{gelu_erf, linear, linear_f32, LayerNorm, Linear};
use crate::config::FfnKind;
use crate::geometry::pose_encoding::{extri_intri_to_pose_encoding, pose_encoding_to_extri_intri};

/// One view's camera: world-to-camera [R | t] (OpenCV axes) and the intrinsics K, in pixels.
pub type Camera = (Matrix3x4<f64>, Matrix3<f64>);

/// Length of the pose encoding [t(3), q_xyzw(4), fov_h, fov_w].
pub const POSE_ENC_DIM: usize = 9;
/// LayerNorm eps of every CameraEnc norm (PyTorch default).
const CAM_ENC_LN_EPS: f64 = 1e-5;

/// `cam_dec`: MLP on the raw [local, global] camera token of the last out layer.
#[derive(Clone, Debug)]
pub struct CameraDec {
    backbone: [Linear; 2],
    fc_t: Linear,
    fc_qvec: Linear,
    fc_fov: Linear,
    dim_in: usize,
}

impl CameraDec {
    /// `vb` at `model.cam_dec`; `dim_in` = 2·D for cat-token models.
    pub fn new(vb: VarBuilder, dim_in: usize) -> anyhow::Result<Self> {
        let lin = |name: &str, out: usize| linear_f32(vb.pp(name), dim_in, out);
        Ok(Self {
            backbone: [lin("backbone.0", dim_in)?, lin("backbone.2", dim_in)?],
            fc_t: lin("fc_t", 3)?,
            fc_qvec: lin("fc_qvec", 4)?,
            fc_fov: lin("fc_fov.0", 2)?,
            dim_in,
        })
    }

    /// `camtok` [B, S, C] -> pose encoding [B, S, 9] = [t, q (x,y,z,w, not normalised), relu(fov_h, fov_w)].
    pub fn forward(&self, camtok: &Tensor) -> anyhow::Result<Tensor> {
        let (_, _, c) = camtok.dims3().context("CameraDec input must be [B, S, C]")?;
        ensure!(c == self.dim_in, "CameraDec input has {c} channels, the decoder was built for {}", self.dim_in);
        let mut x = camtok.clone();
        for l in &self.backbone {
            x = l.forward(&x)?.relu()?;
        }
        let t = self.fc_t.forward(&x)?;
        let q = self.fc_qvec.forward(&x)?;
        let fov = self.fc_fov.forward(&x)?.relu()?;
        Ok(Tensor::cat(&[t, q, fov], D::Minus1)?)
    }
}

/// `cam_enc`: pose branch MLP, token LN, a trunk of plain transformer blocks over the S view tokens, trunk LN.
#[derive(Clone, Debug)]
pub struct CameraEnc {
    pose_fc1: Linear,
    pose_fc2: Linear,
    token_norm: LayerNorm,
    trunk: Vec<Block>,
    trunk_norm: LayerNorm,
}

impl CameraEnc {
    /// `vb` at `model.cam_enc`; `dim_out` = D. The released models use `num_heads` 16 and `trunk_depth` 4.
    pub fn new(vb: VarBuilder, dim_out: usize, num_heads: usize, trunk_depth: usize) -> anyhow::Result<Self> {
        ensure!(num_heads > 0 && dim_out % num_heads == 0, "CameraEnc: dim {dim_out} not divisible by {num_heads} heads");
        let opts = BlockOptions {
            dim: dim_out,
            num_heads,
            ffn: FfnKind::Mlp,
            ffn_hidden: 4 * dim_out,
            norm_eps: CAM_ENC_LN_EPS,
            qk_norm: false,
        };
        let trunk = (0..trunk_depth)
            .map(|i| Block::new(vb.pp(format!("trunk.{i}")), &opts))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            pose_fc1: linear(vb.pp("pose_branch.fc1"), POSE_ENC_DIM, dim_out / 2)?,
            pose_fc2: linear(vb.pp("pose_branch.fc2"), dim_out / 2, dim_out)?,
            token_norm: LayerNorm::new(vb.pp("token_norm"), dim_out, CAM_ENC_LN_EPS)?,
            trunk,
            trunk_norm: LayerNorm::new(vb.pp("trunk_norm"), dim_out, CAM_ENC_LN_EPS)?,
        })
    }

    /// Pose encoding [B, S, 9] (see `encode_cameras`) -> camera tokens [B, S, D].
    pub fn forward(&self, pose_enc: &Tensor) -> anyhow::Result<Tensor> {
        let (_, _, k) = pose_enc.dims3().context("CameraEnc input must be [B, S, 9]")?;
        ensure!(k == POSE_ENC_DIM, "CameraEnc input has {k} values per view, expected {POSE_ENC_DIM}");
        let x = self.pose_fc2.forward(&gelu_erf(&self.pose_fc1.forward(pose_enc)?)?)?;
        let mut x = self.token_norm.forward(&x)?;
        for b in &self.trunk {
            x = b.forward(&x, None)?;
        }
        Ok(self.trunk_norm.forward(&x)?)
    }
}

/// Decodes a pose encoding [B, S, 9] (or [N, 9]) into per-view (**w2c** 3×4, pixel K) for an H×W image, flattened
/// over B·S.
pub fn decode_pose_encoding(pose_enc: &Tensor, height: usize, width: usize) -> anyhow::Result<Vec<(Matrix3x4<f64>, Matrix3<f64>)>> {
    ensure!(pose_enc.dim(D::Minus1)? == POSE_ENC_DIM, "pose encoding must end in {POSE_ENC_DIM} values, got {:?}", pose_enc.dims());
    let flat = pose_enc.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    Ok(flat
        .chunks_exact(POSE_ENC_DIM)
        .map(|c| {
            let enc: [f64; POSE_ENC_DIM] = c.try_into().expect("chunk of 9");
            pose_encoding_to_extri_intri(&enc, height, width)
        })
        .collect())
}

/// The CameraEnc input [1, S, 9] (f32) for S views given as (already normalised) **w2c** extrinsics and pixel K.
pub fn encode_cameras(
    cameras: &[(Matrix3x4<f64>, Matrix3<f64>)],
    height: usize,
    width: usize,
    device: &Device,
) -> anyhow::Result<Tensor> {
    ensure!(!cameras.is_empty(), "camera conditioning needs at least one view");
    let mut v = Vec::with_capacity(cameras.len() * POSE_ENC_DIM);
    for (w2c, k) in cameras {
        v.extend(extri_intri_to_pose_encoding(w2c, k, height, width).iter().map(|&x| x as f32));
    }
    Ok(Tensor::from_vec(v, (1, cameras.len(), POSE_ENC_DIM), device)?)
}

/// Differentiable counterpart of `decode_pose_encoding`: pose encodings `[V, 9]` -> (w2c `[V, 3, 4]`, pixel K
/// `[V, 3, 3]`) as tensors, so a rendering loss reaches the camera decoder. Same maths as the f64 host decode
/// (c2w = [R(q) | t], w2c = [Rᵀ | −Rᵀt], f = (size/2)/max(tan(fov/2), 1e-6), principal point at the centre).
pub fn decode_pose_encoding_tensor(pose_enc: &Tensor, height: usize, width: usize) -> anyhow::Result<(Tensor, Tensor)> {
    let (v, k) = pose_enc.dims2().context("pose encoding must be [V, 9]")?;
    ensure!(k == POSE_ENC_DIM, "pose encoding has {k} values per view, expected {POSE_ENC_DIM}");
    let col = |i: usize| pose_enc.narrow(1, i, 1); // [V, 1]
    let (qi, qj, qk, qr) = (col(3)?, col(4)?, col(5)?, col(6)?);
    let two_s = ((&qi.sqr()? + &qj.sqr()?)? + (&qk.sqr()? + &qr.sqr()?)?)?.recip()? * 2.0;
    let two_s = two_s?;
    let prod = |a: &Tensor, b: &Tensor| -> candle_core::Result<Tensor> { (a * b)?.mul(&two_s) };
    let one_minus = |a: &Tensor, b: &Tensor| -> candle_core::Result<Tensor> { prod(a, a)?.add(&prod(b, b)?)?.affine(-1.0, 1.0) };
    let r = Tensor::cat(
        &[
            one_minus(&qj, &qk)?,
            (prod(&qi, &qj)? - prod(&qk, &qr)?)?,
            (prod(&qi, &qk)? + prod(&qj, &qr)?)?,
            (prod(&qi, &qj)? + prod(&qk, &qr)?)?,
            one_minus(&qi, &qk)?,
            (prod(&qj, &qk)? - prod(&qi, &qr)?)?,
            (prod(&qi, &qk)? - prod(&qj, &qr)?)?,
            (prod(&qj, &qk)? + prod(&qi, &qr)?)?,
            one_minus(&qi, &qj)?,
        ],
        1,
    )?
    .reshape((v, 3, 3))?; // c2w rotation
    let t = pose_enc.narrow(1, 0, 3)?.unsqueeze(2)?; // [V, 3, 1]
    let rt = r.transpose(1, 2)?.contiguous()?;
    let w2c = Tensor::cat(&[rt.clone(), rt.matmul(&t)?.neg()?], 2)?;
    let focal = |fov: Tensor, size: usize| -> candle_core::Result<Tensor> {
        let half = (fov * 0.5)?;
        let tan = (half.sin()? / half.cos()?)?.maximum(1e-6)?;
        tan.recip()? * (size as f64 / 2.0)
    };
    let fy = focal(col(7)?, height)?;
    let fx = focal(col(8)?, width)?;
    let zeros = fx.zeros_like()?;
    let ones = fx.ones_like()?;
    let (cx, cy) = ((&ones * (width as f64 / 2.0))?, (&ones * (height as f64 / 2.0))?);
    let k = Tensor::cat(&[fx, zeros.clone(), cx, zeros.clone(), fy, cy, zeros.clone(), zeros, ones], 1)?.reshape((v, 3, 3))?;
    Ok((w2c, k))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn encodings() -> Tensor {
        let v = vec![0.3, -0.2, 1.1, 0.1, -0.3, 0.2, 0.9, 0.8, 1.0, -0.5, 0.4, 0.0, -0.6, 0.1, 0.5, 0.7, 1.2, 0.6];
        Tensor::from_vec(v, (2, 9), &Device::Cpu).unwrap()
    }

    #[test]
    fn tensor_decode_matches_the_host_decode() {
        let enc = encodings();
        let (w2c, k) = decode_pose_encoding_tensor(&enc, 30, 40).unwrap();
        let host = decode_pose_encoding(&enc, 30, 40).unwrap();
        let (w2c, k) = (w2c.to_vec3::<f64>().unwrap(), k.to_vec3::<f64>().unwrap());
        for (v, (e, kk)) in host.iter().enumerate() {
            for r in 0..3 {
                for c in 0..4 {
                    assert!((w2c[v][r][c] - e[(r, c)]).abs() < 1e-12, "w2c[{v}][{r}][{c}]");
                }
                for c in 0..3 {
                    assert!((k[v][r][c] - kk[(r, c)]).abs() < 1e-9, "K[{v}][{r}][{c}]");
                }
            }
        }
    }

    #[test]
    fn tensor_decode_gradient_matches_finite_differences() {
        let enc = encodings();
        let probe_e = Tensor::randn(0f64, 1.0, (2, 3, 4), &Device::Cpu).unwrap();
        let probe_k = Tensor::randn(0f64, 1.0, (2, 3, 3), &Device::Cpu).unwrap();
        let loss = |x: &Tensor| {
            let (e, k) = decode_pose_encoding_tensor(x, 30, 40).unwrap();
            ((e * &probe_e).unwrap().sum_all().unwrap() + (k * &probe_k).unwrap().sum_all().unwrap() * 0.01).unwrap()
        };
        let var = Var::from_tensor(&enc).unwrap();
        let g = loss(var.as_tensor()).backward().unwrap().get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let flat = enc.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for i in 0..flat.len() {
            let at = |d: f64| {
                let mut p = flat.clone();
                p[i] += d;
                loss(&Tensor::from_vec(p, (2, 9), &Device::Cpu).unwrap()).to_scalar::<f64>().unwrap()
            };
            let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
            assert!((g[i] - fd).abs() <= 1e-6 * (1.0 + fd.abs()), "d/d enc[{i}]: {} vs {fd}", g[i]);
        }
    }
}
