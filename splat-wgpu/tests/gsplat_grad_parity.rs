//! Rasterizer outputs and gradients against an independent oracle: torch autograd (float64) through gsplat
//! 1.5.3's pure-PyTorch projection and SH (`gsplat/cuda/_torch_impl.py`) and a small torch compositor that
//! follows splat-wgpu's / gsplat's rules (fixtures/gsplat/raster_grads.json, made by
//! scripts/make_raster_grad_fixtures.py). The scenes cover the 0.999 alpha clamp, the T <= 1e-4 early stop,
//! near-plane / behind-camera / opacity culling, sub-pixel and partly off-screen Gaussians, SH degrees 0-3,
//! backgrounds and one antialiased scene; every discrete decision sits well away from its threshold.
//!
//! Errors are "scale-relative": max |ours - torch| over an array divided by max |torch| of that array.
mod common;

use common::{arr, chunks, json_camera, json_gaussians};
use serde_json::Value;
use splat_wgpu::{cpu, CameraOf, GaussiansOf, GradientsOf, OutputGradsOf, RenderOptions, RenderOutputOf, Renderer};

struct Case {
    name: String,
    tags: Vec<String>,
    g: GaussiansOf<f64>,
    cam: CameraOf<f64>,
    o: RenderOptions,
    go: OutputGradsOf<f64>,
    torch: Value,
}

fn load() -> Vec<Case> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/gsplat/raster_grads.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).expect("fixtures/gsplat/raster_grads.json")).unwrap();
    let opts = &doc["options"];
    let d = RenderOptions::default();
    // The fixture was made with the f32 constants of RenderOptions::default() (all but the Jacobian clamp
    // factor, which gsplat's _persp_proj fixes at 0.3 in f64; no visible Gaussian is near that clamp).
    for (k, v) in [("eps2d", d.eps2d), ("near", d.near), ("far", d.far), ("alpha_min", d.alpha_min), ("alpha_max", d.alpha_max), ("transmittance_min", d.transmittance_min), ("jacobian_clamp", d.jacobian_clamp)] {
        let f = opts[k].as_f64().unwrap();
        assert!((f - v as f64).abs() <= 1e-7 * f.abs(), "RenderOptions::default().{k} = {v} but the fixture used {f}");
    }
    assert!(d.opacity_aware_extent && !d.antialiased && d.radius_clip == 0.0);
    doc["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let cam = json_camera(&s["camera"]);
            let g = json_gaussians(s);
            let bg = arr(&s["background"]);
            let o = RenderOptions {
                background: [bg[0] as f32, bg[1] as f32, bg[2] as f32],
                antialiased: s["antialiased"].as_bool().unwrap(),
                ..Default::default()
            };
            assert!(bg.iter().all(|&v| (v as f32) as f64 == v), "backgrounds must be f32-exact");
            let p = &s["probes"];
            let go = OutputGradsOf { rgb: chunks(&p["rgb"]), alpha: arr(&p["alpha"]), depth: arr(&p["depth"]) };
            let tags = s["tags"].as_array().unwrap().iter().map(|t| t.as_str().unwrap().to_string()).collect();
            Case { name: s["name"].as_str().unwrap().into(), tags, g, cam, o, go, torch: s["torch"].clone() }
        })
        .collect()
}

/// Scale-relative error: max |a - b| / max |b|.
fn rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, v| m.max(v.abs()));
    let diff = a.iter().zip(b).fold(0f64, |m, (x, y)| m.max((x - y).abs()));
    assert!(diff.is_finite(), "non-finite values");
    if scale == 0.0 { diff } else { diff / scale }
}

fn flat<const K: usize>(v: &[[f64; K]]) -> Vec<f64> {
    v.iter().flatten().copied().collect()
}

const NAMES: [&str; 10] = ["rgb", "alpha", "depth", "means", "quats", "scales", "opacities", "sh", "w2c", "w2c tangent"];

