//! The differentiable rendering op (candle <-> splat-wgpu): its gradients equal central finite differences through
//! candle's graph, the f32 CPU and GPU backends agree with the f64 oracle, and several cameras per call add up.

use candle_core::{DType, Device, Tensor, Var};
use nodrift3r::train::render_op::{pack_gaussians, Intrinsics, RasterBackend, SplatRenderer, RENDER_CHANNELS};
use rand::{rngs::StdRng, Rng, SeedableRng};
use splat_wgpu::RenderOptions;

const W: usize = 37;
const H: usize = 29;

/// Packed Gaussians [N, 11 + 3K] spread in front of the cameras (SH degree 1), in f64.
fn scene(n: usize, seed: u64) -> Tensor {
    let mut rng = StdRng::seed_from_u64(seed);
    let k = 4;
    let mut v = Vec::new();
    for _ in 0..n {
        let z: f64 = rng.random_range(2.0..6.0);
        v.extend([rng.random_range(-1.0..1.0) * z * 0.4, rng.random_range(-1.0..1.0) * z * 0.3, z]);
        v.extend([1.0, rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)]);
        v.extend((0..3).map(|_| rng.random_range(0.05..0.25)));
        v.push(rng.random_range(0.2..0.9));
        v.extend((0..3 * k).map(|_| rng.random_range(-0.5..0.5)));
    }
    Tensor::from_vec(v, (n, 11 + 3 * k), &Device::Cpu).unwrap()
}

fn cameras() -> (Tensor, Vec<Intrinsics>) {
    let w2c = vec![
        1.0, 0.0, 0.0, 0.05, 0.0, 1.0, 0.0, -0.02, 0.0, 0.0, 1.0, 0.1, //
        0.995, 0.0, 0.0998, -0.2, 0.0, 1.0, 0.0, 0.03, -0.0998, 0.0, 0.995, 0.0,
    ];
    let k = Intrinsics { fx: 30.0, fy: 31.0, cx: 18.2, cy: 14.9 };
    (Tensor::from_vec(w2c, (2, 3, 4), &Device::Cpu).unwrap(), vec![k, Intrinsics { fx: 28.0, ..k }])
}

fn renderer(backend: RasterBackend) -> SplatRenderer {
    SplatRenderer { backend, options: RenderOptions { background: [0.1, 0.2, 0.3], ..Default::default() }, width: W, height: H }
}

fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

/// Loss = Σ render · probe over RGB, alpha and depth; returns (loss, d/dGaussians, d/dw2c).
fn loss_and_grads(r: &SplatRenderer, g: &Tensor, w2c: &Tensor, k: &[Intrinsics], probe: &Tensor) -> (f64, Vec<f64>, Vec<f64>) {
    let (gv, cv) = (Var::from_tensor(g).unwrap(), Var::from_tensor(w2c).unwrap());
    let out = r.render(gv.as_tensor(), cv.as_tensor(), k).unwrap();
    assert_eq!(out.dims(), probe.dims());
    let loss = (out * probe.to_dtype(g.dtype()).unwrap()).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    (flat(&loss)[0], flat(grads.get(gv.as_tensor()).unwrap()), flat(grads.get(cv.as_tensor()).unwrap()))
}

fn probe(views: usize) -> Tensor {
    Tensor::randn(0f64, 1.0, (views, H, W, RENDER_CHANNELS), &Device::Cpu).unwrap()
}

