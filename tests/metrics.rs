//! Evaluation metrics (src/eval) against the oracles recorded by scripts/make_metric_fixtures.py in
//! fixtures/metrics: scikit-image 0.22 PSNR / SSIM and lpips==0.1.4 on real image crops, numpy ports of the DA3,
//! vggt, YoNoSplat / NoPoSplat pose protocols on perturbed camera paths; plus the `nodrift3r metrics` command.
//!
//! The LPIPS checks need the real weights (scripts/fetch_lpips_weights.sh into the default folder, as .ci/run
//! does); without them they fail, naming the missing file and the script.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use nodrift3r::eval::image_metrics::{self, ImageEvaluator, LpipsMetric, RgbImageF64, SsimOptions};
use nodrift3r::eval::pose_metrics::{self, PairConvention, PairError};
use nodrift3r::export::cameras::{CameraFile, CameraRecord};
use nodrift3r::lpips::{default_weights_dir, Net};
use serde_json::Value;

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/metrics").join(rel)
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nodrift3r-metrics-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn oracle_images() -> serde_json::Map<String, Value> {
    let text = std::fs::read_to_string(fixture("image_metrics.json")).unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    v["cases"].as_object().unwrap().clone()
}

fn case_images(name: &str, case: &Value) -> (RgbImageF64, RgbImageF64) {
    let folder = case["folder"].as_str().unwrap();
    let gt = RgbImageF64::load(&fixture(&format!("{folder}/gt/{name}.png"))).unwrap();
    let pred = RgbImageF64::load(&fixture(&format!("{folder}/pred/{name}.png"))).unwrap();
    assert_eq!((gt.height, gt.width), (case["height"].as_u64().unwrap() as usize, case["width"].as_u64().unwrap() as usize));
    (gt, pred)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

// ---------------------------------------------------------------------------------------------------------------
// image metrics

#[test]
fn psnr_and_ssim_match_scikit_image() {
    let cases = oracle_images();
    assert_eq!(cases.len(), 7);
    let (mut dp, mut ds) = (0.0f64, 0.0f64);
    for (name, c) in &cases {
        let (gt, pred) = case_images(name, c);
        let p = image_metrics::psnr(&gt, &pred).unwrap();
        let s = image_metrics::ssim(&gt, &pred).unwrap();
        let (ep, es) = ((p - f(&c["psnr"])).abs(), (s - f(&c["ssim"])).abs());
        println!("{name}: psnr {p:.12} (|d| {ep:.1e}), ssim {s:.12} (|d| {es:.1e})");
        assert!(ep <= 1e-10, "{name}: PSNR {p} vs skimage {}", c["psnr"]);
        assert!(es <= 1e-10, "{name}: SSIM {s} vs skimage {}", c["ssim"]);
        dp = dp.max(ep);
        ds = ds.max(es);
    }
    println!("max |PSNR - skimage| {dp:.2e} dB, max |SSIM - skimage| {ds:.2e}");
}

fn load_lpips(net: Net, dtype: DType) -> LpipsMetric {
    LpipsMetric::load(net, &default_weights_dir(), dtype).unwrap_or_else(|e| panic!("{e:#}"))
}

#[test]
fn lpips_matches_the_package() {
    let cases = oracle_images();
    for net in [Net::Vgg, Net::Alex] {
        let m64 = load_lpips(net, DType::F64);
        let m32 = load_lpips(net, DType::F32);
        let (mut e64, mut e32) = (0.0f64, 0.0f64);
        for (name, c) in cases.iter().filter(|(_, c)| c["folder"] == "images") {
            let (gt, pred) = case_images(name, c);
            let want = f(&c[format!("lpips_{}", net.name())]);
            let d64 = m64.distance(&gt, &pred).unwrap();
            let d32 = m32.distance(&gt, &pred).unwrap();
            println!("{} {name}: f64 {d64:.12} f32 {d32:.9} oracle {want:.12}", net.name());
            assert!((d64 - want).abs() <= 1e-10 * want.max(1e-3), "{} {name}: f64 {d64} vs {want}", net.name());
            assert!((d32 - want).abs() <= 1e-5, "{} {name}: f32 {d32} vs {want}", net.name());
            e64 = e64.max((d64 - want).abs() / want);
            e32 = e32.max((d32 - want).abs());
        }
        println!("{}: max rel err f64 {e64:.2e}, max abs err f32 {e32:.2e}", net.name());
    }
}

#[test]
fn identical_images_and_bad_inputs() {
    let cases = oracle_images();
    let (gt, _) = case_images("odd_75x113", &cases["odd_75x113"]);
    assert_eq!(image_metrics::psnr(&gt, &gt).unwrap(), f64::INFINITY);
    assert!((image_metrics::ssim(&gt, &gt).unwrap() - 1.0).abs() < 1e-12);
    let vgg = load_lpips(Net::Vgg, DType::F32);
    assert_eq!(vgg.distance(&gt, &gt).unwrap(), 0.0);

    // sizes
    let (small, _) = case_images("min_11x11", &cases["min_11x11"]);
    let e = image_metrics::ssim(&gt, &small).unwrap_err().to_string();
    assert!(e.contains("113x75") && e.contains("11x11"), "{e}");
    let e = image_metrics::psnr(&gt, &small).unwrap_err().to_string();
    assert!(e.contains("differ in size"), "{e}");
    let tiny = RgbImageF64::new(12, 10, vec![0.5; 360]).unwrap();
    let e = image_metrics::ssim(&tiny, &tiny).unwrap_err().to_string();
    assert!(e.contains("at least 11x11") && e.contains("12x10"), "{e}");
    let e = load_lpips(Net::Alex, DType::F32).distance(&small, &small).unwrap_err().to_string();
    assert!(e.contains("alex") && e.contains("31x31"), "{e}");
    assert!(RgbImageF64::new(2, 2, vec![0.0; 11]).is_err());

    // a smaller window where the images allow it (skimage accepts any odd win_size <= the sides)
    let o = SsimOptions { win_size: 7, ..Default::default() };
    assert!(image_metrics::ssim_with(&small, &small, &o).unwrap() > 0.999_999);
}

#[test]
fn image_conversions() {
    let img = image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 90, 7]));
    let a = RgbImageF64::from_rgb8(&img);
    assert_eq!(a.data[(2 * 5 + 4) * 3], 160.0 / 255.0);
    let t = a.to_tensor(DType::F32).unwrap();
    assert_eq!(t.dims(), &[1, 3, 3, 5]);
    let b = RgbImageF64::from_tensor(&t).unwrap();
    assert!(a.data.iter().zip(&b.data).all(|(x, y)| (x - y).abs() < 1e-7));
    let chw: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(RgbImageF64::from_chw(&chw, 3, 5).unwrap(), b);
    let e = RgbImageF64::from_tensor(&Tensor::zeros((2, 3, 4), DType::F32, &Device::Cpu).unwrap()).unwrap_err();
    assert!(e.to_string().contains("3 channels"), "{e}");
}

