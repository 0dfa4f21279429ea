//! Pre-norm transformer block shared by the backbone and the camera encoder:
//! `x + ls1 * Attn(LN1(x))`, then `x + ls2 * FFN(LN2(x))`.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::attention::scaled_dot_product_attention;
use super::checkpoint::param;
use super::ops::{add_scaled, gelu_erf, linear, LayerNorm, Linear};
use super::rope::RopeTables;
use crate::config::FfnKind;

#[derive(Debug, Clone)]
pub struct BlockOptions {
    pub dim: usize,
    pub num_heads: usize,
    pub ffn: FfnKind,
    pub ffn_hidden: usize,
    /// epsilon of norm1/norm2 (1e-6 in the DINOv2 backbone, 1e-5 in the camera encoder)
    pub norm_eps: f64,
    /// LayerNorm(head_dim, eps 1e-5) on q and k
    pub qk_norm: bool,
}

#[derive(Debug, Clone)]
enum Ffn {
    Mlp { fc1: Linear, fc2: Linear },
    SwiGlu { w12: Linear, w3: Linear, hidden: usize },
}

impl Ffn {
    fn new(vb: VarBuilder, kind: FfnKind, dim: usize, hidden: usize) -> Result<Self> {
        Ok(match kind {
            FfnKind::Mlp => Ffn::Mlp { fc1: linear(vb.pp("fc1"), dim, hidden)?, fc2: linear(vb.pp("fc2"), hidden, dim)? },
            FfnKind::SwiGlu => {
                Ffn::SwiGlu { w12: linear(vb.pp("w12"), dim, 2 * hidden)?, w3: linear(vb.pp("w3"), hidden, dim)?, hidden }
            }
        })
    }
}

impl Module for Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Ffn::Mlp { fc1, fc2 } => fc2.forward(&gelu_erf(&fc1.forward(x)?)?),
            Ffn::SwiGlu { w12, w3, hidden } => {
                let x12 = w12.forward(x)?;
                // first half of the rows is the SiLU-gated branch
                let gate = x12.narrow(D::Minus1, 0, *hidden)?.silu()?;
                let value = x12.narrow(D::Minus1, *hidden, *hidden)?;
                w3.forward(&(gate * value)?)
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    proj: Linear,
    q_norm: Option<LayerNorm>,
    k_norm: Option<LayerNorm>,
    num_heads: usize,
}

impl Attention {
    fn new(vb: VarBuilder, dim: usize, num_heads: usize, qk_norm: bool) -> Result<Self> {
        let head_dim = dim / num_heads;
        let (q_norm, k_norm) = if qk_norm {
            (Some(LayerNorm::new(vb.pp("q_norm"), head_dim, 1e-5)?), Some(LayerNorm::new(vb.pp("k_norm"), head_dim, 1e-5)?))
        } else {
            (None, None)
        };
        Ok(Self { qkv: linear(vb.pp("qkv"), dim, 3 * dim)?, proj: linear(vb.pp("proj"), dim, dim)?, q_norm, k_norm, num_heads })
    }

    /// x: [batch, tokens, dim]
    pub fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.num_heads;
        let qkv = self.qkv.forward(x)?.reshape((b, n, 3, self.num_heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let mut q = qkv.get(0)?.contiguous()?;
        let mut k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        if let Some(r) = rope {
            q = r.apply(&q)?;
            k = r.apply(&k)?;
        }
        let out = scaled_dot_product_attention(&q, &k, &v)?; // [b, h, n, hd]
        let out = out.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward(&out)
    }
}

#[derive(Debug, Clone)]
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    mlp: Ffn,
    ls2: Tensor,
}

impl Block {
    pub fn new(vb: VarBuilder, o: &BlockOptions) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), o.dim, o.norm_eps)?,
            attn: Attention::new(vb.pp("attn"), o.dim, o.num_heads, o.qk_norm)?,
            ls1: vb.pp("ls1").get(o.dim, "gamma")?,
            norm2: LayerNorm::new(vb.pp("norm2"), o.dim, o.norm_eps)?,
            mlp: Ffn::new(vb.pp("mlp"), o.ffn, o.dim, o.ffn_hidden)?,
            ls2: vb.pp("ls2").get(o.dim, "gamma")?,
        })
    }

    /// x: [batch, tokens, dim]
    pub fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let a = self.attn.forward(&self.norm1.forward(x)?, rope)?;
        let x = add_scaled(x, &a, &param(&self.ls1))?;
        let f = self.mlp.forward(&self.norm2.forward(&x)?)?;
        add_scaled(&x, &f, &param(&self.ls2))
    }
}
