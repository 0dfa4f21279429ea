//! The overlap curriculum inside `finetune`, on real DINOv2-S features (scripts/fetch_dinov2_weights.sh) of a
//! synthetic forward walk: the scores are computed once and cached next to the output, the logged intervals follow
//! `min(max(g_curr(τ(t)), 1), g_max)` of those scores in the first half, and replay joins in the second.

mod common;

use std::path::PathBuf;

use candle_core::Device;
use nodrift3r::data::synthetic::CameraPath;
use nodrift3r::train::finetune::{prepare, run, FinetuneConfig};
use nodrift3r::train::overlap::{load_overlap_model, overlap_scores};
use nodrift3r::train::report::StepRecord;
use nodrift3r::train::viewpoints::ViewpointSchedule;

#[test]
fn logged_intervals_follow_the_cached_overlap_curriculum_then_replay() {
    let dir = common::train::temp("ft", "schedule");
    let data = common::train::synthetic_scene(&dir, 40, CameraPath::Forward, 1);
    let out = dir.join("out");
    let steps = 24;
    let cfg = FinetuneConfig {
        targets: 0,
        lr: 1e-3,
        backbone_lr_scale: 0.1,
        warmup: 1,
        schedule: ViewpointSchedule { g_max: 15, ..Default::default() },
        keep_checkpoints: 1,
        seed: 2,
        ..common::train::small_config(&out, &data, steps)
    };
    let (scenes, oracle) = prepare(&cfg).expect("DINOv2-S weights: run scripts/fetch_dinov2_weights.sh");
    let cached: Vec<PathBuf> = std::fs::read_dir(out.join("overlap")).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(cached.len(), 1, "one cache file per scene: {cached:?}");
    let stamp = std::fs::metadata(&cached[0]).unwrap().modified().unwrap();
    run(&cfg, &scenes, oracle.as_ref()).unwrap();

    // the same scores again, from the cache (the file is not rewritten)
    let features = load_overlap_model(None, None, &Device::Cpu).unwrap();
    let m = overlap_scores(&scenes[0], &features, &out.join("overlap")).unwrap();
    assert_eq!(std::fs::metadata(&cached[0]).unwrap().modified().unwrap(), stamp, "the cached scores were reused");
    let profile = m.interval_profile();
    assert!(profile[1] > profile[8] && profile[8] > profile[30], "overlap falls with the interval on a walk: {profile:?}");

    let log: Vec<StepRecord> =
        std::fs::read_to_string(out.join("log.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(log.len(), steps);
    let schedule = &cfg.schedule;
    for r in &log {
        let tau = schedule.threshold(r.step, steps);
        assert!((r.threshold - tau).abs() < 1e-12);
        match r.interval_source.as_str() {
            "curriculum" => assert_eq!(r.interval, m.g_curr(tau).clamp(1, 15), "step {}", r.step),
            "replay" => {
                assert!(r.step >= steps / 2, "replay only in the second half (step {})", r.step);
                assert!((6..=10).contains(&r.interval));
            }
            other => panic!("unexpected interval source {other}"),
        }
    }
    assert_eq!(log[0].interval, 1, "τ = 1 admits no interval beyond 1");
    let curriculum: Vec<usize> = log.iter().filter(|r| r.interval_source == "curriculum").map(|r| r.interval).collect();
    assert!(curriculum.windows(2).all(|w| w[0] <= w[1]), "easy to hard: {curriculum:?}");
    assert!(*curriculum.last().unwrap() > 1, "the interval grows as τ anneals: {curriculum:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
