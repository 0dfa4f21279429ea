//! Data-parallel fine-tuning on the CPU: a world of ranks as threads (`LocalWorld`) against one process
//! accumulating the same clips — the same steps bit for bit, the sharded clip draws, the collectives' sums in rank
//! order, rank 0 as the only writer, resumption, and a failing rank stopping the world.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use nodrift3r::train::distributed::{Collective, LocalRank, LocalWorld, SingleProcess};
use nodrift3r::train::finetune::{
    prepare, prepare_distributed, rank_draws, run, run_distributed, shard_sub, FinetuneConfig, FinetuneSummary,
};
use nodrift3r::train::optimizer::Gradients;
use nodrift3r::train::report::StepRecord;

fn temp(name: &str) -> PathBuf {
    common::train::temp("dist", name)
}

fn scene(dir: &Path, frames: usize) -> PathBuf {
    common::train::walk(dir, frames)
}

/// tests/finetune.rs's small run with this file's settings (accumulation, checkpoints every 2 steps).
fn config(out: &Path, data: &Path, steps: usize, accumulate: usize) -> FinetuneConfig {
    FinetuneConfig {
        weight_decay: 0.01,
        warmup: 1,
        accumulate,
        save_every: 2,
        seed: 11,
        ..common::train::small_config(out, data, steps)
    }
}

/// The log without the wall-clock seconds (the only field that may differ between equal runs).
fn read_log(out: &Path) -> Vec<StepRecord> {
    let text = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let mut r: StepRecord = serde_json::from_str(l).unwrap();
            r.seconds = 0.0;
            r
        })
        .collect()
}

/// Every file under `root`, relative.
fn files(root: &Path) -> BTreeSet<String> {
    fn walk(dir: &Path, root: &Path, out: &mut BTreeSet<String>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, root, out);
            } else {
                out.insert(p.strip_prefix(root).unwrap().display().to_string());
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(root, root, &mut out);
    out
}