fn c_only_psnr() -> image_metrics::ImageMetrics {
    image_metrics::ImageMetrics { psnr: 12.0, ssim: None, lpips_vgg: None, lpips_alex: None }
}

#[test]
fn evaluator_and_means() {
    let cases = oracle_images();
    let (gt, pred) = case_images("noisy_64x64", &cases["noisy_64x64"]);
    let m = ImageEvaluator::without_lpips().evaluate(&gt, &pred).unwrap();
    assert!(m.lpips_vgg.is_none() && m.lpips_alex.is_none());
    assert!((m.ssim.unwrap() - f(&cases["noisy_64x64"]["ssim"])).abs() < 1e-10);
    let a = image_metrics::ImageMetrics { psnr: 20.0, ssim: Some(0.5), lpips_vgg: Some(0.2), lpips_alex: None };
    let b = image_metrics::ImageMetrics { psnr: 30.0, ssim: Some(0.7), lpips_vgg: Some(0.4), lpips_alex: Some(0.1) };
    let c = image_metrics::ImageMetrics { psnr: 40.0, ssim: None, lpips_vgg: None, lpips_alex: None };
    let mean = image_metrics::mean_metrics(&[a, b, c]).unwrap();
    // each mean is over the images that have the metric, and says how many those are
    assert_eq!((mean.psnr, mean.lpips_alex), (30.0, Some(0.1)));
    assert!((mean.ssim.unwrap() - 0.6).abs() < 1e-15 && (mean.lpips_vgg.unwrap() - 0.3).abs() < 1e-15);
    assert_eq!(mean.counts, image_metrics::MetricCounts { psnr: 3, ssim: 2, lpips_vgg: 2, lpips_alex: 1 });
    assert_eq!(image_metrics::mean_metrics(&[c_only_psnr()]).unwrap().ssim, None);
    assert!(image_metrics::mean_metrics(&[]).is_none());
}

