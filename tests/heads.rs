//! Parity tests of the DA3 heads (DualDPT, DPT + sky, GSDPT), the camera decoder/encoder and the Gaussian adapter
//! against the reference package, plus the post-processing (mono sky fill, nested combination).
//!
//! Reference tensors: fixtures/da3/{anyview,swiglu,metric,nested}/trace.safetensors (scripts/make_da3_fixtures.py,
//! tiny seeded models of the real structures). Every head is fed the recorded backbone features `bb.feat*`, so the
//! heads are tested in isolation. Key names/shapes of the real presets: fixtures/da3_keys/ (the reference
//! state-dict listings; their non-backbone part).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use nalgebra::{Matrix3, Matrix3x4};
use nodrift3r::weights::{KeyRecorder, StrictSafetensors};

use nodrift3r::model::camera::{decode_pose_encoding, encode_cameras, CameraDec, CameraEnc};
use nodrift3r::model::dpt::{self, mono_sky_fill, nested_combine, DptConfig, DualDpt, Dpt, GsDpt, UpsampleMode};
use nodrift3r::model::gs_adapter::{GaussianAdapter, GaussianAdapterConfig};

/// Elementwise tolerance |ours − ref| ≤ ATOL + RTOL·|ref| (fp32 on both sides).
const ATOL: f32 = 1e-5;
const RTOL: f32 = 1e-4;

struct Fixture {
    name: String,
    dir: PathBuf,
    trace: HashMap<String, Tensor>,
    shapes: BTreeMap<String, Vec<usize>>,
}

impl Fixture {
    fn load(name: &str) -> Result<Self> {
        // DA3_FIXTURES points at another fixture root (e.g. a fresh run of the generator); default: the committed one.
        let root = std::env::var_os("DA3_FIXTURES")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/da3"));
        let dir = root.join(name);
        let trace_path = dir.join("trace.safetensors");
        let trace = candle_core::safetensors::load(&trace_path, &Device::Cpu)
            .with_context(|| format!("cannot read the reference trace {}", trace_path.display()))?;
        let shapes = StrictSafetensors::open(&dir.join("model.safetensors"))?.inventory();
        Ok(Self { name: name.to_string(), dir, trace: trace.into_iter().collect(), shapes })
    }

    fn get(&self, key: &str) -> Result<Tensor> {
        self.trace.get(key).cloned().with_context(|| format!("{}: trace has no `{key}`", self.name))
    }

    /// The reference tensor without its leading batch axis of 1.
    fn get_b1(&self, key: &str) -> Result<Tensor> {
        let t = self.get(key)?;
        ensure!(t.dim(0)? == 1, "{}: `{key}` has batch {}", self.name, t.dim(0)?);
        Ok(t.squeeze(0)?)
    }

    fn vb(&self) -> Result<VarBuilder<'static>> {
        let path = self.dir.join("model.safetensors");
        // SAFETY: read-only mapping of a committed fixture (f16 files are converted to f32 on load).
        Ok(unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, &Device::Cpu)? })
    }

    fn shape(&self, key: &str) -> Result<&[usize]> {
        self.shapes.get(key).map(|v| v.as_slice()).with_context(|| format!("{}: weights have no `{key}`", self.name))
    }

    /// DptConfig from the weight shapes under `prefix` (the engine maps presets instead).
    fn dpt_config(&self, prefix: &str) -> Result<DptConfig> {
        let p = |k: &str| self.shape(&format!("{prefix}.{k}"));
        let oc = |j: usize| p(&format!("projects.{j}.weight")).map(|s| s[0]);
        Ok(DptConfig::new(
            p("projects.0.weight")?[1],
            p("scratch.layer1_rn.weight")?[0],
            [oc(0)?, oc(1)?, oc(2)?, oc(3)?],
            p("scratch.output_conv2.2.weight")?[0],
        ))
    }

    /// The four head inputs [S, Np, C] and (ph, pw, H, W) from `{prefix}bb.feat*` and `{prefix}input.images`.
    fn head_inputs(&self, prefix: &str) -> Result<(Vec<Tensor>, [usize; 4])> {
        let feats = (0..4).map(|j| self.get_b1(&format!("{prefix}bb.feat{j}"))).collect::<Result<Vec<_>>>()?;
        let (_, _, _, h, w) = self.get(&format!("{prefix}input.images"))?.dims5()?;
        Ok((feats, [h / 14, w / 14, h, w]))
    }
}

