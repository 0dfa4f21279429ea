//! The Dual-Frequency Viewpoint Scheduling as `finetune` draws it (`rank_draws`: the loop's own draw of each step).
//!
//! - Against a hand-written 8-frame overlap matrix (tests/common/schedule_fixture.rs) whose curriculum intervals are
//!   worked out by hand from the documented rule: the drawn intervals and frame pairs, the g_max clip, the steps at
//!   which replay may happen and its intervals, and the replay statistics.
//! - On real DINOv2-S features (scripts/fetch_dinov2_weights.sh) of a synthetic forward walk: the scores are
//!   computed once and cached next to the output, a short run's logged intervals follow the rule restated here on
//!   those scores, and the README's figures for this walk (mean overlap above 0.9 up to interval 15; replay in the
//!   second half at about half the steps, uniform over 6..10) hold.

mod common;

use std::path::{Path, PathBuf};

use candle_core::Device;
use nalgebra::{Matrix3, Matrix4};
use common::schedule_fixture as fx;
use nodrift3r::data::synthetic::CameraPath;
use nodrift3r::data::{Frame, Scene};
use nodrift3r::train::finetune::{prepare, rank_draws, run, Draw, FinetuneConfig, IntervalOracle, OverlapOracle};
use nodrift3r::train::overlap::{load_overlap_model, overlap_scores, OverlapMatrix};
use nodrift3r::train::report::StepRecord;
use nodrift3r::train::viewpoints::{IntervalSource, ViewpointSchedule};

/// The draws of steps 0..cfg.steps as the run makes them (rank 0, one clip a step), without training.
fn draws(cfg: &FinetuneConfig, scenes: &[Scene], oracle: &dyn IntervalOracle) -> Vec<Draw> {
    (0..cfg.steps).map(|t| rank_draws(cfg, scenes, oracle, t, 0).unwrap().remove(0)).collect()
}

/// A run's settings with `schedule` over `steps` (only what the draws read matters: nothing is trained).
fn schedule_config(schedule: ViewpointSchedule, steps: usize) -> FinetuneConfig {
    FinetuneConfig { schedule, seed: 4, ..common::train::small_config(Path::new("unused-out"), Path::new("unused-data"), steps) }
}

/// The draws of a run on the hand fixture's scene: 8 frames (the draws read only their number) and its matrix.
fn hand_draws(schedule: ViewpointSchedule, steps: usize) -> Vec<Draw> {
    let frame = |i: usize| Frame {
        name: format!("f{i}"),
        image: PathBuf::from(format!("f{i}.png")),
        width: 56,
        height: 42,
        k: Matrix3::identity(),
        w2c: Matrix4::identity(),
    };
    let scene = Scene { name: "hand".into(), source: PathBuf::from("hand"), frames: (0..fx::FRAMES).map(frame).collect() };
    draws(&schedule_config(schedule, steps), &[scene], &OverlapOracle(vec![fx::overlap()]))
}

fn source(d: &Draw) -> &'static str {
    match d.source {
        IntervalSource::Curriculum => "curriculum",
        IntervalSource::Replay => "replay",
        IntervalSource::Fixed => "fixed",
    }
}

/// Two context views `interval` apart inside the scene, and the clip's one target strictly between them when
/// there is a frame between them.
fn assert_clip_spans_its_interval(d: &Draw, frames: usize) {
    let (c, g) = (&d.frames.context, d.frames.interval);
    assert!(c.len() == 2 && c[1] == c[0] + g && c[1] < frames, "{:?}", d.frames);
    assert_eq!(d.frames.targets.len(), usize::from(g >= 2), "{:?}", d.frames);
    assert!(d.frames.targets.iter().all(|&t| c[0] < t && t < c[1]), "{:?}", d.frames);
}