// ---------------------------------------------------------------------------------------------------------------
// pose metrics

struct PoseCase {
    name: String,
    t: HashMap<String, Tensor>,
}

impl PoseCase {
    fn vec(&self, key: &str) -> Vec<f64> {
        let k = format!("{}.{key}", self.name);
        let t = self.t.get(&k).unwrap_or_else(|| panic!("fixture has no `{k}`"));
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn mats(&self, key: &str) -> Vec<Matrix4<f64>> {
        let v = self.vec(key);
        v.chunks(16).map(|c| Matrix4::from_row_slice(c)).collect()
    }
}

fn pose_cases() -> Vec<PoseCase> {
    let path = fixture("poses.safetensors");
    let t: HashMap<String, Tensor> = candle_core::safetensors::load(&path, &Device::Cpu).unwrap().into_iter().collect();
    let mut names: Vec<String> = t.keys().filter_map(|k| k.strip_suffix(".gt").map(str::to_string)).collect();
    names.sort();
    assert_eq!(names.len(), 5, "{names:?}");
    names.into_iter().map(|name| PoseCase { name, t: t.clone() }).collect()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| if x == y { 0.0 } else { (x - y).abs() }).fold(0.0, f64::max)
}

#[test]
fn pose_metrics_match_the_reference_formulas() {
    const TOL: f64 = 1e-9;
    let mut worst: HashMap<&str, f64> = HashMap::new();
    let mut note = |what: &'static str, d: f64, case: &str| {
        assert!(d <= TOL, "{case}: {what} differs by {d:e}");
        let w = worst.entry(what).or_insert(0.0);
        *w = w.max(d);
    };
    for c in pose_cases() {
        let (pred, gt) = (c.mats("pred"), c.mats("gt"));
        let n = gt.len();
        for (conv, tag) in [(PairConvention::Da3, "da3"), (PairConvention::VggtCo3d, "vggt")] {
            let pairs = pose_metrics::all_pairs_errors_with(&pred, &gt, conv).unwrap();
            assert_eq!(pairs.len(), n * (n - 1) / 2);
            assert_eq!((pairs[0].i, pairs[0].j, pairs.last().unwrap().i), (0, 1, n - 2));
            let rot: Vec<f64> = pairs.iter().map(|p| p.rot_deg).collect();
            let trans: Vec<f64> = pairs.iter().map(|p| p.trans_deg).collect();
            note("pair rotation error (deg)", max_diff(&rot, &c.vec(&format!("{tag}.rot"))), &c.name);
            note("pair translation error (deg)", max_diff(&trans, &c.vec(&format!("{tag}.trans"))), &c.name);
            let max: Vec<f64> = pairs.iter().map(PairError::max_deg).collect();
            let auc: Vec<f64> = [3, 5, 10, 20, 30].iter().map(|&t| pose_metrics::histogram_auc(&max, t)).collect();
            note("histogram AUC", max_diff(&auc, &c.vec(&format!("{tag}.auc"))), &c.name);
        }
        let auc = pose_metrics::all_pairs_auc(&pred, &gt, &pose_metrics::ALL_PAIRS_THRESHOLDS).unwrap();
        note("histogram AUC", max_diff(&auc, &c.vec("da3.auc")), &c.name);

        let m = pose_metrics::pose_metrics(&pred, &gt).unwrap();
        let (rra, rta, rpa): (Vec<f64>, Vec<f64>, Vec<f64>) =
            (m.accuracy.iter().map(|a| a.1).collect(), m.accuracy.iter().map(|a| a.2).collect(), m.accuracy.iter().map(|a| a.3).collect());
        note("RRA/RTA/RPA", max_diff(&rra, &c.vec("rra")), &c.name);
        note("RRA/RTA/RPA", max_diff(&rta, &c.vec("rta")), &c.name);
        note("RRA/RTA/RPA", max_diff(&rpa, &c.vec("rpa")), &c.name);

        let fv = &m.first_view;
        assert_eq!(fv.errors.len(), n - 1);
        let rot: Vec<f64> = fv.errors.iter().map(|e| e.rot_deg).collect();
        let trans: Vec<f64> = fv.errors.iter().map(|e| e.trans_deg).collect();
        note("first-view rotation error (deg)", max_diff(&rot, &c.vec("fv.rot")), &c.name);
        note("first-view translation error (deg)", max_diff(&trans, &c.vec("fv.trans")), &c.name);
        note("first-view means (deg)", max_diff(&[fv.mean_error_deg, fv.mean_rot_deg, fv.mean_trans_deg], &c.vec("fv.mean")), &c.name);
        note("trapezoid AUC", max_diff(&fv.auc, &c.vec("fv.auc")), &c.name);

        let want = c.vec("ate");
        match &m.ate {
            Some(a) => {
                note("ATE", (a.rmse - want[0]).abs(), &c.name);
                note("ATE Sim(3) scale", (a.sim3.scale - want[1]).abs(), &c.name);
            }
            None => assert!(want[0].is_nan(), "{}: ATE undefined here but {} in the fixture", c.name, want[0]),
        }
        println!(
            "{}: {} cams, AUC {:?}, first view mean {:.4} AUC {:?}, ATE {:?}",
            c.name,
            n,
            auc.iter().map(|v| (v * 1e4).round() / 1e4).collect::<Vec<_>>(),
            fv.mean_error_deg,
            fv.auc.iter().map(|v| (v * 1e4).round() / 1e4).collect::<Vec<_>>(),
            m.ate.as_ref().map(|a| a.rmse)
        );
    }
    let mut w: Vec<_> = worst.into_iter().collect();
    w.sort_by(|a, b| a.0.cmp(b.0));
    for (what, d) in w {
        println!("max |rust - numpy| {what}: {d:.2e}");
    }
}

