//! The DPT-style dense heads of DA3 (spec c.1-c.3): `DualDpt` (depth + ray, any-view models), `Dpt` (depth + sky,
//! metric/mono models) and `GsDpt` (raw Gaussian parameters, giant). All three share the same building blocks:
//! per-stage projection + resize, `layer*_rn` adapters, the RefineNet fusion chain (RCU + bilinear upsample) and the
//! UV positional embedding (`blocks`); the three heads live in `heads`; the mono sky filling (spec b.4 step 4) and the
//! nested metric combination (spec f.3) in `post`.
//!
//! Tracked tensors always take differentiable forms (LayerNorm, conv, the `Mh·X·Mwᵀ` bilinear upsample);
//! untracked ones take the fast kernels.

use anyhow::ensure;

mod blocks;
mod heads;
mod post;

pub use blocks::{upsample_bilinear_ac, uv_pos_embed};
pub use heads::{DualDpt, DualDptOutput, Dpt, DptOutput, GsDpt, GsDptOutput};
pub use post::{mono_sky_fill, nested_combine, NestedCombined, NESTED_SKY_DEPTH, NON_SKY_THRESHOLD};

/// LayerNorm epsilon of every norm inside the heads (PyTorch default).
pub const HEAD_LN_EPS: f64 = 1e-5;
/// Scale of the UV positional embedding added to feature maps.
pub(crate) const POS_EMBED_RATIO: f32 = 0.1;
/// Base frequency of the UV sin/cos embedding.
pub(crate) const POS_EMBED_OMEGA0: f32 = 100.0;
/// Hidden width of every `output_conv2*` sequence.
pub(crate) const HEAD_HIDDEN: usize = 32;

/// Named intermediate tensors of one head forward (for parity tests); keys follow the fixture names without the
/// `head.` prefix (`stage{j}`, `rn{j}`, `fuse{4,3,2}`, `fuse{4,3,2}_aux`).
pub use super::Trace;

/// Sizes of a DPT head, constructed from explicit numbers (the presets are mapped by the caller).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DptConfig {
    /// Channels of the backbone features fed to the head (2·D with cat-token, D without).
    pub dim_in: usize,
    /// Width of the fusion chain (`features`).
    pub features: usize,
    /// Channels after each stage's 1×1 projection.
    pub out_channels: [usize; 4],
    /// Channels of the last 1×1 conv of `output_conv2`: DualDPT 2, DPT 1, GSDPT 38.
    pub output_dim: usize,
    /// ViT patch size (14 for every DA3 model).
    pub patch_size: usize,
    /// Views processed at once along B·S (the reference uses 8); has no numerical effect.
    pub chunk_size: usize,
    /// How the bilinear upsamples run (inference: `Native`; gradients through the head: `Matmul`).
    pub upsample: UpsampleMode,
}

/// Implementation of the bilinear (align_corners=True) upsamples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum UpsampleMode {
    /// candle's `upsample_bilinear2d`: fast, but candle 0.11.1 has no backward for it.
    #[default]
    Native,
    /// `Mh·X·Mwᵀ` with fixed interpolation matrices: differentiable, costs O(h·H·W) per channel.
    Matmul,
}

impl DptConfig {
    pub fn new(dim_in: usize, features: usize, out_channels: [usize; 4], output_dim: usize) -> Self {
        Self { dim_in, features, out_channels, output_dim, patch_size: 14, chunk_size: 8, upsample: UpsampleMode::Native }
    }

    pub(crate) fn validate(&self) -> anyhow::Result<()> {
        // features/2 carries a UV embedding (needs a multiple of 4) and GSDPT's merger starts at features/8.
        ensure!(self.features % 8 == 0 && self.features > 0, "DptConfig: features {} must be a multiple of 8", self.features);
        ensure!(self.chunk_size > 0, "DptConfig: chunk_size must be positive");
        ensure!(self.patch_size > 0, "DptConfig: patch_size must be positive");
        for (j, oc) in self.out_channels.iter().enumerate() {
            ensure!(oc % 4 == 0, "DptConfig: out_channels[{j}] = {oc} must be divisible by 4 (UV embedding)");
        }
        Ok(())
    }
}