#[test]
fn op_gradients_equal_central_differences_in_f64() {
    let g = scene(40, 1);
    let (w2c, k) = cameras();
    let p = probe(2);
    let r = renderer(RasterBackend::CpuF64);
    let (_, dg, dc) = loss_and_grads(&r, &g, &w2c, &k, &p);
    let loss_at = |g: &Tensor, c: &Tensor| flat(&(r.render(g, c, &k).unwrap() * &p).unwrap().sum_all().unwrap())[0];
    let eps = 1e-6;
    let check = |name: &str, analytic: f64, plus: f64, minus: f64| {
        let fd = (plus - minus) / (2.0 * eps);
        assert!((analytic - fd).abs() <= 1e-5 * (1.0 + fd.abs()), "{name}: analytic {analytic} vs fd {fd}");
    };
    let gv = flat(&g);
    let width = g.dim(1).unwrap();
    // every kind of column of a few Gaussians: mean, quaternion, scale, opacity, SH
    for i in [0usize, 7, 23] {
        for c in [0, 2, 3, 5, 7, 9, 10, 11, 14, 22] {
            let idx = i * width + c;
            let at = |d: f64| {
                let mut v = gv.clone();
                v[idx] += d;
                loss_at(&Tensor::from_vec(v, g.dims(), &Device::Cpu).unwrap(), &w2c)
            };
            check(&format!("gaussian {i} column {c}"), dg[idx], at(eps), at(-eps));
        }
    }
    let cv = flat(&w2c);
    for idx in [0usize, 3, 5, 11, 12, 19, 23] {
        let at = |d: f64| {
            let mut v = cv.clone();
            v[idx] += d;
            loss_at(&g, &Tensor::from_vec(v, w2c.dims(), &Device::Cpu).unwrap())
        };
        check(&format!("w2c entry {idx}"), dc[idx], at(eps), at(-eps));
    }
    assert!(dg.iter().any(|&x| x != 0.0) && dc.iter().any(|&x| x != 0.0));
}

/// Relative error of two gradient vectors, normalised by the larger norm.
fn norm_rel(a: &[f64], b: &[f64]) -> f64 {
    let diff: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    let n = a.iter().map(|x| x * x).sum::<f64>().sqrt().max(b.iter().map(|x| x * x).sum::<f64>().sqrt());
    diff / n.max(1e-30)
}

fn compare_backend(backend: RasterBackend, tol_out: f64, tol_grad: f64) {
    let g = scene(60, 2);
    let (w2c, k) = cameras();
    let p = probe(2);
    let oracle = renderer(RasterBackend::CpuF64);
    let other = renderer(backend);
    let out64 = flat(&oracle.render(&g, &w2c, &k).unwrap());
    let (g32, w32) = (g.to_dtype(DType::F32).unwrap(), w2c.to_dtype(DType::F32).unwrap());
    let out32 = flat(&other.render(&g32, &w32, &k).unwrap());
    let worst = out64.iter().zip(&out32).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < tol_out, "{other:?}: forward differs by {worst}");
    let (_, dg64, dc64) = loss_and_grads(&oracle, &g, &w2c, &k, &p);
    let (_, dg32, dc32) = loss_and_grads(&other, &g32, &w32, &k, &p);
    let (eg, ec) = (norm_rel(&dg64, &dg32), norm_rel(&dc64, &dc32));
    assert!(eg < tol_grad && ec < tol_grad, "{other:?}: Gaussian gradients differ by {eg:e}, camera by {ec:e} (relative norm)");
}

#[test]
fn f32_cpu_backend_agrees_with_the_f64_oracle() {
    compare_backend(RasterBackend::CpuF32, 1e-5, 1e-4);
}

/// Fails (does not skip) when no wgpu adapter exists: CI installs Mesa's lavapipe.
#[test]
fn gpu_backend_agrees_with_the_f64_oracle() {
    let gpu = splat_wgpu::Renderer::new().expect("no wgpu adapter: install mesa-vulkan-drivers libvulkan1");
    compare_backend(RasterBackend::Gpu(std::sync::Arc::new(gpu)), 1e-4, 1e-3);
}

#[test]
fn packing_keeps_gradients_of_every_attribute() {
    let dev = Device::Cpu;
    let n = 12;
    let g = scene(n, 3);
    let cols = |a: usize, len: usize| Var::from_tensor(&g.narrow(1, a, len).unwrap()).unwrap();
    let (means, quats, scales) = (cols(0, 3), cols(3, 4), cols(7, 3));
    let opac = Var::from_tensor(&g.narrow(1, 10, 1).unwrap().squeeze(1).unwrap()).unwrap();
    let sh = Var::from_tensor(&g.narrow(1, 11, 12).unwrap().reshape((n, 4, 3)).unwrap()).unwrap();
    let packed = pack_gaussians(means.as_tensor(), quats.as_tensor(), scales.as_tensor(), opac.as_tensor(), sh.as_tensor()).unwrap();
    assert_eq!(flat(&packed), flat(&g));
    let (w2c, k) = cameras();
    let out = renderer(RasterBackend::CpuF64).render(&packed, &w2c, &k).unwrap();
    let grads = (out * probe(2)).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, v) in [("means", &means), ("quats", &quats), ("scales", &scales), ("opacities", &opac), ("sh", &sh)] {
        let gr = flat(grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name} lost its gradient")));
        assert!(gr.iter().any(|&x| x != 0.0), "{name}: all-zero gradient");
    }
    let _ = dev;
}