fn w2c_in_frame(w2c: &Matrix4<f64>, q: &Matrix3<f64>, u: &Vector3<f64>, s: f64) -> Matrix4<f64> {
    // the same camera in the world X' = s Q X + u
    let r_c2w = w2c.fixed_view::<3, 3>(0, 0).transpose();
    let centre = pose_metrics::camera_centre(w2c);
    let r = (q * r_c2w).transpose();
    let c = q * centre * s + u;
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(r * c)));
    out
}

#[test]
fn relative_metrics_ignore_the_prediction_frame() {
    let c = pose_cases().into_iter().find(|c| c.name == "walk_outlier").unwrap();
    let (pred, gt) = (c.mats("pred"), c.mats("gt"));
    let q = *Rotation3::from_euler_angles(0.3, -1.1, 2.0).matrix();
    let moved: Vec<Matrix4<f64>> = pred.iter().map(|m| w2c_in_frame(m, &q, &Vector3::new(5.0, -2.0, 0.5), 0.013)).collect();
    let a = pose_metrics::pose_metrics(&pred, &gt).unwrap();
    let b = pose_metrics::pose_metrics(&moved, &gt).unwrap();
    for (x, y) in a.pairs.iter().zip(&b.pairs) {
        assert!((x.rot_deg - y.rot_deg).abs() < 1e-8 && (x.trans_deg - y.trans_deg).abs() < 1e-8, "{x:?} vs {y:?}");
    }
    for (x, y) in a.first_view.errors.iter().zip(&b.first_view.errors) {
        assert!((x.rot_deg - y.rot_deg).abs() < 1e-8 && (x.trans_deg - y.trans_deg).abs() < 1e-8, "{x:?} vs {y:?}");
    }
    assert_eq!(a.all_pairs_auc, b.all_pairs_auc);
    assert_eq!(a.accuracy, b.accuracy);
    let (ea, eb) = (a.ate.unwrap(), b.ate.unwrap());
    assert!((ea.rmse - eb.rmse).abs() < 1e-10, "{} vs {}", ea.rmse, eb.rmse);
    assert!((eb.sim3.scale * 0.013 - ea.sim3.scale).abs() < 1e-9);
    // a perfect prediction in another frame: AUC 1, ATE 0
    let exact: Vec<Matrix4<f64>> = gt.iter().map(|m| w2c_in_frame(m, &q, &Vector3::new(1.0, 2.0, 3.0), 7.0)).collect();
    let e = pose_metrics::pose_metrics(&exact, &gt).unwrap();
    assert!(e.all_pairs_auc.iter().all(|&(_, v)| (v - 1.0).abs() < 1e-12), "{:?}", e.all_pairs_auc);
    // arccos((tr - 1) / 2) turns rounding-level differences into ~1e-6 degrees, which the trapezoid AUC sees
    assert!(e.first_view.auc.iter().all(|&v| (v - 1.0).abs() < 1e-6), "{:?}", e.first_view.auc);
    assert!(e.ate.unwrap().rmse < 1e-12);
}

