//! The DA3 network, box by box: backbone (DINOv2 + cross-view attention), heads (DualDPT / DPT / GSDPT),
//! camera decoder and encoder, Gaussian adapter.

pub mod attention;
mod attention_kernel;
pub mod backbone;
mod band_sums;
pub mod blas;
pub mod block;
pub mod checkpoint;
pub mod custom_grad;
pub mod dispatch;
pub mod camera;
pub mod dinov2;
pub mod dpt;
pub mod gelu;
pub mod gs_adapter;
pub mod int8;
mod layer_norm;
pub mod lifting;
pub mod net;
pub mod ops;
pub mod ref_view;
pub mod rgc;
pub mod rgc_init;
pub mod rope;
pub mod softmax;
mod storage_slice;
pub mod vecmath;
pub mod winograd;

/// Named intermediate tensors, recorded on request for parity tests and debugging.
pub type Trace = std::collections::BTreeMap<String, candle_core::Tensor>;

/// The one way a forward records an intermediate tensor: a no-op unless a trace was asked for.
pub trait Recorder {
    fn record(&mut self, name: impl Into<String>, t: &candle_core::Tensor);
}

impl Recorder for Option<Trace> {
    fn record(&mut self, name: impl Into<String>, t: &candle_core::Tensor) {
        if let Some(map) = self {
            map.insert(name.into(), t.clone());
        }
    }
}

impl Recorder for Option<&mut Trace> {
    fn record(&mut self, name: impl Into<String>, t: &candle_core::Tensor) {
        if let Some(map) = self.as_deref_mut() {
            map.insert(name.into(), t.clone());
        }
    }
}