/// Max |a−b| and max |a−b|/max|b| of `ours` against `reference` (same element count; ours is reshaped).
fn compare(what: &str, ours: &Tensor, reference: &Tensor) -> Result<(f32, f32)> {
    ensure!(
        ours.elem_count() == reference.elem_count(),
        "{what}: {:?} vs reference {:?}",
        ours.dims(),
        reference.dims()
    );
    let a = ours.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let b = reference.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let (mut max_abs, mut max_ref, mut worst_excess, mut worst_at) = (0f32, 0f32, 0f32, 0usize);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let d = (x - y).abs();
        ensure!(d.is_finite(), "{what}: non-finite value at {i} (ours {x}, reference {y})");
        max_abs = max_abs.max(d);
        max_ref = max_ref.max(y.abs());
        let excess = d - (ATOL + RTOL * y.abs());
        if excess > worst_excess {
            (worst_excess, worst_at) = (excess, i);
        }
    }
    let rel = max_abs / max_ref.max(f32::MIN_POSITIVE);
    println!("{what:<28} max abs {max_abs:.3e}  max rel {rel:.3e}  (|ref| ≤ {max_ref:.3e})");
    ensure!(
        worst_excess <= 0.0,
        "{what}: element {worst_at} is {} vs reference {} (tolerance {ATOL} + {RTOL}·|ref|)",
        a[worst_at],
        b[worst_at]
    );
    Ok((max_abs, rel))
}

fn check_trace(f: &Fixture, trace: &dpt::Trace, keys: &[String]) -> Result<()> {
    for k in keys {
        let ours = trace.get(k).with_context(|| format!("our trace has no `{k}`"))?;
        compare(&format!("{}: head.{k}", f.name), ours, &f.get(&format!("head.{k}"))?)?;
    }
    Ok(())
}

fn stage_keys(aux: bool) -> Vec<String> {
    let mut keys: Vec<String> = (0..4).flat_map(|j| [format!("stage{j}"), format!("rn{j}")]).collect();
    for k in [4, 3, 2] {
        keys.push(format!("fuse{k}"));
        if aux {
            keys.push(format!("fuse{k}_aux"));
        }
    }
    keys
}

fn check_dual_dpt(name: &str) -> Result<()> {
    let f = Fixture::load(name)?;
    let cfg = f.dpt_config("model.head")?;
    let head = DualDpt::new(f.vb()?.pp("model.head"), &cfg)?;
    let (feats, [ph, pw, h, w]) = f.head_inputs("")?;
    let (out, trace) = head.forward_traced(&feats, ph, pw, h, w)?;
    check_trace(&f, &trace, &stage_keys(true))?;
    compare(&format!("{name}: depth"), &out.depth, &f.get("depth")?)?;
    compare(&format!("{name}: depth_conf"), &out.depth_conf, &f.get("depth_conf")?)?;
    let ray_ref = f.get_b1("ray")?;
    ensure!(out.ray.dims() == ray_ref.dims(), "ray shape {:?} vs reference {:?}", out.ray.dims(), ray_ref.dims());
    compare(&format!("{name}: ray"), &out.ray, &ray_ref)?;
    compare(&format!("{name}: ray_conf"), &out.ray_conf, &f.get("ray_conf")?)?;
    Ok(())
}

#[test]
fn dual_dpt_matches_reference_anyview() -> Result<()> {
    check_dual_dpt("anyview")
}

#[test]
fn dual_dpt_matches_reference_swiglu() -> Result<()> {
    check_dual_dpt("swiglu")
}

