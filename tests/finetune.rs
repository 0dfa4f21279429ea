//! `finetune` end to end on a tiny model (the seeded any-view fixture, turned into an RGC model) and synthetic scenes
//! with exact cameras: learning (context views and held-out views under `eval`), the overlap curriculum in the loop,
//! the ray-loss path, resumption after SIGKILL, the output model, freezing, NaN stops and bad data.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::Device;
use common::schedule_fixture as fx;
use nodrift3r::data::dataset::load_dataset;
use nodrift3r::data::Scene;
use nodrift3r::eval::benchmark::{summarise, EvalConfig, TargetRoute};
use nodrift3r::pipeline::ComputeDevice;
use nodrift3r::train::finetune::{prepare, run, FinetuneConfig, Freeze};
use nodrift3r::train::losses::LossWeights;
use nodrift3r::train::overlap::load_overlap_model;
use nodrift3r::train::render_op::RasterBackend;
use nodrift3r::train::report::StepRecord;
use nodrift3r::train::viewpoints::ViewpointSchedule;

const BIN: &str = env!("CARGO_BIN_EXE_nodrift3r");

fn temp(name: &str) -> PathBuf {
    common::train::temp("ft", name)
}

fn scene(dir: &Path, frames: usize) -> PathBuf {
    common::train::walk(dir, frames)
}

fn config(out: &Path, data: &Path, steps: usize) -> FinetuneConfig {
    common::train::small_config(out, data, steps)
}