/// Errors of one scene in the order of [`NAMES`], plus the tangent error against gsplat's own camera
/// centre convention (inverse(w2c)).
fn errors(c: &Case, out: &RenderOutputOf<f64>, gr: &GradientsOf<f64>) -> ([f64; 10], f64) {
    let t = &c.torch;
    let w2c: Vec<f64> = gr.w2c[..3].iter().flatten().copied().collect();
    let tangent = gr.w2c_tangent(&c.cam);
    let e = [
        rel(&flat(&out.rgb), &arr(&t["rgb"])),
        rel(&out.alpha, &arr(&t["alpha"])),
        rel(&out.depth, &arr(&t["depth"])),
        rel(&flat(&gr.means), &arr(&t["grad_means"])),
        rel(&flat(&gr.quats_wxyz), &arr(&t["grad_quats_wxyz"])),
        rel(&flat(&gr.scales), &arr(&t["grad_scales"])),
        rel(&gr.opacities, &arr(&t["grad_opacities"])),
        rel(&flat(&gr.sh), &arr(&t["grad_sh"])),
        rel(&w2c, &arr(&t["grad_w2c"])),
        rel(&tangent, &arr(&t["grad_w2c_tangent"])),
    ];
    (e, rel(&tangent, &arr(&t["grad_w2c_tangent_gsplat_inverse"])))
}

/// The special Gaussians really are what their tags say, seen from the gradients: culled ones have none, and
/// each rendered case has at least one Gaussian with gradients (a sub-pixel one may be hidden, or culled by
/// the antialiasing compensation).
fn check_cases(c: &Case, gr: &GradientsOf<f64>, label: &str) {
    let k = c.g.num_sh();
    let mut rendered = std::collections::BTreeMap::<&str, bool>::new();
    for (i, tag) in c.tags.iter().enumerate() {
        let gsum = gr.means[i].iter().chain(&gr.scales[i]).map(|v| v.abs()).sum::<f64>() + gr.opacities[i].abs();
        let sh_sum: f64 = gr.sh[i * k..(i + 1) * k].iter().flatten().map(|v| v.abs()).sum();
        match tag.as_str() {
            "near_culled" | "behind_camera" | "opacity_culled" => {
                assert!(gsum == 0.0 && sh_sum == 0.0, "{label}: culled Gaussian {i} ({tag}) has gradients")
            }
            "clamp_0999" | "opaque_stack" | "subpixel" | "offscreen_left" | "offscreen_right" | "offscreen_top" | "offscreen_bottom" => {
                *rendered.entry(tag.as_str()).or_default() |= gsum > 0.0 && sh_sum > 0.0;
            }
            _ => {}
        }
    }
    for (tag, r) in rendered {
        assert!(r, "{label}: no {tag} Gaussian has gradients");
    }
}

fn report(label: &str, e: &[f64; 10], inv: f64) {
    let s: Vec<String> = NAMES.iter().zip(e).map(|(n, v)| format!("{n} {v:.1e}")).collect();
    eprintln!("{label}: {}; tangent vs gsplat inverse(w2c) centre {inv:.1e}", s.join(", "));
}