#[test]
fn auc_rules_by_hand() {
    // np.histogram(bins=[0,1,2,3]): 0.5 | 1.0 | 2.5, 3.0 (last bin closed); 4.0 is dropped but counted in N
    let auc = pose_metrics::histogram_auc(&[0.5, 1.0, 2.5, 3.0, 4.0], 3);
    assert!((auc - (0.2 + 0.4 + 0.8) / 3.0).abs() < 1e-15, "{auc}");
    assert_eq!(pose_metrics::histogram_auc(&[], 30), 0.0);
    assert_eq!(pose_metrics::histogram_auc(&[1e6], 30), 0.0);
    // recall 0, 1/3, 2/3 at errors 0, 1, 2; flat 2/3 up to 5
    let auc = pose_metrics::trapezoid_auc(&[30.0, 1.0, 2.0], &[5.0, 1.5, 1.0]);
    assert!((auc[0] - (1.0 / 6.0 + 0.5 + 2.0) / 5.0).abs() < 1e-15, "{auc:?}");
    assert!((auc[1] - (1.0 / 6.0 + 1.0 / 6.0) / 1.5).abs() < 1e-15, "{auc:?}");
    // np.searchsorted(side='left'): an error equal to the threshold is not below it
    assert_eq!(auc[2], 0.0, "{auc:?}");
    assert_eq!(pose_metrics::trapezoid_auc(&[], &[5.0]), vec![0.0]);
    assert_eq!(pose_metrics::fraction_below(&[1.0, 5.0, 6.0], 5.0), 1.0 / 3.0);
    assert_eq!(pose_metrics::fraction_at_most(&[1.0, 5.0, 6.0], 5.0), 2.0 / 3.0);
}

#[test]
fn degenerate_pose_inputs() {
    let c = pose_cases().into_iter().find(|c| c.name == "two_views").unwrap();
    let (pred, gt) = (c.mats("pred"), c.mats("gt"));
    let m = pose_metrics::pose_metrics(&pred, &gt).unwrap();
    assert!(m.ate.is_none() && m.ate_note.as_deref().unwrap().contains("Degenerate"), "{:?}", m.ate_note);
    assert_eq!(m.to_json()["ate"], Value::Null);
    let e = pose_metrics::pose_metrics(&pred[..1], &gt[..1]).unwrap_err().to_string();
    assert!(e.contains("at least 2 cameras"), "{e}");
    let e = pose_metrics::pose_metrics(&pred, &gt[..1]).unwrap_err().to_string();
    assert!(e.contains("2 predicted vs 1 true"), "{e}");
    let mut bad = pred.clone();
    bad[1][(0, 3)] = f64::NAN;
    assert!(pose_metrics::pose_metrics(&bad, &gt).unwrap_err().to_string().contains("non-finite"));
    // a camera at view 0's centre has no direction: 90 degrees (the reference would give NaN)
    let mut same = gt.clone();
    same[1] = gt[0];
    let fv = pose_metrics::first_view_errors(&same, &gt).unwrap();
    assert_eq!(fv[0].trans_deg, 90.0);
}

// ---------------------------------------------------------------------------------------------------------------
// the command

fn nodrift3r(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_nodrift3r")).args(args).output().expect("cannot run nodrift3r")
}

