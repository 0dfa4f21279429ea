//! Fine-tuning (the paper's §3.2-3.3): everything that exists only for training lives here, one file per box —
//! `lpips` (perceptual loss), `losses` (RGB / camera / ray terms), `render_op` (the candle <-> splat-wgpu bridge),
//! `objective` (one evaluation of the whole objective on a clip).
pub mod losses;
pub mod lpips;
pub mod objective;
pub mod render_op;
