//! The DA3 network, box by box: backbone (DINOv2 + cross-view attention), heads (DualDPT / DPT / GSDPT),
//! camera decoder and encoder, Gaussian adapter.

pub mod attention;
pub mod backbone;
pub mod block;
pub mod camera;
pub mod dpt;
pub mod gs_adapter;
pub mod net;
pub mod ops;
pub mod ref_view;
pub mod rope;

/// Named intermediate tensors, recorded on request for parity tests and debugging.
pub type Trace = std::collections::BTreeMap<String, candle_core::Tensor>;
