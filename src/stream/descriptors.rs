//! Global image descriptors for loop retrieval, from DINOv2-S (the real weights `scripts/fetch_dinov2_weights.sh`
//! installs): the final-layernorm CLS token, or GeM pooling over the patch tokens ([`super::retrieval`]).

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::DType;

use super::retrieval::Descriptor;
use crate::model::dinov2::{images_to_tensor, preprocess_image, Dinov2};

/// Turns frames into L2-normalised global descriptors, one per image.
pub trait FrameDescriptors {
    fn describe(&self, images: &[&Path]) -> Result<Vec<Vec<f32>>>;
}

/// DINOv2 at its HF preprocessing (224² centre crop).
pub struct Dinov2Descriptors {
    pub model: Dinov2,
    pub kind: Descriptor,
}

/// Images per forward pass: bounds the activations, not the sequence.
const BATCH: usize = 16;

impl FrameDescriptors for Dinov2Descriptors {
    fn describe(&self, images: &[&Path]) -> Result<Vec<Vec<f32>>> {
        let mut out = Vec::with_capacity(images.len());
        for batch in images.chunks(BATCH) {
            let crops = batch
                .iter()
                .map(|p| preprocess_image(&crate::preprocess::load_rgb8(p)?).with_context(|| format!("preparing {} for DINOv2", p.display())))
                .collect::<Result<Vec<_>>>()?;
            let x = images_to_tensor(&crops, self.model.device())?;
            let tokens = self.model.forward(&x)?.to_dtype(DType::F32)?; // [B, 1 + Np, D]
            let (b, _, d) = tokens.dims3()?;
            for i in 0..b {
                out.push(self.kind.compute(&tokens.get(i)?.flatten_all()?.to_vec1::<f32>()?, d)?);
            }
        }
        Ok(out)
    }
}