fn read_log(out: &Path) -> Vec<StepRecord> {
    std::fs::read_to_string(out.join("log.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.collect();
    v.iter().sum::<f64>() / v.len() as f64
}

/// Views of the training walk `walk(_, n)` that the run never loaded: the walk of 2n−1 frames follows the same path
/// twice as densely (its frame 2i, at t = 2i/(2n−2), is training frame i), so its odd frames are new. Each clip is
/// 7 of its frames from an even one: `eval` at 2 views takes the first and last (training frames k and k+3, 3 apart
/// like the run's clips) as context and the middle, odd, frame as the target.
fn held_out_clips(dir: &Path, n: usize) -> Vec<Scene> {
    let dense = load_dataset(&[common::train::walk(dir, 2 * n - 1)]).unwrap().remove(0);
    (0..=dense.frames.len() - 7)
        .step_by(4)
        .map(|s| Scene { name: format!("from-{s:02}"), source: dense.source.clone(), frames: dense.frames[s..s + 7].to_vec() })
        .collect()
}

/// `eval`'s mean target PSNR of each model on `clips`: 2 context views and 1 target per clip, the target camera
/// aligned into the predicted frame (the `aligned` route), at the run's resolution, CPU rasterizer, no LPIPS.
fn eval_target_psnr(train: &FinetuneConfig, models: &[&Path], clips: &[Scene], out: &Path) -> Vec<f64> {
    let cfg = EvalConfig {
        models: models.iter().map(|m| m.to_str().unwrap().to_string()).collect(),
        views: vec![2],
        targets: 1,
        res: train.res,
        resize: train.resize,
        route: TargetRoute::Aligned,
        refine: Default::default(),
        lpips: false,
        backend: RasterBackend::CpuF32,
        out: out.to_path_buf(),
        seed: 0,
        stream: None,
    };
    let results = nodrift3r::eval::benchmark::run(&cfg, clips, ComputeDevice::Cpu).unwrap();
    results.iter().map(|r| summarise(&r.by_views[&2]).psnr.expect("an RGC model renders the targets")).collect()
}

/// How much training must raise `eval`'s PSNR on held-out views. Before training the RGC model's rays, depth and
/// cameras are random and its Gaussians mostly miss the view (its context renders score 6.4 dB in the first
/// steps). The run renders a target inside every clip from its true camera, the same
/// kind of view as these (one frame inside a 3-frame interval), and lifts the context views by 8.6 dB (6.4 -> 15).
/// A trainer that does not learn leaves the weights, hence this PSNR, unchanged (a gain of 0), one that diverges
/// lowers it, and the run is deterministic, so the margin needs no room for noise: 2 dB (the targets' MSE down by
/// more than a third) asks a working trainer to carry about a quarter of the context views' gain to unseen views.
const HELD_OUT_GAIN_DB: f64 = 2.0;

#[test]
fn the_loss_falls_and_the_context_and_held_out_views_render_better() {
    let dir = temp("learn");
    let data = scene(&dir, 24);
    let cfg = config(&dir.join("out"), &data, 40);
    let (scenes, oracle) = prepare(&cfg).unwrap();
    let summary = run(&cfg, &scenes, oracle.as_ref()).unwrap();
    assert_eq!(summary.steps_run, 40);
    let log = read_log(&cfg.out);
    assert_eq!(log.len(), 40);
    let (first, last) = (&log[..5], &log[35..]);
    let (l0, l1) = (mean(first.iter().map(|r| r.loss)), mean(last.iter().map(|r| r.loss)));
    let (p0, p1) = (mean(first.iter().map(|r| r.psnr)), mean(last.iter().map(|r| r.psnr)));
    assert!(l1 < 0.6 * l0, "loss {l0:.4} -> {l1:.4}");
    assert!(p1 > p0 + 3.0, "context PSNR {p0:.2} -> {p1:.2} dB");
    // every record names its interval and its source; replay appears only in the second half
    assert!(log.iter().all(|r| r.interval >= 1 && r.views == 2 && r.cam.is_some() && r.ray.is_some() && r.lpips.is_none()));
    assert!(log[..20].iter().all(|r| r.interval_source == "fixed"));
    assert!(log[20..].iter().any(|r| r.interval_source == "replay"));
    // what the run writes
    let curves = image::open(cfg.out.join("curves.png")).unwrap();
    assert_eq!((curves.width(), curves.height()), (960, 540));
    assert!(image::open(cfg.out.join("val/step-40.png")).is_ok(), "a validation image at the end");
    assert!(cfg.out.join("checkpoints/step-0000040/weights.safetensors").is_file());

    // views the run never saw, under `eval`: the model before training (OUT/init) against the trained one
    let clips = held_out_clips(&dir.join("dense"), 24);
    assert_eq!(clips.len(), 11);
    let init = cfg.out.join("init");
    let psnr = eval_target_psnr(&cfg, &[init.as_path(), summary.model_dir.as_path()], &clips, &dir.join("eval"));
    let (before, after) = (psnr[0], psnr[1]);
    eprintln!("held-out target PSNR (eval, {} clips): {before:.2} -> {after:.2} dB; context {p0:.2} -> {p1:.2} dB", clips.len());
    assert!(after > before + HELD_OUT_GAIN_DB, "held-out target PSNR {before:.2} -> {after:.2} dB (needs +{HELD_OUT_GAIN_DB} dB)");

    // the result is a model folder `reconstruct` takes unchanged
    let rec = Command::new(BIN)
        .args(["reconstruct", data.join("frame_00000.png").to_str().unwrap(), data.join("frame_00004.png").to_str().unwrap()])
        .args(["--model", summary.model_dir.to_str().unwrap(), "--export", "gs_ply,cameras", "--process-res", "56", "-o"])
        .arg(dir.join("rec"))
        .output()
        .unwrap();
    assert!(rec.status.success(), "{}", String::from_utf8_lossy(&rec.stderr));
    let g = splat_wgpu::ply::read_ply(&dir.join("rec/gaussians.ply")).unwrap();
    assert!(g.len() > 1000);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn with_the_curriculum_on_the_logged_intervals_follow_the_hand_derived_schedule() {
    // the hand fixture's 8-frame overlap matrix (tests/common/schedule_fixture.rs) planted as the walk's cached
    // scores: the run's scheduler reads them like DINOv2's, and the logged intervals can be checked against values
    // worked out by hand; the paper's schedule otherwise (τ 1 -> 0.75, g_max 15, replay at p = 0.5 from T/2)
    let dir = temp("curriculum");
    let data = scene(&dir, fx::FRAMES);
    let mut cfg = config(&dir.join("out"), &data, fx::STEPS);
    cfg.schedule = ViewpointSchedule { g_max: 15, ..Default::default() };
    assert!(cfg.schedule.curriculum && cfg.schedule.replay);
    let walk = load_dataset(&cfg.data).unwrap().remove(0);
    // the feature model `prepare` loads (DINOv2-S, or the DA3 stand-in without its weights): the cache is keyed on it
    let features = load_overlap_model(cfg.overlap_model.as_deref(), Some(cfg.model.as_str()), &cfg.device).unwrap();
    let cached = fx::plant_cache(&walk, &features, &cfg.out.join("overlap"), &fx::overlap());
    let planted = std::fs::read(&cached).unwrap();
    let (scenes, oracle) = prepare(&cfg).unwrap();
    run(&cfg, &scenes, oracle.as_ref()).unwrap();
    // the planted file is the only one and unchanged: `prepare` looked it up and took it (a cache under another
    // key would sit beside it, an unusable one would have been recomputed and rewritten)
    let files: Vec<PathBuf> = std::fs::read_dir(cfg.out.join("overlap")).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(files, vec![cached.clone()]);
    assert!(std::fs::read(&cached).unwrap() == planted, "the planted scores were rewritten");

    let log = read_log(&cfg.out);
    assert_eq!(log.len(), fx::STEPS);
    for r in &log {
        assert!((r.threshold - fx::TAU[r.step]).abs() < 1e-12, "step {}: τ {} (by hand {})", r.step, r.threshold, fx::TAU[r.step]);
        fx::check_step(r.step, &r.interval_source, r.interval);
        assert_eq!(r.targets, usize::from(r.interval >= 2), "step {}: a target inside every clip wider than 1", r.step);
    }
    // the first half, where replay may not come, is the curriculum by hand in full
    let first: Vec<usize> = log[..fx::FIRST_REPLAY_STEP].iter().map(|r| r.interval).collect();
    assert_eq!(first, fx::INTERVAL[..fx::FIRST_REPLAY_STEP], "{log:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_ray_loss_alone_brings_the_rays_to_the_ground_truth() {
    // one two-frame scene: every step sees the same clip, whose rays the model must learn
    let dir = temp("rays");
    let data = scene(&dir, 2);
    // (a random tiny model first learns the mean ray, a plateau near 0.25, then the per-pixel directions)
    let mut cfg = config(&dir.join("out"), &data, 150);
    cfg.targets = 0;
    cfg.weights = LossWeights { mse: 0.0, lpips: 0.0, cam: 0.0, ray: 1.0 };
    cfg.backbone_lr_scale = 1.0;
    cfg.weight_decay = 0.05;
    cfg.warmup = 5;
    cfg.clip_grad = None;
    cfg.schedule.replay = false;
    cfg.seed = 0;
    let (scenes, oracle) = prepare(&cfg).unwrap();
    run(&cfg, &scenes, oracle.as_ref()).unwrap();
    let log = read_log(&cfg.out);
    let first = log[0].ray.unwrap();
    let last = mean(log[145..].iter().map(|r| r.ray.unwrap()));
    assert!(last < 0.1 * first, "ray loss {first:.4} -> {last:.4}");
    assert!(log.iter().all(|r| r.cam.is_none() && r.lpips.is_none()), "terms with weight 0 are not evaluated");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The binary on `data` with the small run's options; `overrides` replace or add options.
fn finetune_cmd(out: &Path, data: &Path, steps: usize, resume: bool, overrides: &[(&str, &str)]) -> Command {
    let steps = steps.to_string();
    let model = common::fixture_dir("da3/swiglu");
    let mut opts: Vec<(&str, &str)> = vec![
        ("--model", model.to_str().unwrap()),
        ("--data", data.to_str().unwrap()),
        ("--steps", &steps),
        ("--views", "2"),
        ("--targets", "1"),
        ("--res", "56"),
        ("--renderer", "cpu"),
        ("--lpips-weight", "0"),
        ("--g-max", "3"),
        ("--save-every", "2"),
        ("--keep", "2"),
        ("--val-every", "0"),
        ("--lr", "2e-3"),
        ("--warmup", "2"),
        ("--threads", "2"),
        ("--seed", "9"),
    ];
    for (k, v) in overrides {
        match opts.iter_mut().find(|(key, _)| key == k) {
            Some(slot) => slot.1 = v,
            None => opts.push((k, v)),
        }
    }
    let mut c = Command::new(BIN);
    c.args(["finetune", "--no-curriculum", "-o"]).arg(out);
    for (k, v) in opts {
        c.args([k, v]);
    }
    if resume {
        c.arg("--resume");
    }
    c.stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

/// Kills the run once `ready` holds (polling), with SIGKILL.
fn kill_when(cmd: &mut Command, ready: impl Fn() -> bool) {
    let mut child = cmd.spawn().unwrap();
    let t = Instant::now();
    while !ready() {
        assert!(t.elapsed() < Duration::from_secs(300), "the run never reached the kill point");
        assert!(child.try_wait().unwrap().is_none(), "the run ended before the kill point");
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
}

#[test]
fn a_run_killed_mid_step_and_mid_checkpoint_resumes_into_the_same_loss_sequence() {
    let dir = temp("resume");
    let data = scene(&dir, 16);
    let steps = 10;
    let straight = dir.join("straight");
    let o = finetune_cmd(&straight, &data, steps, false, &[]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let killed = dir.join("killed");
    let ckpts = killed.join("checkpoints");
    // 1: while a checkpoint is being written (its temporary folder exists)
    kill_when(&mut finetune_cmd(&killed, &data, steps, false, &[]), || {
        std::fs::read_dir(&ckpts).map(|d| d.flatten().any(|e| e.file_name().to_string_lossy().ends_with(".tmp"))).unwrap_or(false)
    });
    // 2: in the middle of a later step (after the log has moved past the newest checkpoint)
    let log_lines = || std::fs::read_to_string(killed.join("log.jsonl")).map(|t| t.lines().count()).unwrap_or(0);
    let before = log_lines();
    kill_when(&mut finetune_cmd(&killed, &data, steps, true, &[]), || log_lines() >= before.max(1) + 3);
    let o = finetune_cmd(&killed, &data, steps, true, &[]).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("resuming after step"), "{stderr}");

    let (a, b) = (read_log(&straight), read_log(&killed));
    assert_eq!(a.len(), steps);
    assert_eq!(b.iter().map(|r| r.step).collect::<Vec<_>>(), (0..steps).collect::<Vec<_>>(), "one record per step");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((x.loss, x.mse, x.cam, x.ray, x.interval), (y.loss, y.mse, y.cam, y.ray, y.interval), "step {}", x.step);
    }
    // only complete checkpoints remain, the last two
    let names: Vec<String> = std::fs::read_dir(&ckpts).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    let mut names = names;
    names.sort();
    assert_eq!(names, vec!["step-0000008", "step-0000010"]);
    let wa = std::fs::read(straight.join("model/model.safetensors")).unwrap();
    let wb = std::fs::read(killed.join("model/model.safetensors")).unwrap();
    assert!(wa == wb, "the resumed run ends with the same weights");

    // a second run into the same folder without --resume refuses to overwrite it
    let o = finetune_cmd(&killed, &data, steps, false, &[]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Two fresh processes with the same options give the same run, bit for bit: every step's loss and gradient norm,
/// and the final weights. On the wgpu rasterizer (lavapipe here, many threads) with clipping active, so a
/// gradient summed in a varying order (float atomics, a HashMap walk) shows within a few steps and is amplified.
#[test]
fn two_fresh_runs_with_one_seed_are_bit_identical() {
    let dir = temp("repro");
    let data = scene(&dir, 16);
    let steps = 8;
    let opts = [("--renderer", "gpu"), ("--views", "3"), ("--res", "112"), ("--clip-grad", "0.5"), ("--seed", "1")];
    let runs: Vec<PathBuf> = ["a", "b"]
        .iter()
        .map(|name| {
            let out = dir.join(name);
            let o = finetune_cmd(&out, &data, steps, false, &opts).output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            assert!(String::from_utf8_lossy(&o.stderr).contains("rasterizing on"), "the run names its rasterizer");
            out
        })
        .collect();
    let (a, b) = (read_log(&runs[0]), read_log(&runs[1]));
    assert_eq!((a.len(), b.len()), (steps, steps));
    assert!(a.iter().filter(|r| r.grad_norm > 0.5).count() >= steps / 2, "clipping is active: {:?}", a.iter().map(|r| r.grad_norm).collect::<Vec<_>>());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            (x.loss.to_bits(), x.grad_norm.to_bits(), x.mse.to_bits()),
            (y.loss.to_bits(), y.grad_norm.to_bits(), y.mse.to_bits()),
            "step {}: loss {} vs {}, grad norm {} vs {}",
            x.step,
            x.loss,
            y.loss,
            x.grad_norm,
            y.grad_norm
        );
    }
    let weights = |out: &Path| std::fs::read(out.join("model/model.safetensors")).unwrap();
    assert!(weights(&runs[0]) == weights(&runs[1]), "the two runs end with the same weights");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn freezing_the_backbone_trains_only_the_heads() {
    let dir = temp("freeze");
    let data = scene(&dir, 8);
    let mut cfg = config(&dir.join("out"), &data, 3);
    cfg.freeze = Freeze::Backbone;
    let (scenes, oracle) = prepare(&cfg).unwrap();
    let summary = run(&cfg, &scenes, oracle.as_ref()).unwrap();
    let before = candle_core::safetensors::load(cfg.out.join("init/model.safetensors"), &Device::Cpu).unwrap();
    let after = candle_core::safetensors::load(summary.model_dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let (mut same_backbone, mut changed_heads) = (0, 0);
    for (name, b) in &before {
        let a = &after[name];
        let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        if name.starts_with("model.backbone.") {
            assert_eq!(diff, 0.0, "{name} changed with the backbone frozen");
            same_backbone += 1;
        } else if diff > 0.0 {
            changed_heads += 1;
        }
    }
    assert!(same_backbone > 10 && changed_heads > 10, "{same_backbone} backbone tensors kept, {changed_heads} head tensors trained");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_diverging_run_stops_at_the_step_and_keeps_the_last_good_checkpoint() {
    let dir = temp("nan");
    let data = scene(&dir, 8);
    let out = dir.join("out");
    let o = finetune_cmd(&out, &data, 6, false, &[("--lr", "1e12"), ("--clip-grad", "0"), ("--warmup", "0"), ("--save-every", "1")]).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(stderr.contains("on scene `scene`") && stderr.contains("Last good checkpoint"), "{stderr}");
    let after = stderr.split("error: step ").nth(1).expect(&stderr);
    let step: usize = after.chars().take_while(|c| c.is_ascii_digit()).collect::<String>().parse().expect(&stderr);
    assert!(out.join(format!("checkpoints/step-{step:07}/weights.safetensors")).is_file(), "the checkpoint before step {step}");
    assert!(!out.join("model").exists(), "no model folder from a failed run");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_data_gets_one_clear_line_before_any_training() {
    let dir = temp("bad");
    let data = scene(&dir, 4);
    let run_on = |data: &Path, extra: &[(&str, &str)]| {
        let out = dir.join("out");
        let _ = std::fs::remove_dir_all(&out);
        let o = finetune_cmd(&out, data, 2, false, extra).output().unwrap();
        assert!(!o.status.success());
        assert!(!out.join("checkpoints").exists() && !out.join("log.jsonl").exists(), "nothing written for bad data");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    // fewer frames than --views
    let e = run_on(&data, &[("--views", "6")]);
    assert!(e.contains("has 4 frames") && e.contains("--views needs at least 6"), "{e}");
    // an empty folder
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = run_on(&empty, &[]);
    assert!(e.contains(empty.file_name().unwrap().to_str().unwrap()), "{e}");
    // a frame that does not decode
    std::fs::write(data.join("frame_00002.png"), b"not a png").unwrap();
    let e = run_on(&data, &[]);
    assert!(e.contains("frame_00002.png") && e.contains("unreadable"), "{e}");
    // a frame of another size than its camera
    image::RgbImage::new(30, 20).save(data.join("frame_00002.png")).unwrap();
    let e = run_on(&data, &[]);
    assert!(e.contains("frame_00002.png") && e.contains("30x20"), "{e}");
    // a missing frame
    std::fs::remove_file(data.join("frame_00002.png")).unwrap();
    let e = run_on(&data, &[]);
    assert!(e.contains("frame_00002"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
