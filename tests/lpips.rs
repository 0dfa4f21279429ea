//! LPIPS parity with the official `lpips==0.1.4` package (fixtures/lpips, made by scripts/make_lpips_fixtures.py):
//! distances and d(distance)/d(img0) on crops of the Motorcycle pair, AlexNet and VGG16, in f64 and f32.
//!
//! Needs the real weights (scripts/fetch_lpips_weights.sh into the default folder, as .ci/run does); without them
//! these tests fail, naming the missing file and the script.
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use nodrift3r::lpips::{default_weights_dir, Lpips, Net};

const BATCHES: [&str; 3] = ["sq", "rect", "odd"];

fn fixture() -> HashMap<String, Tensor> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/lpips/pairs.safetensors");
    candle_core::safetensors::load(&path, &Device::Cpu).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn get(fx: &HashMap<String, Tensor>, key: &str) -> Tensor {
    fx.get(key).unwrap_or_else(|| panic!("fixture has no `{key}`")).clone()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

/// u8 images -> [0,1] in `dtype` (divided in that dtype, as the torch oracle does in its own).
fn image(fx: &HashMap<String, Tensor>, key: &str, dtype: DType) -> Tensor {
    (get(fx, key).to_dtype(dtype).unwrap() / 255.0).unwrap()
}

fn load(net: Net, dtype: DType) -> Lpips {
    let dir = default_weights_dir();
    Lpips::load(net, &dir, dtype, &Device::Cpu).unwrap_or_else(|e| panic!("{e:#}"))
}

struct Errors {
    /// max over pairs of |d - d_torch| / d_torch
    value: f64,
    /// max |g - g_torch| / max |g_torch| (per batch, max over batches)
    grad: f64,
}

fn measure(net: Net, dtype: DType) -> Errors {
    let fx = fixture();
    let model = load(net, dtype);
    let mut errs = Errors { value: 0.0, grad: 0.0 };
    for b in BATCHES {
        let t = Instant::now();
        let x0 = Var::from_tensor(&image(&fx, &format!("{b}.img0"), dtype)).unwrap();
        let x1 = image(&fx, &format!("{b}.img1"), dtype);
        let d = model.forward(x0.as_tensor(), &x1).unwrap();
        let grads = d.sum_all().unwrap().backward().unwrap();
        let g = values(grads.get(x0.as_tensor()).expect("no gradient reached the image"));
        let d = values(&d);
        let d_ref = values(&get(&fx, &format!("{}.{b}.dist", net.name())));
        let g_ref = values(&get(&fx, &format!("{}.{b}.grad", net.name())));
        assert_eq!(d.len(), d_ref.len());
        assert_eq!(g.len(), g_ref.len());
        let ev = d.iter().zip(&d_ref).fold(0f64, |a, (u, v)| a.max((u - v).abs() / v.abs()));
        let gmax = g_ref.iter().fold(0f64, |a, v| a.max(v.abs()));
        let eg = g.iter().zip(&g_ref).fold(0f64, |a, (u, v)| a.max((u - v).abs())) / gmax;
        println!(
            "{:?} {dtype:?} {b}: dist {d:?} (torch {d_ref:?}) value rel err {ev:.2e}, grad err {eg:.2e} (|g|max {gmax:.2e}), {:.2}s",
            net,
            t.elapsed().as_secs_f64()
        );
        errs.value = errs.value.max(ev);
        errs.grad = errs.grad.max(eg);
    }
    errs
}

/// Tolerances: values relative; gradients as max abs error over max |grad| of the batch. f64 agrees to rounding;
/// f32 is bounded by f32 accumulation (torch's own f32 run is 1e-8..3e-7 off in value, ~2e-6 in gradient).
const F64_VALUE_TOL: f64 = 1e-12;
const F64_GRAD_TOL: f64 = 1e-10;
const F32_VALUE_TOL: f64 = 1e-5;
const F32_GRAD_TOL: f64 = 2e-5;

fn parity(net: Net) {
    let e64 = measure(net, DType::F64);
    assert!(e64.value <= F64_VALUE_TOL, "{net:?} f64: value rel err {:e} > {F64_VALUE_TOL:e}", e64.value);
    assert!(e64.grad <= F64_GRAD_TOL, "{net:?} f64: grad err {:e} > {F64_GRAD_TOL:e}", e64.grad);
    let e32 = measure(net, DType::F32);
    assert!(e32.value <= F32_VALUE_TOL, "{net:?} f32: value rel err {:e} > {F32_VALUE_TOL:e}", e32.value);
    assert!(e32.grad <= F32_GRAD_TOL, "{net:?} f32: grad err {:e} > {F32_GRAD_TOL:e}", e32.grad);
}

#[test]
fn alex_matches_the_lpips_package() {
    parity(Net::Alex);
}

#[test]
fn vgg_matches_the_lpips_package() {
    parity(Net::Vgg);
}

/// Identical images are at distance 0, with a zero gradient; the per-layer terms add up to the distance.
#[test]
fn identical_images_and_layer_sum() {
    let fx = fixture();
    let model = load(Net::Alex, DType::F32);
    let a = image(&fx, "rect.img0", DType::F32);
    let b = image(&fx, "rect.img1", DType::F32);
    let v = Var::from_tensor(&a).unwrap();
    let d = model.forward(v.as_tensor(), &a).unwrap();
    assert_eq!(values(&d), vec![0.0]);
    let g = d.sum_all().unwrap().backward().unwrap();
    assert!(values(g.get(v.as_tensor()).unwrap()).iter().all(|x| *x == 0.0));
    let layers = model.forward_layers(&a, &b).unwrap();
    let sum: f64 = layers.iter().map(|l| values(l)[0]).sum();
    let total = values(&model.forward(&a, &b).unwrap())[0];
    assert!((sum - total).abs() < 1e-6 * total, "{sum} vs {total}");
    assert!(layers.iter().all(|l| values(l)[0] > 0.0));
}

/// CPU seconds (user + system) of this process so far, from /proc/self/stat (wall time is unreliable on a shared box).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// Timing of one LPIPS loss evaluation + backward (f32, VGG and AlexNet, 2 x 256x256), wall and CPU seconds:
/// `cargo test --release --test lpips timing -- --ignored --nocapture`.
#[test]
#[ignore]
fn timing_256() {
    for net in Net::ALL {
        let model = load(net, DType::F32);
        let a = Tensor::rand(0f32, 1.0, (2, 3, 256, 256), &Device::Cpu).unwrap();
        let b = Tensor::rand(0f32, 1.0, (2, 3, 256, 256), &Device::Cpu).unwrap();
        for _ in 0..2 {
            let clock = |f: &mut dyn FnMut()| {
                let (t, c) = (Instant::now(), cpu_seconds());
                f();
                format!("{:.2}s wall / {:.2}s cpu", t.elapsed().as_secs_f64(), cpu_seconds() - c)
            };
            let untracked = clock(&mut || {
                model.forward(&a, &b).unwrap();
            });
            let v = Var::from_tensor(&a).unwrap();
            let mut d = None;
            let tracked = clock(&mut || d = Some(model.forward(v.as_tensor(), &b).unwrap()));
            let bwd = clock(&mut || {
                let g = d.take().unwrap().sum_all().unwrap().backward().unwrap();
                assert!(g.get(v.as_tensor()).is_some());
            });
            println!("{net:?} 2x256x256 f32: forward untracked {untracked}; tracked {tracked}; backward {bwd}");
        }
    }
}
