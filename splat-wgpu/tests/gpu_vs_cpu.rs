//! The WGSL pipeline against the CPU reference (f32), forward and backward, on random scenes.
mod common;
use common::{assert_same_bits, camera, out_grads, scene, Rng};
use splat_wgpu::{cpu, Camera, Gaussians, Gradients, RenderOptions, RenderOutput, Renderer};
use std::sync::OnceLock;

fn renderer() -> &'static Renderer {
    static R: OnceLock<Renderer> = OnceLock::new();
    R.get_or_init(|| {
        let r = Renderer::new().expect("a wgpu adapter (install mesa-vulkan-drivers for lavapipe)");
        eprintln!("adapter: {} (native float atomics: {})", r.adapter_name(), r.native_float_atomics());
        r
    })
}

fn max_abs_diff(a: &RenderOutput, b: &RenderOutput) -> (f32, f32, f32) {
    let mut e = (0f32, 0f32, 0f32);
    for i in 0..a.alpha.len() {
        for c in 0..3 {
            e.0 = e.0.max((a.rgb[i][c] - b.rgb[i][c]).abs());
        }
        e.1 = e.1.max((a.alpha[i] - b.alpha[i]).abs());
        e.2 = e.2.max((a.depth[i] - b.depth[i]).abs());
    }
    e
}

fn check_forward(g: &Gaussians, cam: &Camera, o: &RenderOptions, label: &str) -> RenderOutput {
    let gpu = renderer().render(g, cam, o).unwrap();
    let cpu = cpu::render(g, cam, o).unwrap();
    let (ec, ea, ed) = max_abs_diff(&gpu, &cpu);
    let covered = cpu.alpha.iter().filter(|&&a| a > 0.01).count();
    eprintln!("{label}: max |gpu - cpu| rgb {ec:.2e} alpha {ea:.2e} depth-sum {ed:.2e}; {covered}/{} pixels covered", cpu.alpha.len());
    assert!(covered > cpu.alpha.len() / 4, "{label}: scene covers too little of the image to test anything");
    assert!(ec <= 1e-5 && ea <= 1e-5, "{label}: forward differs: rgb {ec} alpha {ea}");
    // The depth sum is z-weighted (z up to 6): hold it to the same relative precision.
    assert!(ed <= 1e-5 * 8.0, "{label}: depth differs by {ed}");
    gpu
}

/// Max over elements of |a - b| / (|b| + floor * max|b|) within a gradient group: relative error, with an
/// absolute floor for entries that are tiny compared with the group (f32 accumulation over many pixels
/// leaves those with cancellation noise; the CPU reference in f32 shows the same noise against f64).
fn grad_rel_err(a: &[f32], b: &[f32], floor: f32) -> f32 {
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
    a.iter().zip(b).map(|(x, y)| (x - y).abs() / (y.abs() + floor * scale + 1e-20)).fold(0f32, f32::max)
}

/// ||a - b|| / ||b||.
fn norm_rel_err(a: &[f32], b: &[f32]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (d / n).sqrt()
}

fn flat<const K: usize>(v: &[[f32; K]]) -> Vec<f32> {
    v.iter().flatten().copied().collect()
}

fn check_backward(g: &Gaussians, cam: &Camera, o: &RenderOptions, seed: u64, label: &str) {
    let mut rng = Rng::new(seed ^ 0xabc);
    let go = out_grads::<f32>(&mut rng, (cam.width * cam.height) as usize);
    let (_, gg) = renderer().render_backward(g, cam, o, &go).unwrap();
    // The oracle runs in f64 so that its own rounding does not count against the GPU.
    let go64 = splat_wgpu::OutputGradsOf::<f64> {
        rgb: go.rgb.iter().map(|v| v.map(|x| x as f64)).collect(),
        alpha: go.alpha.iter().map(|&x| x as f64).collect(),
        depth: go.depth.iter().map(|&x| x as f64).collect(),
    };
    let (_, c64) = cpu::render_backward(&g.cast::<f64>(), &cam.cast::<f64>(), o, &go64).unwrap();
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let f3 = |v: &[[f64; 3]]| v.iter().flatten().map(|&x| x as f32).collect::<Vec<f32>>();
    let cg = Gradients {
        means: c64.means.iter().map(|v| v.map(|x| x as f32)).collect(),
        quats_wxyz: c64.quats_wxyz.iter().map(|v| v.map(|x| x as f32)).collect(),
        scales: c64.scales.iter().map(|v| v.map(|x| x as f32)).collect(),
        opacities: f(&c64.opacities),
        sh: c64.sh.iter().map(|v| v.map(|x| x as f32)).collect(),
        w2c: c64.w2c.map(|r| r.map(|x| x as f32)),
    };
    let _ = f3;
    let (_, c32) = cpu::render_backward(g, cam, o, &go).unwrap();
    let groups: [(&str, Vec<f32>, Vec<f32>, Vec<f32>); 6] = [
        ("means", flat(&gg.means), flat(&cg.means), flat(&c32.means)),
        ("quats", flat(&gg.quats_wxyz), flat(&cg.quats_wxyz), flat(&c32.quats_wxyz)),
        ("scales", flat(&gg.scales), flat(&cg.scales), flat(&c32.scales)),
        ("opacities", gg.opacities.clone(), cg.opacities.clone(), c32.opacities.clone()),
        ("sh", flat(&gg.sh), flat(&cg.sh), flat(&c32.sh)),
        ("w2c", flat(&gg.w2c[..3]), flat(&cg.w2c[..3]), flat(&c32.w2c[..3])),
    ];
    for (name, a, b, c) in &groups {
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{label}: {name} gradients are all zero");
        let e = grad_rel_err(a, b, 1e-2);
        let e_tight = grad_rel_err(a, b, 1e-3);
        let e32 = grad_rel_err(c, b, 1e-3);
        let en = norm_rel_err(a, b);
        eprintln!(
            "{label}: {name:<9} max rel err {e:.2e} (floor 1e-3: {e_tight:.2e}; CPU f32 vs f64 floor 1e-3: {e32:.2e}), norm rel {en:.2e}, max |grad| {scale:.3e}"
        );
        assert!(en <= 1e-5, "{label}: {name} gradients differ (norm rel {en})");
        assert!(e <= 1e-4, "{label}: {name} gradients differ (rel {e})");
    }
    let _: &Gradients = &gg;
}