fn ok(out: &std::process::Output) -> String {
    assert!(out.status.success(), "failed: {}\n{}", String::from_utf8_lossy(&out.stderr), String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails(out: &std::process::Output) -> String {
    assert!(!out.status.success(), "expected a failure, got: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn cli_image_metrics() {
    // make sure the weights are there, with the loader's message otherwise
    let _ = load_lpips(Net::Vgg, DType::F32);
    let dir = temp_dir("images");
    let json = dir.join("sub/m.json");
    let stdout = ok(&nodrift3r(&[
        "metrics",
        "--pred",
        s(&fixture("images/pred")),
        "--gt",
        s(&fixture("images/gt")),
        "-o",
        s(&json),
    ]));
    assert!(stdout.contains("LPIPS-VGG") && stdout.contains("mean (5)"), "{stdout}");
    let v = read_json(&json);
    let cases = oracle_images();
    let rows = v["images"].as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["blur_81x57", "noisy_64x64", "odd_75x113", "rect_96x128", "tall_120x33"]);
    let mut sums = [0.0; 4];
    for r in rows {
        let c = &cases[r["name"].as_str().unwrap()];
        assert!((f(&r["psnr"]) - f(&c["psnr"])).abs() < 1e-10);
        assert!((f(&r["ssim"]) - f(&c["ssim"])).abs() < 1e-10);
        assert!((f(&r["lpips_vgg"]) - f(&c["lpips_vgg"])).abs() < 1e-5);
        assert!((f(&r["lpips_alex"]) - f(&c["lpips_alex"])).abs() < 1e-5);
        for (k, key) in ["psnr", "ssim", "lpips_vgg", "lpips_alex"].iter().enumerate() {
            sums[k] += f(&r[*key]) / 5.0;
        }
    }
    for (k, key) in ["psnr", "ssim", "lpips_vgg", "lpips_alex"].iter().enumerate() {
        assert!((f(&v["mean"][*key]) - sums[k]).abs() < 1e-12, "mean {key}");
    }
    assert_eq!(v["mean"]["count"], 5);
    assert!(v.get("all_pairs").is_none());

    // tiny images: SSIM / PSNR only
    let json = dir.join("small.json");
    ok(&nodrift3r(&["metrics", "--pred", s(&fixture("small/pred")), "--gt", s(&fixture("small/gt")), "--no-lpips", "-o", s(&json)]));
    let v = read_json(&json);
    for r in v["images"].as_array().unwrap() {
        let c = &cases[r["name"].as_str().unwrap()];
        assert!((f(&r["ssim"]) - f(&c["ssim"])).abs() < 1e-10);
        assert_eq!((&r["lpips_vgg"], &r["lpips_alex"]), (&Value::Null, &Value::Null));
    }
    // ... and with LPIPS, an image too small for a metric gets null for it, with a warning naming image and
    // metric; every other image and metric is still measured, and each mean says how many images it covers
    let small = temp_dir("too-small");
    copy_dir(&fixture("small/pred"), &small.join("pred"));
    copy_dir(&fixture("small/gt"), &small.join("gt"));
    copy_dir(&fixture("images/pred"), &small.join("pred"));
    copy_dir(&fixture("images/gt"), &small.join("gt"));
    let tiny = |v: u8| image::RgbImage::from_fn(9, 14, |x, y| image::Rgb([v, (x * 20) as u8, (y * 15) as u8]));
    tiny(10).save(small.join("pred/tiny_9x14.png")).unwrap();
    tiny(30).save(small.join("gt/tiny_9x14.png")).unwrap();
    let json = small.join("m.json");
    let out = nodrift3r(&["metrics", "--pred", s(&small.join("pred")), "--gt", s(&small.join("gt")), "-o", s(&json)]);
    let stdout = ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    for (image, metric, side) in [("min_11x11", "lpips_vgg", 16), ("min_11x11", "lpips_alex", 31), ("thin_11x19", "lpips_alex", 31), ("tiny_9x14", "ssim", 11), ("tiny_9x14", "lpips_vgg", 16), ("tiny_9x14", "lpips_alex", 31)] {
        let warning = format!("pred/{image}.png is ");
        assert!(
            stderr.lines().any(|l| l.starts_with("warning:") && l.contains(&warning) && l.contains(&format!("too small for {metric} (it needs at least {side}x{side}"))),
            "no warning for {image} / {metric}: {stderr}"
        );
    }
    assert!(stdout.contains("SSIM over 7 of 8") && stdout.contains("LPIPS-VGG over 5 of 8"), "{stdout}");
    let v = read_json(&json);
    let rows: HashMap<&str, &Value> = v["images"].as_array().unwrap().iter().map(|r| (r["name"].as_str().unwrap(), r)).collect();
    assert_eq!(rows.len(), 8);
    assert_eq!((&rows["tiny_9x14"]["ssim"], &rows["tiny_9x14"]["lpips_vgg"], &rows["tiny_9x14"]["lpips_alex"]), (&Value::Null, &Value::Null, &Value::Null));
    let expected_tiny_psnr = 10.0 * (255.0f64 * 255.0 / (20.0 * 20.0 / 3.0)).log10();
    assert!((f(&rows["tiny_9x14"]["psnr"]) - expected_tiny_psnr).abs() < 1e-9, "{}", rows["tiny_9x14"]["psnr"]);
    assert!((f(&rows["min_11x11"]["ssim"]) - f(&cases["min_11x11"]["ssim"])).abs() < 1e-10);
    assert_eq!((&rows["min_11x11"]["lpips_vgg"], &rows["min_11x11"]["lpips_alex"]), (&Value::Null, &Value::Null));
    let mut vgg_sum = 0.0;
    for name in ["blur_81x57", "noisy_64x64", "odd_75x113", "rect_96x128", "tall_120x33"] {
        assert!((f(&rows[name]["lpips_vgg"]) - f(&cases[name]["lpips_vgg"])).abs() < 1e-5, "{name}");
        assert!((f(&rows[name]["ssim"]) - f(&cases[name]["ssim"])).abs() < 1e-10, "{name}");
        vgg_sum += f(&rows[name]["lpips_vgg"]);
    }
    assert!((f(&v["mean"]["lpips_vgg"]) - vgg_sum / 5.0).abs() < 1e-12);
    assert_eq!(v["mean"]["count"], 8);
    assert_eq!(v["mean"]["counts"], serde_json::json!({"psnr": 8, "ssim": 7, "lpips_vgg": 5, "lpips_alex": 5}));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
    }
}

#[test]
fn cli_image_errors() {
    let dir = temp_dir("image-errors");
    let (pred, gt) = (dir.join("pred"), dir.join("gt"));
    copy_dir(&fixture("small/pred"), &pred);
    copy_dir(&fixture("small/gt"), &gt);
    // a JPEG partner matches by name; identical images give PSNR inf -> null
    let img = image::open(gt.join("thin_11x19.png")).unwrap().to_rgb8();
    std::fs::remove_file(gt.join("thin_11x19.png")).unwrap();
    img.save(gt.join("thin_11x19.bmp")).unwrap();
    img.save(pred.join("thin_11x19.png")).unwrap();
    let json = dir.join("m.json");
    let stdout = ok(&nodrift3r(&["metrics", "--pred", s(&pred), "--gt", s(&gt), "--no-lpips", "-o", s(&json)]));
    assert!(stdout.contains("inf"), "{stdout}");
    let v = read_json(&json);
    assert_eq!(v["images"][1]["psnr"], Value::Null);
    assert_eq!(v["mean"]["psnr"], Value::Null);

    // missing partners on both sides, named
    std::fs::copy(pred.join("min_11x11.png"), pred.join("extra_view.png")).unwrap();
    std::fs::copy(gt.join("min_11x11.png"), gt.join("lonely.png")).unwrap();
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&pred), "--gt", s(&gt), "--no-lpips"]));
    assert!(err.contains("extra_view.png") && err.contains("lonely.png") && err.contains("do not match"), "{err}");
    std::fs::remove_file(pred.join("extra_view.png")).unwrap();
    std::fs::remove_file(gt.join("lonely.png")).unwrap();

    // a size mismatch names both files
    image::RgbImage::new(12, 11).save(pred.join("min_11x11.png")).unwrap();
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&pred), "--gt", s(&gt), "--no-lpips"]));
    assert!(err.contains("pred/min_11x11.png is 12x11") && err.contains("gt/min_11x11.png is 11x11"), "{err}");

    // two files with one name
    img.save(pred.join("thin_11x19.jpg")).unwrap();
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&pred), "--gt", s(&gt), "--no-lpips"]));
    assert!(err.contains("thin_11x19.jpg") && err.contains("same name"), "{err}");

    // usage errors
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&pred)]));
    assert!(err.contains("--pred and --gt go together"), "{err}");
    let err = fails(&nodrift3r(&["metrics"]));
    assert!(err.contains("nothing to measure"), "{err}");
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&dir.join("nope")), "--gt", s(&gt), "--no-lpips"]));
    assert!(err.contains("nope"), "{err}");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&empty), "--gt", s(&gt), "--no-lpips"]));
    assert!(err.contains("holds no images"), "{err}");
    let err = fails(&nodrift3r(&["metrics", "--pred", s(&pred), "--gt", s(&gt), "--no-lpips", "-o", s(&dir)]));
    assert!(err.contains("is a directory"), "{err}");
}