/// Chunking along B·S must not change the result: 3 views per chunk over the 4 recorded views.
#[test]
fn dual_dpt_chunking_has_no_effect() -> Result<()> {
    let f = Fixture::load("anyview")?;
    let mut cfg = f.dpt_config("model.head")?;
    cfg.chunk_size = 3;
    let head = DualDpt::new(f.vb()?.pp("model.head"), &cfg)?;
    let (feats, [ph, pw, h, w]) = f.head_inputs("")?;
    ensure!(feats[0].dim(0)? > 3, "the fixture needs more than 3 views to exercise chunking");
    let out = head.forward(&feats, ph, pw, h, w)?;
    compare("chunked depth", &out.depth, &f.get("depth")?)?;
    compare("chunked ray", &out.ray, &f.get("ray")?)?;
    Ok(())
}

/// With `UpsampleMode::Matmul` the head still matches the reference and is differentiable end to end: the gradient
/// w.r.t. the input features agrees with a central finite difference along a random direction.
#[test]
fn dual_dpt_matmul_upsample_matches_reference_and_has_gradients() -> Result<()> {
    let f = Fixture::load("anyview")?;
    let mut cfg = f.dpt_config("model.head")?;
    cfg.upsample = UpsampleMode::Matmul;
    let head = DualDpt::new(f.vb()?.pp("model.head"), &cfg)?;
    let (feats, [ph, pw, h, w]) = f.head_inputs("")?;
    // One view keeps the finite differences cheap.
    let feats: Vec<Tensor> = feats.iter().map(|t| t.narrow(0, 0, 1)).collect::<candle_core::Result<_>>()?;
    let out = head.forward(&feats, ph, pw, h, w)?;
    compare("matmul upsample: depth", &out.depth, &f.get_b1("depth")?.narrow(0, 0, 1)?)?;
    compare("matmul upsample: ray", &out.ray, &f.get_b1("ray")?.narrow(0, 0, 1)?)?;

    // Gradient check in f64, where central differences are accurate.
    let path = f.dir.join("model.safetensors");
    // SAFETY: read-only mapping of a committed fixture.
    let vb64 = unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F64, &Device::Cpu)? };
    let head = DualDpt::new(vb64.pp("model.head"), &cfg)?;
    let feats: Vec<Tensor> = feats.iter().map(|t| t.to_dtype(DType::F64)).collect::<candle_core::Result<_>>()?;
    let loss = |fs: &[Tensor]| -> Result<Tensor> {
        let o = head.forward(fs, ph, pw, h, w)?;
        Ok((o.depth.log()?.mean_all()? + o.ray.mean_all()? + o.ray_conf.mean_all()? + o.depth_conf.mean_all()?)?)
    };
    let var = Var::from_tensor(&feats[0])?;
    let with_var = [var.as_tensor().clone(), feats[1].clone(), feats[2].clone(), feats[3].clone()];
    let grads = loss(&with_var)?.backward()?;
    let g = grads.get(var.as_tensor()).context("no gradient reached the head input")?;
    for seed in 0..3u64 {
        // Seeded random unit direction.
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
        let n = feats[0].elem_count();
        let v: Vec<f64> = (0..n).map(|_| rand::Rng::random::<f64>(&mut rng) - 0.5).collect();
        let dir = Tensor::from_vec(v, feats[0].dims(), &Device::Cpu)?;
        let dir = (&dir / dir.sqr()?.sum_all()?.sqrt()?.to_scalar::<f64>()?)?;
        let analytic = (g * &dir)?.sum_all()?.to_scalar::<f64>()?;
        let eps = 1e-6;
        let at = |t: f64| -> Result<f64> {
            let shifted = (&feats[0] + (&dir * t)?)?;
            let fs = [shifted, feats[1].clone(), feats[2].clone(), feats[3].clone()];
            Ok(loss(&fs)?.to_scalar::<f64>()?)
        };
        let numeric = (at(eps)? - at(-eps)?) / (2.0 * eps);
        println!("directional derivative {seed}: analytic {analytic:.6e}, finite difference {numeric:.6e}");
        ensure!(analytic.abs() > 1e-6, "gradient is zero along a random direction");
        ensure!(
            (analytic - numeric).abs() <= 5e-4 * numeric.abs().max(analytic.abs()),
            "analytic {analytic} vs finite difference {numeric}"
        );
    }
    Ok(())
}