#[test]
fn cpu_reference_gradients_match_torch_autograd() {
    let cases = load();
    assert_eq!(cases.len(), 5);
    let mut worst = [0f64; 10];
    for c in &cases {
        let (out, gr) = cpu::render_backward::<f64>(&c.g, &c.cam, &c.o, &c.go).unwrap();
        let loss: f64 = flat(&out.rgb).iter().zip(flat(&c.go.rgb)).map(|(a, b)| a * b).sum::<f64>()
            + out.alpha.iter().zip(&c.go.alpha).map(|(a, b)| a * b).sum::<f64>()
            + out.depth.iter().zip(&c.go.depth).map(|(a, b)| a * b).sum::<f64>();
        let tl = c.torch["loss"].as_f64().unwrap();
        assert!((loss - tl).abs() <= 1e-11 * tl.abs().max(1.0), "{}: loss {loss} vs torch {tl}", c.name);
        let (e, inv) = errors(c, &out, &gr);
        report(&format!("CPU f64 {}", c.name), &e, inv);
        check_cases(c, &gr, &c.name);
        for k in 0..10 {
            worst[k] = worst[k].max(e[k]);
        }
        // Measured (5 scenes, x86-64): outputs <= 5e-15, every gradient <= 7e-15 (see the report above).
        for (k, v) in e.iter().enumerate() {
            assert!(*v < 1e-12, "{}: CPU f64 {} differs from torch by {v:.2e} (scale-relative)", c.name, NAMES[k]);
        }
        // gsplat.rendering takes the camera centre as inverse(w2c), splat-wgpu as -R^T t: the same point and,
        // for an orthonormal R, the same tangent gradient. The fixture's f32-rounded R is orthonormal only to
        // ~1e-7, which is what separates the two conventions here (measured <= 1.3e-8).
        assert!(inv < 1e-6, "{}: tangent vs gsplat's inverse(w2c) camera centre: {inv:.2e}", c.name);
    }
    report("CPU f64 worst", &worst, f64::NAN);
}

/// The WGSL path (f32) on the same scenes. The fixture's inputs are f32-exact, so only f32 arithmetic
/// (and atomic accumulation order) separates it from the f64 oracle. Fails when there is no adapter.
#[test]
fn gpu_gradients_match_torch_autograd() {
    let r = Renderer::new().expect("no wgpu adapter: this test needs one (lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)");
    eprintln!("adapter: {} (native float atomics: {})", r.adapter_name(), r.native_float_atomics());
    let cases = load();
    let mut worst = [0f64; 10];
    for c in &cases {
        let g32 = c.g.cast::<f32>();
        let cam32 = c.cam.cast::<f32>();
        let go32 = OutputGradsOf::<f32> {
            rgb: c.go.rgb.iter().map(|v| v.map(|x| x as f32)).collect(),
            alpha: c.go.alpha.iter().map(|&x| x as f32).collect(),
            depth: c.go.depth.iter().map(|&x| x as f32).collect(),
        };
        let (out, gr) = r.render_backward(&g32, &cam32, &c.o, &go32).unwrap();
        let out64 = RenderOutputOf::<f64> {
            width: out.width,
            height: out.height,
            rgb: out.rgb.iter().map(|v| v.map(|x| x as f64)).collect(),
            alpha: out.alpha.iter().map(|&x| x as f64).collect(),
            depth: out.depth.iter().map(|&x| x as f64).collect(),
        };
        let w = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| x as f64).collect() };
        let w3 = |v: &[[f32; 3]]| -> Vec<[f64; 3]> { v.iter().map(|a| a.map(|x| x as f64)).collect() };
        let gr64 = GradientsOf::<f64> {
            means: w3(&gr.means),
            quats_wxyz: gr.quats_wxyz.iter().map(|a| a.map(|x| x as f64)).collect(),
            scales: w3(&gr.scales),
            opacities: w(&gr.opacities),
            sh: w3(&gr.sh),
            w2c: gr.w2c.map(|r| r.map(|x| x as f64)),
        };
        let (e, inv) = errors(c, &out64, &gr64);
        report(&format!("GPU f32 {}", c.name), &e, inv);
        check_cases(c, &gr64, &format!("GPU {}", c.name));
        for k in 0..10 {
            worst[k] = worst[k].max(e[k]);
        }
        for (k, v) in e.iter().enumerate() {
            // Outputs: f32 rounding (~1e-7 relative per op); gradients sum thousands of f32 pixel terms.
            let tol = if k < 3 { GPU_OUT_TOL } else { GPU_GRAD_TOL };
            assert!(*v < tol, "{}: GPU {} differs from torch by {v:.2e} (scale-relative, tolerance {tol:.0e})", c.name, NAMES[k]);
        }
    }
    report("GPU f32 worst", &worst, f64::NAN);
}

const GPU_OUT_TOL: f64 = 5e-6;
const GPU_GRAD_TOL: f64 = 2e-5;
