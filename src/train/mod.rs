//! Fine-tuning (the paper's §3.2-3.3): everything that exists only for training lives here, one file per box —
//! `losses` (RGB / camera / ray terms; the perceptual term is [`crate::lpips`], shared with `eval`), `render_op`
//! (the candle <-> splat-wgpu bridge), `clip` (a training clip's frames and tensors), `objective` (one evaluation of
//! the whole objective on a clip), `viewpoints` (Dual-Frequency Viewpoint Scheduling), `optimizer` (AdamW groups,
//! warm-up + cosine), `state` (checkpoints), `report` (log, curves, validation images), `distributed` (data-parallel
//! collectives: threads on the CPU, NCCL with `cuda`), `finetune` (the loop) and `cli` (the `finetune` command).
pub mod clip;
pub mod distributed;
pub mod finetune;
pub mod losses;
pub mod objective;
pub mod optimizer;
pub mod overlap;
pub mod render_op;
pub mod report;
pub mod state;
pub mod viewpoints;