#[test]
fn dual_dpt_rejects_bad_inputs() -> Result<()> {
    let f = Fixture::load("anyview")?;
    let head = DualDpt::new(f.vb()?.pp("model.head"), &f.dpt_config("model.head")?)?;
    let (feats, [ph, pw, h, w]) = f.head_inputs("")?;
    assert!(head.forward(&feats[..3], ph, pw, h, w).is_err(), "3 levels accepted");
    assert!(head.forward(&feats, ph + 1, pw, h, w).is_err(), "wrong patch grid accepted");
    Ok(())
}

#[test]
fn dpt_metric_matches_reference_and_sky_fill() -> Result<()> {
    let f = Fixture::load("metric")?;
    let cfg = f.dpt_config("model.head")?;
    let head = Dpt::new(f.vb()?.pp("model.head"), &cfg)?;
    let (feats, [ph, pw, h, w]) = f.head_inputs("")?;
    let (out, trace) = head.forward_traced(&feats, ph, pw, h, w)?;
    check_trace(&f, &trace, &stage_keys(false))?;
    compare("metric: depth (before fill)", &out.depth, &f.get("depth_before_sky_fill")?)?;
    compare("metric: sky", &out.sky, &f.get("sky")?)?;
    // The fill itself, on the reference's own head outputs (fewer than 100k pixels: no random subsample).
    let before = f.get_b1("depth_before_sky_fill")?;
    let sky = f.get_b1("sky")?;
    let n_sky = sky.ge(0.3)?.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()?;
    ensure!(n_sky > 10.0, "the metric fixture needs sky pixels to exercise the fill (has {n_sky})");
    let filled = mono_sky_fill(&before, &sky, &mut rand::rng())?;
    compare("metric: sky-filled depth", &filled, &f.get("depth")?)?;
    Ok(())
}

#[test]
fn gs_dpt_and_adapter_match_reference() -> Result<()> {
    let f = Fixture::load("anyview")?;
    let cfg = f.dpt_config("model.gs_head")?;
    let head = GsDpt::new(f.vb()?.pp("model.gs_head"), &cfg)?;
    let (feats, [ph, pw, h, w]) = f.head_inputs("gs_small.")?;
    let images = f.get_b1("gs_small.input.images")?;
    let out = head.forward(&feats, &images, ph, pw, h, w)?;
    compare("gs: raw", &out.raw_gs, &f.get("gs_small.gs.raw")?)?;
    compare("gs: raw_conf", &out.raw_gs_conf, &f.get("gs_small.gs.raw_conf")?)?;

    // Adapter on the reference's own depth, cameras and raw channels.
    let cameras = cameras_from_trace(&f, "gs_small.")?;
    let adapter = GaussianAdapter::new(GaussianAdapterConfig::default())?;
    let g = adapter.forward(
        &cameras,
        &f.get_b1("gs_small.depth")?,
        &f.get_b1("gs_small.gs.raw")?,
        &f.get_b1("gs_small.gs.raw_conf")?,
        1,
        None,
    )?;
    for (k, t) in [
        ("means", &g.means),
        ("scales", &g.scales),
        ("rotations", &g.rotations),
        ("harmonics", &g.harmonics),
        ("opacities", &g.opacities),
    ] {
        let r = f.get(&format!("gs_small.gs.{k}"))?;
        ensure!(t.dims() == r.dims(), "gs.{k}: shape {:?} vs reference {:?}", t.dims(), r.dims());
        compare(&format!("gs adapter: {k}"), t, &r)?;
    }

    // A GT-alignment pose scale s multiplies the centres (camera centres and depths) and the scales; it is clamped to
    // [1/3, 3] as in the reference, so 10 acts as 3.
    let scaled = adapter.forward(
        &cameras,
        &f.get_b1("gs_small.depth")?,
        &f.get_b1("gs_small.gs.raw")?,
        &f.get_b1("gs_small.gs.raw_conf")?,
        1,
        Some(&[10.0]),
    )?;
    compare("gs adapter: means × 3", &scaled.means, &(&g.means * 3.0)?)?;
    compare("gs adapter: scales × 3", &scaled.scales, &(&g.scales * 3.0)?)?;
    compare("gs adapter: rotations (scaled)", &scaled.rotations, &g.rotations)?;
    Ok(())
}