#[test]
fn bad_inputs_are_errors() {
    let (w2c, k) = cameras();
    let r = renderer(RasterBackend::CpuF64);
    assert!(r.render(&Tensor::zeros((3, 12), DType::F64, &Device::Cpu).unwrap(), &w2c, &k).is_err(), "12 columns is no SH size");
    assert!(r.render(&scene(3, 4), &w2c, &k[..1]).is_err(), "one intrinsics for two cameras");
    assert!(r.render(&scene(3, 4), &w2c.to_dtype(DType::F32).unwrap(), &k).is_err(), "mixed dtypes");
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(a) => a.iter().flat_map(numbers).collect(),
        x => vec![x.as_f64().expect("a number")],
    }
}

/// The op against the independent oracle (torch autograd in f64 through gsplat's projection and a compositor
/// following its rules: fixtures/gsplat/raster_grads.json): the loss Σ render·probe and its gradients with respect
/// to every Gaussian attribute and the camera, taken through candle's graph.
#[test]
fn op_gradients_match_the_torch_oracle() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/gsplat/raster_grads.json");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let dev = Device::Cpu;
    for scene in doc["scenes"].as_array().unwrap() {
        let n = scene["opacities"].as_array().unwrap().len();
        let k = numbers(&scene["sh"]).len() / (3 * n);
        let col = |key: &str, width: usize| Tensor::from_vec(numbers(&scene[key]), (n, width), &dev).unwrap();
        let packed = Tensor::cat(&[col("means", 3), col("quats_wxyz", 4), col("scales", 3), col("opacities", 1), col("sh", 3 * k)], 1).unwrap();
        let c = &scene["camera"];
        let (w, h) = (c["width"].as_u64().unwrap() as usize, c["height"].as_u64().unwrap() as usize);
        let w2c = Tensor::from_vec(numbers(&c["w2c"])[..12].to_vec(), (1, 3, 4), &dev).unwrap();
        let k_px = [Intrinsics { fx: c["fx"].as_f64().unwrap(), fy: c["fy"].as_f64().unwrap(), cx: c["cx"].as_f64().unwrap(), cy: c["cy"].as_f64().unwrap() }];
        let bg = numbers(&scene["background"]);
        let options = RenderOptions { background: [bg[0] as f32, bg[1] as f32, bg[2] as f32], antialiased: scene["antialiased"].as_bool().unwrap(), ..Default::default() };
        let r = SplatRenderer { backend: RasterBackend::CpuF64, options, width: w, height: h };
        let p = &scene["probes"];
        let (prgb, pa, pd) = (numbers(&p["rgb"]), numbers(&p["alpha"]), numbers(&p["depth"]));
        let probe: Vec<f64> = (0..w * h).flat_map(|i| [prgb[3 * i], prgb[3 * i + 1], prgb[3 * i + 2], pa[i], pd[i]]).collect();
        let probe = Tensor::from_vec(probe, (1, h, w, RENDER_CHANNELS), &dev).unwrap();
        let (loss, dg, dc) = loss_and_grads(&r, &packed, &w2c, &k_px, &probe);
        let torch = &scene["torch"];
        let name = scene["name"].as_str().unwrap();
        let tl = torch["loss"].as_f64().unwrap();
        assert!((loss - tl).abs() <= 1e-12 * tl.abs().max(1.0), "{name}: loss {loss} vs torch {tl}");
        let width = packed.dim(1).unwrap();
        let column = |a: usize, len: usize| -> Vec<f64> { dg.chunks(width).flat_map(|r| r[a..a + len].to_vec()).collect() };
        for (key, ours) in [
            ("grad_means", column(0, 3)),
            ("grad_quats_wxyz", column(3, 4)),
            ("grad_scales", column(7, 3)),
            ("grad_opacities", column(10, 1)),
            ("grad_sh", column(11, 3 * k)),
            ("grad_w2c", dc.clone()),
        ] {
            let theirs = numbers(&torch[key]);
            let scale = theirs.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
            let err = ours.iter().zip(&theirs).fold(0f64, |m, (a, b)| m.max((a - b).abs())) / scale;
            assert!(err <= 1e-12, "{name} {key}: scale-relative error {err:.2e} against torch");
        }
    }
}