#[test]
fn the_curriculum_draws_the_hand_derived_intervals() {
    let m = fx::overlap();
    for (g, (s, by_hand)) in m.interval_profile().iter().zip(fx::PROFILE).enumerate() {
        assert!((s - by_hand).abs() < 1e-6, "s({g}) = {s}, by hand {by_hand}");
    }
    for (t, (&tau, &g)) in fx::TAU.iter().zip(&fx::G_CURR).enumerate() {
        assert_eq!(m.g_curr(tau), g, "g_curr(τ({t}) = {tau})");
    }
    for (g_max, expected) in [(15, fx::INTERVAL), (4, fx::INTERVAL_G_MAX_4)] {
        let d = hand_draws(ViewpointSchedule { g_max, replay: false, ..Default::default() }, fx::STEPS);
        assert_eq!(d.iter().map(|d| d.frames.interval).collect::<Vec<_>>(), expected, "g_max {g_max}");
        for (t, d) in d.iter().enumerate() {
            assert_eq!(d.source, IntervalSource::Curriculum, "step {t}");
            assert!((d.threshold - fx::TAU[t]).abs() < 1e-12, "step {t}: τ {} (by hand {})", d.threshold, fx::TAU[t]);
            assert_clip_spans_its_interval(d, fx::FRAMES);
        }
    }
}

#[test]
fn replay_joins_at_half_the_run_with_its_short_intervals() {
    // with probability 1 replay takes every step it may take: exactly the steps t ≥ T/2 (T = 11: from 6; T = 10:
    // from 5), while the first half keeps the curriculum
    for (steps, first) in [(fx::STEPS, fx::FIRST_REPLAY_STEP), (10, 5)] {
        let d = hand_draws(ViewpointSchedule { replay_probability: 1.0, ..Default::default() }, steps);
        let replayed: Vec<usize> = (0..steps).filter(|&t| d[t].source == IntervalSource::Replay).collect();
        assert_eq!(replayed, (first..steps).collect::<Vec<_>>(), "T = {steps}");
        for (t, d) in d.iter().enumerate() {
            if steps == fx::STEPS {
                fx::check_step(t, source(d), d.frames.interval);
            }
            assert!(t < first || fx::REPLAY_INTERVALS.contains(&d.frames.interval), "T = {steps}, step {t}: {:?}", d.frames);
            assert_clip_spans_its_interval(d, fx::FRAMES);
        }
    }

    // the paper's probability 0.5 over 2000 steps: no replay in the first 1000; in the second, replay at about half
    // the steps (binomial(1000, 0.5): 4σ ≈ 63) and, of those, g_small = 6 about a fifth of the time (the rest, 7..10,
    // is shrunk to 7; binomial(n, 0.2): 4σ = 4·√(0.16·n)); the other steps draw the curriculum's interval, the
    // number of leading hand means s(1), s(2), … above τ(t) (`PROFILE` falls, so that is g_curr)
    let steps = 2000;
    let d = hand_draws(ViewpointSchedule::default(), steps);
    assert!(d[..steps / 2].iter().all(|d| d.source == IntervalSource::Curriculum), "replay in the first half");
    let replays: Vec<usize> = d[steps / 2..].iter().filter(|d| d.source == IntervalSource::Replay).map(|d| d.frames.interval).collect();
    let n = replays.len() as f64;
    assert!((n - 500.0).abs() <= 63.0, "{n} replays in 1000 second-half steps");
    assert!(replays.iter().all(|g| fx::REPLAY_INTERVALS.contains(g)), "{replays:?}");
    let sixes = replays.iter().filter(|&&g| g == 6).count() as f64;
    assert!((sixes - n / 5.0).abs() <= 4.0 * (0.16 * n).sqrt(), "{sixes} of {n} replays at 6");
    for (t, d) in d.iter().enumerate().filter(|(_, d)| d.source == IntervalSource::Curriculum) {
        let tau = 1.0 - 0.25 * t as f64 / (steps - 1) as f64;
        let expected = fx::PROFILE[1..].iter().take_while(|&&s| s > tau).count().max(1);
        assert_eq!(d.frames.interval, expected, "step {t}, τ {tau}");
        assert_clip_spans_its_interval(d, fx::FRAMES);
    }
}

