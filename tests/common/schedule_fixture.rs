//! A hand-written fixture of the Dual-Frequency Viewpoint Scheduling (paper §3.3, README "Dual-Frequency Viewpoint
//! Scheduling"), independent of the code under test: an 8-frame overlap matrix and, worked out by hand from the
//! documented rule, the intervals of an 11-step run.
//!
//! The rule: τ(t) = 1 − 0.25·t/(T−1); s(g) = the mean of o(i, i+g) over the 8−g pairs g apart; g_curr(τ) = the
//! largest g with s(1), …, s(g) all above τ (0 when s(1) ≤ τ); the interval is min(max(g_curr, 1), g_max). Replay:
//! at steps t ≥ T/2, with probability 0.5, g_small ~ U{6..10} instead. Every interval is shrunk to what the scene
//! holds (a clip of 2 views of 8 frames spans at most 7), so replay gives 6 (g_small = 6) or 7 (g_small = 7..10).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nodrift3r::data::Scene;
use nodrift3r::train::overlap::{cache_key, cache_path, FeatureModel, OverlapMatrix};

pub const FRAMES: usize = 8;
pub const STEPS: usize = 11;

/// o(i, j). Its diagonals and their means (each mean at least 0.01 from every τ(t) of `TAU`, so no comparison is
/// a near tie; single entries do cross τ: at τ = 0.95, o(3, 4) = 0.94 lies below while s(1) = 0.96 lies above):
///   g = 1: .98 .95 .97 .94 .96 .97 .95  -> 6.72 / 7 = 0.96
///   g = 2: .96 .92 .95 .93 .94 .94      -> 5.64 / 6 = 0.94
///   g = 3: .93 .89 .92 .90 .91          -> 4.55 / 5 = 0.91
///   g = 4: .88 .85 .87 .86              -> 3.46 / 4 = 0.865
///   g = 5: .86 .82 .84                  -> 2.52 / 3 = 0.84
///   g = 6: .80 .78                      -> 1.58 / 2 = 0.79
///   g = 7: .60                          ->            0.60
#[rustfmt::skip]
pub const OVERLAP: [[f32; FRAMES]; FRAMES] = [
    [1.00, 0.98, 0.96, 0.93, 0.88, 0.86, 0.80, 0.60],
    [0.98, 1.00, 0.95, 0.92, 0.89, 0.85, 0.82, 0.78],
    [0.96, 0.95, 1.00, 0.97, 0.95, 0.92, 0.87, 0.84],
    [0.93, 0.92, 0.97, 1.00, 0.94, 0.93, 0.90, 0.86],
    [0.88, 0.89, 0.95, 0.94, 1.00, 0.96, 0.94, 0.91],
    [0.86, 0.85, 0.92, 0.93, 0.96, 1.00, 0.97, 0.94],
    [0.80, 0.82, 0.87, 0.90, 0.94, 0.97, 1.00, 0.95],
    [0.60, 0.78, 0.84, 0.86, 0.91, 0.94, 0.95, 1.00],
];

/// s(0..=7), the diagonal means above (s(0) = 1).
pub const PROFILE: [f64; FRAMES] = [1.0, 0.96, 0.94, 0.91, 0.865, 0.84, 0.79, 0.60];

/// τ(t) for T = 11: 1 − 0.025·t.
pub const TAU: [f64; STEPS] = [1.0, 0.975, 0.95, 0.925, 0.9, 0.875, 0.85, 0.825, 0.8, 0.775, 0.75];

/// g_curr(τ(t)), from `PROFILE`:
///   t = 0, 1 (τ 1, .975): s(1) = .96 is not above τ                       -> 0
///   t = 2 (τ .95):  s(1) .96 > τ, s(2) .94 not                           -> 1
///   t = 3 (τ .925): s(2) .94 > τ, s(3) .91 not                           -> 2
///   t = 4, 5 (τ .9, .875): s(3) .91 > τ, s(4) .865 not                   -> 3
///   t = 6 (τ .85):  s(4) .865 > τ, s(5) .84 not                          -> 4
///   t = 7, 8 (τ .825, .8): s(5) .84 > τ, s(6) .79 not                    -> 5
///   t = 9, 10 (τ .775, .75): s(6) .79 > τ, s(7) .60 not                  -> 6
pub const G_CURR: [usize; STEPS] = [0, 0, 1, 2, 3, 3, 4, 5, 5, 6, 6];

/// The curriculum's interval min(max(g_curr, 1), g_max) with g_max = 15 (no clipping: every g_curr fits).
pub const INTERVAL: [usize; STEPS] = [1, 1, 1, 2, 3, 3, 4, 5, 5, 6, 6];

/// The same with g_max = 4.
pub const INTERVAL_G_MAX_4: [usize; STEPS] = [1, 1, 1, 2, 3, 3, 4, 4, 4, 4, 4];

/// With T = 11, replay may be drawn from t ≥ 5.5, i.e. step 6 on.
pub const FIRST_REPLAY_STEP: usize = 6;

/// The intervals replay can give on this scene (see the module docs).
pub const REPLAY_INTERVALS: [usize; 2] = [6, 7];

pub fn overlap() -> OverlapMatrix {
    OverlapMatrix::from_values(FRAMES, OVERLAP.iter().flatten().copied().collect()).unwrap()
}

/// Checks one step of an 11-step run on this fixture (g_max 15, replay on): a curriculum step draws `INTERVAL`, a
/// replay step comes in the second half with a replay interval; nothing else.
pub fn check_step(step: usize, source: &str, interval: usize) {
    match source {
        "curriculum" => assert_eq!(interval, INTERVAL[step], "step {step}: the curriculum's interval"),
        "replay" => {
            assert!(step >= FIRST_REPLAY_STEP, "replay at step {step}, before T/2");
            assert!(REPLAY_INTERVALS.contains(&interval), "step {step}: replay interval {interval}");
        }
        other => panic!("step {step}: interval source `{other}`"),
    }
}

/// Writes `m` into `cache_dir` as the cached overlap scores of `scene` under `model`, in the format
/// `train::overlap::overlap_scores` reads back (safetensors: F32 [n, n] `overlap`, the cache key in the metadata),
/// so a run's `prepare` takes these scores for the scene instead of computing them. Returns the file.
pub fn plant_cache(scene: &Scene, model: &dyn FeatureModel, cache_dir: &Path, m: &OverlapMatrix) -> PathBuf {
    let path = cache_path(scene, model, cache_dir).unwrap();
    let n = m.len();
    let data: Vec<u8> = m.values().iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![n, n], &data).unwrap();
    let meta = HashMap::from([("key".to_string(), cache_key(scene, model).unwrap())]);
    let bytes = safetensors::serialize([("overlap", view)], Some(meta)).unwrap();
    std::fs::create_dir_all(cache_dir).unwrap();
    std::fs::write(&path, bytes).unwrap();
    path
}