fn write_cameras(path: &Path, names: &[String], w2c: &[Matrix4<f64>], order: &[usize]) {
    let cameras = order
        .iter()
        .map(|&k| CameraRecord {
            name: names[k].clone(),
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 32.0,
            cy: 24.0,
            w2c: std::array::from_fn(|r| std::array::from_fn(|c| w2c[k][(r, c)])),
        })
        .collect();
    std::fs::write(path, serde_json::to_string(&CameraFile { cameras }).unwrap()).unwrap();
}

#[test]
fn cli_pose_metrics() {
    let c = pose_cases().into_iter().find(|c| c.name == "walk_outlier").unwrap();
    let (pred, gt) = (c.mats("pred"), c.mats("gt"));
    let n = gt.len();
    let names: Vec<String> = (0..n).map(|i| format!("frame_{i:03}")).collect();
    let dir = temp_dir("poses");
    let (pj, gj) = (dir.join("pred.json"), dir.join("gt.json"));
    // the prediction lists its cameras in another order: matched by name, ordered by the truth
    let shuffled: Vec<usize> = (0..n).rev().collect();
    write_cameras(&pj, &names, &pred, &shuffled);
    write_cameras(&gj, &names, &gt, &(0..n).collect::<Vec<_>>());
    let json = dir.join("poses.json");
    let stdout = ok(&nodrift3r(&["metrics", "--pred-cameras", s(&pj), "--gt-cameras", s(&gj), "-o", s(&json)]));
    assert!(stdout.contains("all pairs (66 pairs") && stdout.contains("ATE"), "{stdout}");
    let v = read_json(&json);
    assert!(v.get("images").is_none());
    assert_eq!(v["cameras"], 12);
    assert_eq!(v["all_pairs"]["pairs"], 66);
    let close = |a: &Value, b: f64| assert!((f(a) - b).abs() < 1e-9, "{a} vs {b}");
    for (k, t) in [3, 5, 10, 20, 30].iter().enumerate() {
        close(&v["all_pairs"][format!("auc@{t}")], c.vec("da3.auc")[k]);
    }
    let fv = c.vec("fv.mean");
    close(&v["first_view"]["mean_error_deg"], fv[0]);
    close(&v["first_view"]["mean_rot_deg"], fv[1]);
    close(&v["first_view"]["mean_trans_deg"], fv[2]);
    for (k, t) in [5, 10, 20].iter().enumerate() {
        close(&v["first_view"][format!("auc@{t}")], c.vec("fv.auc")[k]);
    }
    for (k, t) in [5, 15, 30].iter().enumerate() {
        close(&v[format!("rra@{t}")], c.vec("rra")[k]);
        close(&v[format!("rta@{t}")], c.vec("rta")[k]);
        close(&v[format!("rpa@{t}")], c.vec("rpa")[k]);
    }
    close(&v["ate"], c.vec("ate")[0]);
    close(&v["ate_scale"], c.vec("ate")[1]);

    // both modes at once
    let both = dir.join("both.json");
    ok(&nodrift3r(&[
        "metrics",
        "--pred-cameras",
        s(&pj),
        "--gt-cameras",
        s(&gj),
        "--pred",
        s(&fixture("small/pred")),
        "--gt",
        s(&fixture("small/gt")),
        "--no-lpips",
        "-o",
        s(&both),
    ]));
    let b = read_json(&both);
    assert_eq!(b["all_pairs"], v["all_pairs"]);
    assert_eq!(b["images"].as_array().unwrap().len(), 2);

    // name mismatches are named
    let mut other = names.clone();
    other[3] = "frame_x".into();
    write_cameras(&pj, &other, &pred, &shuffled);
    let err = fails(&nodrift3r(&["metrics", "--pred-cameras", s(&pj), "--gt-cameras", s(&gj)]));
    assert!(err.contains("`frame_x`") && err.contains("`frame_003`") && err.contains("do not match"), "{err}");
    let err = fails(&nodrift3r(&["metrics", "--gt-cameras", s(&gj)]));
    assert!(err.contains("go together"), "{err}");
    std::fs::write(&pj, "{\"cameras\": 3}").unwrap();
    let err = fails(&nodrift3r(&["metrics", "--pred-cameras", s(&pj), "--gt-cameras", s(&gj)]));
    assert!(err.contains("pred.json"), "{err}");
}