/// The README's rule restated on a matrix: the largest g such that the mean of o(i, i+g), and of every shorter
/// interval, is above τ; then clamped to [1, g_max].
fn interval_by_rule(m: &OverlapMatrix, tau: f64, g_max: usize) -> usize {
    let n = m.len();
    let mean = |g: usize| (0..n - g).map(|i| m.get(i, i + g) as f64).sum::<f64>() / (n - g) as f64;
    (1..n).take_while(|&g| mean(g) > tau).count().clamp(1, g_max)
}

#[test]
fn on_real_dinov2_features_the_cached_scores_drive_the_curriculum_and_replay() {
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
    eprintln!("DINOv2-S mean overlap s(g) of the 40-frame walk, g = 0..=15: {:?}", &profile[..=15]);
    assert!(profile[1] > profile[8] && profile[8] > profile[30], "overlap falls with the interval on a walk: {profile:?}");

    // the run's log: τ(t) = 1 − 0.25·t/(T−1), the curriculum's interval by the rule on the cached scores
    let log: Vec<StepRecord> =
        std::fs::read_to_string(out.join("log.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(log.len(), steps);
    for r in &log {
        let tau = 1.0 - 0.25 * r.step as f64 / (steps - 1) as f64;
        assert!((r.threshold - tau).abs() < 1e-12, "step {}: τ {}", r.step, r.threshold);
        match r.interval_source.as_str() {
            "curriculum" => assert_eq!(r.interval, interval_by_rule(&m, tau, 15), "step {}", r.step),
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

    // README: on this walk the mean overlap stays above 0.9 for every interval up to 15, so the curriculum reaches
    // g_max = 15 as soon as τ ≤ 0.9, i.e. from t = 0.4·(T−1) on (here T = 1000: by step 400, and stays there)
    assert!((1..=15).all(|g| profile[g] > 0.9), "mean overlap by interval: {:?}", &profile[..=15]);
    let long = schedule_config(ViewpointSchedule { replay: false, ..cfg.schedule.clone() }, 1000);
    let d = draws(&long, &scenes, oracle.as_ref());
    let reached = d.iter().position(|d| d.frames.interval == 15).expect("the curriculum never reaches g_max");
    assert!(reached <= 400, "g_max reached at step {reached} of 1000");
    assert!(d[reached..].iter().all(|d| d.frames.interval == 15));
    for (t, d) in d.iter().enumerate() {
        assert_eq!(d.frames.interval, interval_by_rule(&m, 1.0 - 0.25 * t as f64 / 999.0, 15), "step {t} of 1000");
    }

    // README: replay statistics on these features, over a 2000-step schedule: none in the first half; in the second,
    // at about half the steps (binomial(1000, 0.5): 4σ ≈ 63), each of 6..10 about a fifth of the time (4σ bounds;
    // every interval fits the 40 frames, so none is shrunk)
    let d = draws(&schedule_config(cfg.schedule.clone(), 2000), &scenes, oracle.as_ref());
    assert!(d[..1000].iter().all(|d| d.source == IntervalSource::Curriculum));
    let replays: Vec<usize> = d[1000..].iter().filter(|d| d.source == IntervalSource::Replay).map(|d| d.frames.interval).collect();
    let n = replays.len() as f64;
    assert!((n - 500.0).abs() <= 63.0, "{n} replays in 1000 second-half steps");
    for g in 6..=10 {
        let k = replays.iter().filter(|&&x| x == g).count() as f64;
        assert!((k - n / 5.0).abs() <= 4.0 * (n * 0.16).sqrt(), "interval {g}: {k} of {n} replays");
    }
    assert!(replays.iter().all(|g| (6..=10).contains(g)), "{replays:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