fn scene_for(seed: u64, n: usize, degree: u32, w: u32, h: u32, max_op: f32) -> (Gaussians, Camera) {
    let mut rng = Rng::new(seed);
    let cam = camera(&mut rng, w, h);
    (scene(&mut rng, n, degree, max_op, true), cam)
}

#[test]
fn forward_matches_cpu_reference() {
    for (seed, deg, aa) in [(11u64, 3u32, false), (12, 0, true), (13, 1, false)] {
        let (g, cam) = scene_for(seed, 300, deg, 97, 71, 1.0);
        let o = RenderOptions { background: [0.1, 0.3, 0.7], antialiased: aa, ..Default::default() };
        check_forward(&g, &cam, &o, &format!("seed {seed} deg {deg} aa {aa}"));
    }
}

#[test]
fn backward_matches_cpu_reference() {
    for (seed, deg, aa) in [(21u64, 3u32, false), (22, 1, true)] {
        let (g, cam) = scene_for(seed, 200, deg, 80, 56, 1.0);
        let o = RenderOptions { background: [0.6, 0.2, 0.4], antialiased: aa, ..Default::default() };
        check_backward(&g, &cam, &o, seed, &format!("seed {seed} deg {deg} aa {aa}"));
    }
}

/// Dense scenes: tile lists longer than one batch of 256 (forward) and many batches of 32 (backward), pixels
/// that reach the transmittance stop, and whole tiles that finish early.
#[test]
fn dense_scene_multi_batch_and_early_stop() {
    let (g, cam) = scene_for(31, 3000, 1, 64, 48, 1.0);
    let o = RenderOptions { background: [0.9, 0.1, 0.5], ..Default::default() };
    let out = check_forward(&g, &cam, &o, "dense");
    let saturated = out.alpha.iter().filter(|&&a| a > 0.999).count();
    eprintln!("dense: {saturated} pixels with alpha > 0.999 (transmittance stop)");
    assert!(saturated > 100, "the dense scene should saturate many pixels");
    let proj = cpu::project_all(&g, &cam, &o).unwrap();
    let bins = cpu::raster::bin(&proj, cam.width, cam.height, &o);
    let longest = bins.lists.iter().map(|l| l.len()).max().unwrap();
    eprintln!("dense: longest tile list {longest}");
    assert!(longest > 512, "tile lists must span several batches");
    check_backward(&g, &cam, &o, 31, "dense");
}

/// The ellipse-tile test only drops pairs that cannot contribute: binning every Gaussian into every tile of its
/// bounding rectangle gives the same image, bit for bit, and the test does drop pairs.
#[test]
fn tile_culling_is_conservative() {
    for (seed, aa) in [(41u64, false), (42, true)] {
        let (g, cam) = scene_for(seed, 800, 2, 90, 70, 1.0);
        let o = RenderOptions { antialiased: aa, background: [0.2, 0.4, 0.6], ..Default::default() };
        let proj = cpu::project_all(&g, &cam, &o).unwrap();
        let culled = cpu::raster::bin(&proj, cam.width, cam.height, &o);
        let mut full = cpu::raster::Bins { tiles_x: culled.tiles_x, tiles_y: culled.tiles_y, lists: vec![Vec::new(); culled.lists.len()] };
        let mut order: Vec<u32> = (0..proj.len() as u32).filter(|&i| proj[i as usize].valid).collect();
        order.sort_by_key(|&i| (proj[i as usize].depth.to_bits(), i));
        for &i in &order {
            let r = proj[i as usize].tile_rect;
            for ty in r[2]..r[3] {
                for tx in r[0]..r[1] {
                    full.lists[(ty * full.tiles_x + tx) as usize].push(i);
                }
            }
        }
        let (a, _) = cpu::raster::composite(&proj, &culled, cam.width, cam.height, &o);
        let (b, _) = cpu::raster::composite(&proj, &full, cam.width, cam.height, &o);
        let n_culled: usize = culled.lists.iter().map(|l| l.len()).sum();
        let n_full: usize = full.lists.iter().map(|l| l.len()).sum();
        eprintln!("seed {seed}: ellipse-tile test keeps {n_culled} of {n_full} tile pairs");
        assert!(n_culled < n_full, "nothing was culled");
        assert!(a.rgb == b.rgb && a.alpha == b.alpha && a.depth == b.depth, "culling changed the image");
    }
}

