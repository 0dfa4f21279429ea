//! Camera decoder (cam token -> 9-value pose encoding, spec d.1) and camera encoder (pose encoding -> conditioning
//! token, spec d.2). The geometry of the encoding (quaternions, FoV <-> focal) lives in `crate::geometry`; the two
//! helpers at the end only move it between tensors and nalgebra matrices.

use anyhow::{ensure, Context};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use nalgebra::{Matrix3, Matrix3x4};

use super::block::{Block, BlockOptions};
use super::dpt::DiffLayerNorm;
use crate::config::FfnKind;
use crate::geometry::pose_encoding::{extri_intri_to_pose_encoding, pose_encoding_to_extri_intri};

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
        let lin = |name: &str, out: usize| candle_nn::linear(dim_in, out, vb.pp(name));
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
    token_norm: DiffLayerNorm,
    trunk: Vec<Block>,
    trunk_norm: DiffLayerNorm,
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
            pose_fc1: candle_nn::linear(POSE_ENC_DIM, dim_out / 2, vb.pp("pose_branch.fc1"))?,
            pose_fc2: candle_nn::linear(dim_out / 2, dim_out, vb.pp("pose_branch.fc2"))?,
            token_norm: DiffLayerNorm::new(dim_out, CAM_ENC_LN_EPS, vb.pp("token_norm"))?,
            trunk,
            trunk_norm: DiffLayerNorm::new(dim_out, CAM_ENC_LN_EPS, vb.pp("trunk_norm"))?,
        })
    }

    /// Pose encoding [B, S, 9] (see `encode_cameras`) -> camera tokens [B, S, D].
    pub fn forward(&self, pose_enc: &Tensor) -> anyhow::Result<Tensor> {
        let (_, _, k) = pose_enc.dims3().context("CameraEnc input must be [B, S, 9]")?;
        ensure!(k == POSE_ENC_DIM, "CameraEnc input has {k} values per view, expected {POSE_ENC_DIM}");
        let x = self.pose_fc2.forward(&self.pose_fc1.forward(pose_enc)?.gelu_erf()?)?;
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
