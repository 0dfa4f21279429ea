//! 2D rotary position embedding of the DA3 backbone (frequency base 100).
//!
//! A head of dimension d is split in two halves: the first encodes the token's row (y), the second its
//! column (x). Each half is rotated "rotate-half" style with angles `pos / base^(2k/(d/2))`.

use candle_core::{DType, Device, Result, Tensor, D};

/// Precomputed cos/sin tables for one token layout, shaped [tokens, head_dim].
#[derive(Debug, Clone)]
pub struct RopeTables {
    cos: Tensor,
    sin: Tensor,
}

impl RopeTables {
    /// `positions` holds (y, x) per token.
    pub fn new(positions: &[(f32, f32)], head_dim: usize, base: f32, device: &Device) -> Result<Self> {
        let half = head_dim / 2;
        let quarter = half / 2;
        let inv_freq: Vec<f32> = (0..quarter).map(|k| 1.0 / base.powf((2 * k) as f32 / half as f32)).collect();
        let mut cos = Vec::with_capacity(positions.len() * head_dim);
        let mut sin = Vec::with_capacity(positions.len() * head_dim);
        for &(y, x) in positions {
            for p in [y, x] {
                // angles are duplicated: cat(theta, theta)
                for _ in 0..2 {
                    for &f in &inv_freq {
                        let a = p * f;
                        cos.push(a.cos());
                        sin.push(a.sin());
                    }
                }
            }
        }
        let shape = (positions.len(), head_dim);
        Ok(Self { cos: Tensor::from_vec(cos, shape, device)?, sin: Tensor::from_vec(sin, shape, device)? })
    }

    /// Positions of per-view (local) attention: special token (0,0), patch (r,c) -> (r+1, c+1).
    pub fn local(ph: usize, pw: usize, head_dim: usize, device: &Device) -> Result<Self> {
        let mut pos = vec![(0.0, 0.0)];
        for r in 0..ph {
            for c in 0..pw {
                pos.push(((r + 1) as f32, (c + 1) as f32));
            }
        }
        Self::new(&pos, head_dim, 100.0, device)
    }

    /// Positions of cross-view (global) attention: special token (0,0), every patch (1,1), for each view.
    pub fn global(views: usize, patches: usize, head_dim: usize, device: &Device) -> Result<Self> {
        let mut pos = Vec::with_capacity(views * (patches + 1));
        for _ in 0..views {
            pos.push((0.0, 0.0));
            pos.extend(std::iter::repeat((1.0, 1.0)).take(patches));
        }
        Self::new(&pos, head_dim, 100.0, device)
    }

    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        Ok(Self { cos: self.cos.to_dtype(dtype)?, sin: self.sin.to_dtype(dtype)? })
    }

    /// x: [batch, heads, tokens, head_dim].
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.dim(D::Minus1)?;
        let q = d / 4;
        // rotate-half inside each of the two halves: [a1 a2 | b1 b2] -> [-a2 a1 | -b2 b1]
        let a1 = x.narrow(D::Minus1, 0, q)?;
        let a2 = x.narrow(D::Minus1, q, q)?;
        let b1 = x.narrow(D::Minus1, 2 * q, q)?;
        let b2 = x.narrow(D::Minus1, 3 * q, q)?;
        let rotated = Tensor::cat(&[&a2.neg()?, &a1, &b2.neg()?, &b1], D::Minus1)?;
        x.broadcast_mul(&self.cos)? + rotated.broadcast_mul(&self.sin)?
    }
}