/// One `run_distributed` per rank, each in its own thread with its own model and dataset (rank r gets
/// `configs[r]`); the results in rank order.
fn run_world(configs: Vec<FinetuneConfig>) -> Vec<anyhow::Result<FinetuneSummary>> {
    let ranks = LocalWorld::new(configs.len());
    std::thread::scope(|s| {
        let handles: Vec<_> = ranks
            .into_iter()
            .zip(configs)
            .map(|(rank, cfg)| {
                s.spawn(move || {
                    let (scenes, oracle) = prepare_distributed(&cfg, &rank)?;
                    run_distributed(&cfg, &scenes, oracle.as_ref(), &rank)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("a rank panicked")).collect()
    })
}

fn model_bytes(out: &Path) -> Vec<u8> {
    std::fs::read(out.join("model/model.safetensors")).unwrap()
}

/// A finished 4-step run's folder as if the run had been killed after its step-2 checkpoint.
fn rewind_to_step_2(out: &Path) {
    std::fs::remove_dir_all(out.join("checkpoints/step-0000004")).unwrap();
    std::fs::remove_dir_all(out.join("model")).unwrap();
}

#[test]
fn a_world_of_two_takes_the_steps_of_one_process_accumulating_two() {
    let dir = temp("equal");
    let data = scene(&dir, 16);
    let steps = 4;

    // one process, 2 clips per step
    let single = config(&dir.join("single"), &data, steps, 2);
    let (scenes, oracle) = prepare(&single).unwrap();
    run(&single, &scenes, oracle.as_ref()).unwrap();

    // two ranks of 1 clip each, sharing OUT as the ranks of a real run do
    let world_out = dir.join("world");
    let results = run_world(vec![config(&world_out, &data, steps, 1), config(&world_out, &data, steps, 1)]);
    for (r, res) in results.iter().enumerate() {
        let s = res.as_ref().unwrap_or_else(|e| panic!("rank {r}: {e:#}"));
        assert_eq!(s.steps_run, steps, "rank {r}");
    }

    // the same model to start from, the same log (every loss term, PSNR, grad norm, drawn clip of rank 0), the
    // same weights at the end: bit for bit, since each rank sums exactly what accumulation sums, in the same order
    assert_eq!(std::fs::read(single.out.join("init/model.safetensors")).unwrap(), std::fs::read(world_out.join("init/model.safetensors")).unwrap());
    let (a, b) = (read_log(&single.out), read_log(&world_out));
    assert_eq!(a.len(), steps);
    assert_eq!(a, b, "the world's log is the single process's");
    assert!(a.iter().all(|r| r.grad_norm > 0.0 && r.loss.is_finite()));
    assert!(model_bytes(&single.out) == model_bytes(&world_out), "the world ends with the single process's weights");
    // rank 1 wrote nothing of its own into the shared folder: the same files as the single run's
    assert_eq!(files(&single.out), files(&world_out));
    let checkpoint = |out: &Path| std::fs::read(out.join("checkpoints/step-0000004/optimizer.safetensors")).unwrap();
    assert!(checkpoint(&single.out) == checkpoint(&world_out), "the same optimizer moments");

    // resume: as if killed after the step-2 checkpoint; rank 0 restores it and hands it to rank 1
    rewind_to_step_2(&world_out);
    let resumed = |out: &Path, accumulate: usize| FinetuneConfig { resume: true, ..config(out, &data, steps, accumulate) };
    let results = run_world(vec![resumed(&world_out, 1), resumed(&world_out, 1)]);
    for (r, res) in results.into_iter().enumerate() {
        let s = res.unwrap_or_else(|e| panic!("rank {r}: {e:#}"));
        assert_eq!((s.resumed_from, s.steps_run), (Some(2), 2), "rank {r}");
    }
    assert_eq!(read_log(&world_out), a, "the resumed world's log");
    let weights = model_bytes(&single.out);
    assert!(weights == model_bytes(&world_out), "the resumed world ends with the same weights");

    // resume on another number of ranks with the same W·A (README, "Training on several GPUs"): the world's step-2
    // checkpoint continued by one process accumulating 2, and the single process's by a world of 2; a W·A that
    // changes is refused before any step (the one-process runs reuse the first run's scenes: the same data)
    rewind_to_step_2(&world_out);
    let e = format!("{:#}", run(&resumed(&world_out, 1), &scenes, oracle.as_ref()).unwrap_err());
    assert!(e.contains("other settings"), "W·A 2 -> 1: {e}");
    let s = run(&resumed(&world_out, 2), &scenes, oracle.as_ref()).unwrap();
    assert_eq!((s.resumed_from, s.steps_run), (Some(2), 2));
    assert_eq!(read_log(&world_out), a, "W = 2 -> 1: the log");
    assert!(weights == model_bytes(&world_out), "W = 2 -> 1: the weights");
    rewind_to_step_2(&single.out);
    for (r, res) in run_world(vec![resumed(&single.out, 1), resumed(&single.out, 1)]).into_iter().enumerate() {
        let s = res.unwrap_or_else(|e| panic!("rank {r}: {e:#}"));
        assert_eq!((s.resumed_from, s.steps_run), (Some(2), 2), "rank {r}");
    }
    assert_eq!(read_log(&single.out), a, "W = 1 -> 2: the log");
    assert!(weights == model_bytes(&single.out), "W = 1 -> 2: the weights");

    // only rank 0 writes: with rank 1 pointed at a folder of its own (and an RGC model, so nobody makes
    // OUT/init), that folder is never even created
    let rgc = single.out.join("init");
    let (out0, out1) = (dir.join("rank0"), dir.join("rank1"));
    let mut c0 = config(&out0, &data, 2, 1);
    c0.model = rgc.to_str().unwrap().into();
    c0.save_every = 1;
    c0.val_every = 1;
    let mut c1 = c0.clone();
    c1.out = out1.clone();
    for res in run_world(vec![c0, c1]) {
        res.unwrap();
    }
    assert!(!out1.exists(), "rank 1 wrote {:?}", files(&out1));
    let written = files(&out0);
    for f in ["log.jsonl", "curves.png", "val/step-1.png", "val/step-2.png", "model/model.safetensors", "checkpoints/step-0000002/state.json"] {
        assert!(written.contains(f), "rank 0 wrote no {f}: {written:?}");
    }
    assert_eq!(read_log(&out0).len(), 2, "one record per step, from rank 0 alone");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ranks_draw_disjoint_shares_of_the_single_process_clips() {
    let dir = temp("shards");
    let data = scene(&dir, 24);
    let (world, accumulate, steps) = (2, 2, 200);
    let per_rank = config(&dir.join("out"), &data, steps, accumulate);
    let mut whole = per_rank.clone();
    whole.accumulate = world * accumulate;
    let (scenes, oracle) = prepare(&per_rank).unwrap();

    // the draw groups of the world are 0..W·A, each once
    let subs: BTreeSet<u64> = (0..world).flat_map(|r| (0..accumulate).map(move |m| shard_sub(r, accumulate, m))).collect();
    assert_eq!(subs, (0..(world * accumulate) as u64).collect());

    let mut differing = 0;
    for step in 0..steps {
        let shares: Vec<_> = (0..world).map(|r| rank_draws(&per_rank, &scenes, oracle.as_ref(), step, r).unwrap()).collect();
        assert!(shares.iter().all(|s| s.len() == accumulate));
        // the union, in rank order, is exactly what one process accumulating W·A clips draws
        let union: Vec<_> = shares.concat();
        assert_eq!(union, rank_draws(&whole, &scenes, oracle.as_ref(), step, 0).unwrap(), "step {step}");
        if shares[0] != shares[1] {
            differing += 1;
        }
    }
    // the ranks train on different clips (equal only when two independent draws happen to coincide)
    assert!(differing >= steps * 9 / 10, "ranks drew different clips in only {differing} of {steps} steps");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `f(rank)` on every rank of a new local world of `n`, each in its own thread; the results in rank order.
fn on_world<T: Send>(n: usize, f: impl Fn(&LocalRank) -> T + Sync) -> Vec<T> {
    let ranks = LocalWorld::new(n);
    std::thread::scope(|s| {
        let f = &f;
        let handles: Vec<_> = ranks.into_iter().map(|rank| s.spawn(move || f(&rank))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

#[test]
fn local_world_collectives_sum_in_rank_order() {
    let n = 3;
    let dev = Device::Cpu;
    let inputs: Vec<Gradients> = (0..n)
        .map(|r| {
            let mut g = Gradients::new();
            g.insert("a.weight".into(), Tensor::randn(0f32, 1.0, (4, 5), &dev).unwrap());
            g.insert("b.bias".into(), Tensor::randn(0f64, 1.0, 7, &dev).unwrap());
            // where the order shows: (1 + 1e8) - 1e8 = 0 in f32, while (-1e8 + 1e8) + 1 = 1
            let order = [[1f32], [1e8], [-1e8]][r];
            g.insert("c.order".into(), Tensor::new(&order, &dev).unwrap());
            g
        })
        .collect();
    let expected: Gradients = inputs[0]
        .keys()
        .map(|k| {
            let mut acc = inputs[0][k].clone();
            for g in &inputs[1..] {
                acc = (acc + &g[k]).unwrap();
            }
            (k.clone(), acc)
        })
        .collect();
    assert_eq!(values(&expected["c.order"]), vec![0.0]);

    let results = on_world(n, |rank| {
        let mut g = inputs[rank.rank()].clone();
        rank.all_reduce_sum(&mut g).unwrap();
        let mut stats = vec![rank.rank() as f64, 1.0, [0.1, 0.2, 0.3][rank.rank()]];
        rank.all_reduce_stats(&mut stats).unwrap();
        let mut mine = inputs[rank.rank()].clone();
        rank.broadcast_from_main(&mut mine).unwrap();
        rank.barrier().unwrap();
        (rank.world_size(), g, stats, mine)
    });
    for (r, (size, g, stats, broadcast)) in results.iter().enumerate() {
        assert_eq!(*size, n);
        assert_eq!(g.keys().collect::<Vec<_>>(), expected.keys().collect::<Vec<_>>());
        for (k, want) in &expected {
            assert_eq!(g[k].dims(), want.dims(), "rank {r} `{k}`");
            assert_eq!(g[k].dtype(), want.dtype(), "rank {r} `{k}`");
            // bit for bit (f32 values are exact in f64)
            assert_eq!(values(&g[k]), values(want), "rank {r} `{k}`");
        }
        assert_eq!(stats, &vec![3.0, 3.0, (0.1 + 0.2) + 0.3], "rank {r}");
        for (k, t) in broadcast {
            assert_eq!(values(t), values(&inputs[0][k]), "rank {r} got rank 0's `{k}`");
        }
    }

    // the world of one changes nothing
    let mut g = inputs[1].clone();
    SingleProcess.all_reduce_sum(&mut g).unwrap();
    assert_eq!(values(&g["a.weight"]), values(&inputs[1]["a.weight"]));
    assert_eq!((SingleProcess.rank(), SingleProcess.world_size(), SingleProcess.is_main()), (0, 1, true));
}

#[test]
fn mismatched_or_missing_ranks_are_errors_not_hangs() {
    let dev = Device::Cpu;
    // different gradient names on different ranks: every rank gets the error
    let errors = on_world(2, |rank| {
        let mut g = Gradients::new();
        g.insert(format!("p{}", rank.rank()), Tensor::zeros(2, DType::F32, &dev).unwrap());
        rank.all_reduce_sum(&mut g).unwrap_err().to_string()
    });
    assert!(errors.iter().all(|e| e.contains("different gradients")), "{errors:?}");
    // different collectives
    let errors = on_world(2, |rank| if rank.rank() == 0 { rank.barrier() } else { rank.all_reduce_stats(&mut [1.0]) }.unwrap_err().to_string());
    assert!(errors.iter().all(|e| e.contains("out of step")), "{errors:?}");
    // a rank that is gone (its thread ended) does not leave the others waiting
    let errors = on_world(3, |rank| if rank.rank() == 2 { None } else { Some(rank.barrier().unwrap_err().to_string()) });
    assert!(errors.iter().flatten().all(|e| e.contains("2] of the local world left")), "{errors:?}");
}

#[test]
fn a_failing_rank_stops_every_rank() {
    let dir = temp("fail");
    let data = scene(&dir, 4);
    let cfg = config(&dir.join("out"), &data, 2, 1);

    // ranks started with different options refuse to train together
    let mut other = cfg.clone();
    other.steps = 3;
    for (r, res) in run_world(vec![cfg.clone(), other]).into_iter().enumerate() {
        let e = format!("{:#}", res.unwrap_err());
        assert!(e.contains("rank 1 was started with other training options"), "rank {r}: {e}");
    }

    // rank 1's frames become unreadable after loading: it fails in step 0, and rank 0 stops there too
    let ranks = LocalWorld::new(2);
    let results: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = ranks
            .into_iter()
            .map(|rank| {
                let cfg = cfg.clone();
                s.spawn(move || {
                    let (mut scenes, oracle) = prepare_distributed(&cfg, &rank)?;
                    if rank.rank() == 1 {
                        for f in &mut scenes[0].frames {
                            f.image = f.image.with_file_name(format!("missing-{}.png", f.name));
                        }
                    }
                    run_distributed(&cfg, &scenes, oracle.as_ref(), &rank)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let e0 = format!("{:#}", results[0].as_ref().unwrap_err());
    let e1 = format!("{:#}", results[1].as_ref().unwrap_err());
    assert!(e0.contains("step 0") && e0.contains("rank(s) [1] of 2 failed"), "{e0}");
    assert!(e1.contains("missing-"), "rank 1 reports its own cause: {e1}");
    let log = std::fs::read_to_string(dir.join("out/log.jsonl")).unwrap_or_default();
    assert!(log.is_empty() && !dir.join("out/checkpoints").exists(), "no step completed: {log}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_cli_takes_a_world_only_with_the_cuda_feature() {
    let bin = env!("CARGO_BIN_EXE_nodrift3r");
    let dir = temp("cli");
    let finetune = |extra: &[&str]| {
        let o = std::process::Command::new(bin)
            .args(["finetune", "--model", "m", "--data", "d", "-o"])
            .arg(dir.join("out"))
            .args(extra)
            .output()
            .unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = finetune(&["--world-size", "2", "--rank", "1"]);
    assert!(e.contains("--rendezvous"), "{e}");
    let e = finetune(&["--world-size", "2", "--rank", "2", "--rendezvous", "f"]);
    assert!(e.contains("--rank 2 is not in a world of 2"), "{e}");
    if cfg!(not(feature = "cuda")) {
        let e = finetune(&["--world-size", "2", "--rank", "0", "--rendezvous", "f"]);
        assert!(e.contains("--features cuda"), "{e}");
    }
    assert!(!dir.join("out").exists(), "nothing written");
    std::fs::remove_dir_all(&dir).unwrap();
}
