//! Fine-tuning (the paper's §3.2-3.3): everything that exists only for training lives here, one file per box —
//! `lpips` (perceptual loss), `losses` (RGB / camera / ray terms), `render_op` (the candle <-> splat-wgpu bridge),
//! `objective` (one evaluation of the whole objective on a clip), `viewpoints` (Dual-Frequency Viewpoint Scheduling),
//! `optimizer` (AdamW groups, warm-up + cosine), `state` (checkpoints), `report` (log, curves, validation images),
//! `distributed` (data-parallel collectives: threads on the CPU, NCCL with `cuda`) and `finetune` (the loop).
pub mod distributed;
pub mod finetune;
pub mod losses;
pub mod lpips;
pub mod objective;
pub mod optimizer;
pub mod overlap;
pub mod render_op;
pub mod report;
pub mod state;
pub mod viewpoints;