/// (w2c, K) per view from `{prefix}extrinsics` [1,S,3,4] and `{prefix}intrinsics` [1,S,3,3].
fn cameras_from_trace(f: &Fixture, prefix: &str) -> Result<Vec<(Matrix3x4<f64>, Matrix3<f64>)>> {
    let ext = f.get_b1(&format!("{prefix}extrinsics"))?.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    let k = f.get_b1(&format!("{prefix}intrinsics"))?.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    Ok(ext
        .iter()
        .zip(&k)
        .map(|(e, k)| {
            (Matrix3x4::from_fn(|r, c| e[r][c]), Matrix3::from_fn(|r, c| k[r][c]))
        })
        .collect())
}

#[test]
fn camera_decoder_matches_reference() -> Result<()> {
    let f = Fixture::load("anyview")?;
    let dim_in = f.shape("model.cam_dec.fc_t.weight")?[1];
    let dec = CameraDec::new(f.vb()?.pp("model.cam_dec"), dim_in)?;
    let pose_enc = dec.forward(&f.get("bb.camtok3")?)?;
    compare("cam_dec: pose_enc", &pose_enc, &f.get("pose_enc")?)?;
    let (_, _, _, h, w) = f.get("input.images")?.dims5()?;
    let cams = decode_pose_encoding(&pose_enc, h, w)?;
    let ext: Vec<f32> = cams.iter().flat_map(|(e, _)| e.transpose().iter().map(|&x| x as f32).collect::<Vec<_>>()).collect();
    let k: Vec<f32> = cams.iter().flat_map(|(_, k)| k.transpose().iter().map(|&x| x as f32).collect::<Vec<_>>()).collect();
    compare("cam_dec: extrinsics", &Tensor::new(ext, &Device::Cpu)?, &f.get("extrinsics")?)?;
    compare("cam_dec: intrinsics", &Tensor::new(k, &Device::Cpu)?, &f.get("intrinsics")?)?;
    Ok(())
}

#[test]
fn camera_encoder_matches_reference() -> Result<()> {
    let f = Fixture::load("anyview")?;
    let dim_out = f.shape("model.cam_enc.pose_branch.fc2.weight")?[0];
    let depth = (0..).take_while(|i| f.shapes.contains_key(&format!("model.cam_enc.trunk.{i}.ls1.gamma"))).count();
    let enc = CameraEnc::new(f.vb()?.pp("model.cam_enc"), dim_out, 16, depth)?;
    let ext = f.get_b1("cond.extrinsics_norm")?.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    let k = f.get("cond.intrinsics_in")?.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    let cams: Vec<_> =
        ext.iter().zip(&k).map(|(e, k)| (Matrix3x4::from_fn(|r, c| e[r][c]), Matrix3::from_fn(|r, c| k[r][c]))).collect();
    let (_, _, _, h, w) = f.get("input.images")?.dims5()?;
    let tokens = enc.forward(&encode_cameras(&cams, h, w, &Device::Cpu)?)?;
    compare("cam_enc: tokens", &tokens, &f.get("cond.cam_enc")?)?;
    Ok(())
}

#[test]
fn nested_combination_matches_reference() -> Result<()> {
    let f = Fixture::load("nested")?;
    let intr = f.get_b1("anyview.intrinsics")?.to_vec3::<f32>()?;
    let focals: Vec<(f32, f32)> = intr.iter().map(|k| (k[0][0], k[1][1])).collect();
    let c = nested_combine(
        &f.get_b1("anyview.depth")?,
        &f.get_b1("anyview.depth_conf")?,
        &f.get_b1("metric.depth")?,
        &f.get_b1("metric.sky")?,
        &focals,
        &mut rand::rng(),
    )?;
    let s_ref = f.get("scale_factor")?.to_vec1::<f32>()?[0];
    println!("nested scale factor: ours {} reference {s_ref}", c.scale_factor);
    ensure!((c.scale_factor - s_ref).abs() <= 1e-5 * s_ref.abs(), "scale {} vs reference {s_ref}", c.scale_factor);
    compare("nested: depth", &c.depth, &f.get("depth")?)?;
    compare("nested: depth_conf", &c.depth_conf, &f.get("depth_conf")?)?;
    Ok(())
}