/// A render of the same sizes as the previous one allocates no storage buffer, and the reused buffers give what
/// fresh ones gave, forward and backward, bit for bit (the backward has no float atomics).
#[test]
fn repeated_renders_reuse_their_buffers() {
    let r = Renderer::new().expect("a wgpu adapter (install mesa-vulkan-drivers for lavapipe)");
    let mut rng = Rng::new(77);
    let cam = camera(&mut rng, 61, 47);
    let g = scene(&mut rng, 300, 1, 0.9, false);
    let go = out_grads::<f32>(&mut rng, 61 * 47);
    let o = RenderOptions::default();
    let (out1, grads1) = r.render_backward(&g, &cam, &o, &go).unwrap();
    let after_first = r.buffer_allocations();
    assert!(after_first > 0);
    let (out2, grads2) = r.render_backward(&g, &cam, &o, &go).unwrap();
    assert_eq!(r.buffer_allocations(), after_first, "the second render of the same scene allocated storage buffers");
    assert_eq!(out1.rgb, out2.rgb);
    assert_eq!(out1.alpha, out2.alpha);
    assert_same_bits(&grads1, &grads2, "second render");
    // a forward-only render in between, then the backward again: still the fresh result
    r.render(&g, &cam, &o).unwrap();
    let (_, grads3) = r.render_backward(&g, &cam, &o, &go).unwrap();
    assert_same_bits(&grads1, &grads3, "after a forward-only render");
}

/// The backward is bit-deterministic: a dense scene (long tile lists, many tiles and batches adding into the
/// same Gaussians, where float atomics used to reorder the sums from run to run) gives the same bits every
/// time, from the one-call path and from one kept forward backpropagated several times.
#[test]
fn backward_is_bit_deterministic() {
    let r = renderer();
    let (g, cam) = scene_for(31, 3000, 1, 64, 48, 1.0);
    let mut rng = Rng::new(131);
    let go = out_grads::<f32>(&mut rng, (cam.width * cam.height) as usize);
    let o = RenderOptions { background: [0.9, 0.1, 0.5], ..Default::default() };
    let (_, first) = r.render_backward(&g, &cam, &o, &go).unwrap();
    assert!(first.means.iter().flatten().any(|&v| v != 0.0), "the backward gave no gradient");
    for run in 1..6 {
        let (_, again) = r.render_backward(&g, &cam, &o, &go).unwrap();
        assert_same_bits(&first, &again, &format!("render_backward run {run}"));
    }
    let (_, kept) = r.render_keep(&g, &cam, &o).unwrap();
    for run in 0..3 {
        let again = r.backward(&kept, &go).unwrap();
        assert_same_bits(&first, &again, &format!("kept backward run {run}"));
    }
}

/// A kept forward's backward (the forward is not run again) equals the one-call forward+backward.
#[test]
fn kept_forward_backward_equals_the_one_call_backward() {
    let r = renderer();
    let mut rng = Rng::new(78);
    let cam = camera(&mut rng, 53, 41);
    let g = scene(&mut rng, 250, 2, 0.95, false);
    let go = out_grads::<f32>(&mut rng, 53 * 41);
    let o = RenderOptions::default();
    let (out_a, grads_a) = r.render_backward(&g, &cam, &o, &go).unwrap();
    let (out_b, kept) = r.render_keep(&g, &cam, &o).unwrap();
    // other renders in between must not disturb the kept state
    r.render(&scene(&mut rng, 250, 2, 0.95, false), &cam, &o).unwrap();
    let grads_b = r.backward(&kept, &go).unwrap();
    assert_eq!(out_a.rgb, out_b.rgb);
    // the same bands and the same fixed summation order: the same bits
    assert_same_bits(&grads_b, &grads_a, "kept vs one-call backward");
    let (cpu_out, cpu) = cpu::render_backward(&g, &cam, &o, &go).unwrap();
    assert!(max_abs_diff(&out_b, &cpu_out).0 < 1e-5);
    for (name, a, b) in [("kept", &grads_b, &grads_a), ("cpu", &cpu, &grads_b)] {
        let scale = a.means.iter().flatten().fold(0f32, |m, v| m.max(v.abs()));
        let d = a.means.iter().flatten().zip(b.means.iter().flatten()).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(d <= 1e-3 * scale, "{name}: mean gradients differ by {d} (scale {scale})");
    }
}
