//! 2D rotary position embedding of the DA3 backbone (frequency base 100).
//!
//! A head of dimension d is split in two halves: the first encodes the token's row (y), the second its
//! column (x). Each half is rotated "rotate-half" style with angles `pos / base^(2k/(d/2))`.

use candle_core::{DType, Device, Result, Tensor, D};
use super::ops::contiguous_slice;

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
        // One fused parallel pass on the CPU (the composed form below is ten serial elementwise passes,
        // ~8 % of a DA3-LARGE backbone); the composed form keeps gradients for tracked tensors.
        if crate::model::dispatch::cpu_kernels(x.device()) && x.dtype() == DType::F32 && !x.track_op() {
            return x.contiguous()?.apply_op3_no_bwd(&self.cos, &self.sin, &FusedRope);
        }
        self.apply_composed(x)
    }

    fn apply_composed(&self, x: &Tensor) -> Result<Tensor> {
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

struct FusedRope;

impl candle_core::CustomOp3 for FusedRope {
    fn name(&self) -> &'static str {
        "fused-rope-2d"
    }

    fn cpu_fwd(
        &self,
        x: &candle_core::CpuStorage,
        lx: &candle_core::Layout,
        cos: &candle_core::CpuStorage,
        lc: &candle_core::Layout,
        sin: &candle_core::CpuStorage,
        ls: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage;
        use rayon::prelude::*;
        crate::model::dispatch::enter_cpu_kernel("fused-rope-2d")?;
        let (x, cos, sin) = (
            contiguous_slice::<f32>(x, lx, "fused rope")?,
            contiguous_slice::<f32>(cos, lc, "fused rope")?,
            contiguous_slice::<f32>(sin, ls, "fused rope")?,
        );
        let dims = lx.shape().dims();
        let d = dims[dims.len() - 1];
        let tokens = dims[dims.len() - 2];
        if cos.len() != tokens * d || sin.len() != tokens * d {
            candle_core::bail!("fused rope: tables for {} values, input has {tokens} tokens of {d}", cos.len());
        }
        if d % 4 != 0 {
            // two halves (y, x), each rotated half against half
            candle_core::bail!("fused rope: head dimension {d} is not a multiple of 4");
        }
        let q = d / 4;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(tokens * d).zip(x.par_chunks(tokens * d)).for_each(|(o, xs)| {
            for ((o, row), (c, s)) in o.chunks_exact_mut(d).zip(xs.chunks_exact(d)).zip(cos.chunks_exact(d).zip(sin.chunks_exact(d))) {
                // rotate-half within each half: the partner of i is i + q (negated) in the first quarter of a half,
                // i - q in the second; one loop per quarter so that they vectorise
                for half in [0, 2 * q] {
                    for i in half..half + q {
                        o[i] = row[i] * c[i] + (-row[i + q]) * s[i];
                    }
                    for i in half + q..half + 2 * q {
                        o[i] = row[i] * c[i] + row[i - q] * s[i];
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), lx.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fused_rope_matches_the_composed_form() {
        let dev = Device::Cpu;
        let r = RopeTables::local(3, 4, 64, &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 13, 64), &dev).unwrap();
        let diff = (r.apply(&x).unwrap() - r.apply_composed(&x).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    }
}