/// Every non-backbone tensor of each fixture file is consumed when all heads are built (strict loading).
#[test]
fn heads_consume_every_non_backbone_key() -> Result<()> {
    for name in ["anyview", "swiglu", "metric"] {
        let f = Fixture::load(name)?;
        let backend = StrictSafetensors::open(&f.dir.join("model.safetensors"))?;
        let used = backend.used_handle();
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, Device::Cpu);
        let m = vb.pp("model");
        if name == "metric" {
            Dpt::new(m.pp("head"), &f.dpt_config("model.head")?)?;
        } else {
            DualDpt::new(m.pp("head"), &f.dpt_config("model.head")?)?;
            CameraDec::new(m.pp("cam_dec"), f.shape("model.cam_dec.fc_t.weight")?[1])?;
            let d = f.shape("model.cam_enc.pose_branch.fc2.weight")?[0];
            CameraEnc::new(m.pp("cam_enc"), d, 16, 4)?;
            if f.shapes.contains_key("model.gs_head.projects.0.weight") {
                GsDpt::new(m.pp("gs_head"), &f.dpt_config("model.gs_head")?)?;
            }
        }
        let used = used.lock().unwrap();
        let missed: Vec<_> =
            f.shapes.keys().filter(|k| !k.starts_with("model.backbone.") && !used.contains(*k)).collect();
        ensure!(missed.is_empty(), "{name}: keys never loaded: {missed:?}");
    }
    Ok(())
}

/// The modules built at the real sizes ask for exactly the reference's key names and shapes (less the 6 aliases of
/// the shared aux LayerNorm, which the release does not store).
#[test]
fn head_keys_match_real_presets() -> Result<()> {
    let listing = |file: &str| -> Result<BTreeMap<String, Vec<usize>>> {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/da3_keys").join(file);
        let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut out = BTreeMap::new();
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let mut cols = line.split('\t');
            let name = cols.next().context("empty line")?.to_string();
            let shape: Vec<usize> = serde_json::from_str(cols.next().context("no shape column")?)?;
            let alias = ["1", "2", "3"].iter().any(|l| name.contains(&format!("output_conv2_aux.{l}.2.")));
            if !alias && !name.starts_with("model.backbone.") {
                out.insert(name, shape);
            }
        }
        Ok(out)
    };
    // da3-giant: DualDPT(3072, 256, 256/512/1024/1024), GSDPT(.., 38), cam_dec 3072, cam_enc 1536.
    let rec = KeyRecorder::default();
    let m = rec.var_builder().pp("model");
    DualDpt::new(m.pp("head"), &DptConfig::new(3072, 256, [256, 512, 1024, 1024], 2))?;
    GsDpt::new(m.pp("gs_head"), &DptConfig::new(3072, 256, [256, 512, 1024, 1024], 38))?;
    CameraDec::new(m.pp("cam_dec"), 3072)?;
    CameraEnc::new(m.pp("cam_enc"), 1536, 16, 4)?;
    let expected = listing("keys_da3-giant.txt")?;
    assert_eq!(rec.recorded(), expected, "da3-giant head keys differ");

    // da3metric-large: DPT(1024, 256, 256/512/1024/1024, out 1) with sky head.
    let rec = KeyRecorder::default();
    Dpt::new(rec.var_builder().pp("model.head"), &DptConfig::new(1024, 256, [256, 512, 1024, 1024], 1))?;
    assert_eq!(rec.recorded(), listing("keys_da3metric-large.txt")?, "da3metric-large head keys differ");
    Ok(())
}
