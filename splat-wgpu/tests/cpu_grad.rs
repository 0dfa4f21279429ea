//! The CPU reference's analytic gradients against central finite differences (f64).
mod common;
use common::{camera, out_grads, scene, Rng};
use splat_wgpu::{cpu, CameraOf, GaussiansOf, OutputGradsOf, RenderOptions};

type G = GaussiansOf<f64>;
type C = CameraOf<f64>;

fn loss(g: &G, cam: &C, o: &RenderOptions, go: &OutputGradsOf<f64>) -> f64 {
    let out = cpu::render(g, cam, o).unwrap();
    let mut l = 0.0;
    for i in 0..out.alpha.len() {
        l += (0..3).map(|c| out.rgb[i][c] * go.rgb[i][c]).sum::<f64>() + out.alpha[i] * go.alpha[i] + out.depth[i] * go.depth[i];
    }
    l
}

/// One group of parameters: a name, how many scalars, a setter (adds `d` to scalar `j`) and the analytic value.
struct Group<'a> {
    name: &'static str,
    len: usize,
    add: Box<dyn Fn(&mut G, &mut C, usize, f64) + 'a>,
    analytic: Vec<f64>,
}

fn check(seed: u64, degree: u32, o: RenderOptions) {
    let mut rng = Rng::new(seed);
    let (w, h) = (40u32, 30u32);
    let cam = camera(&mut rng, w, h).cast::<f64>();
    let g = scene(&mut rng, 24, degree, 0.9, true).cast::<f64>();
    let go = out_grads::<f64>(&mut rng, (w * h) as usize);
    let (_, gr) = cpu::render_backward(&g, &cam, &o, &go).unwrap();
    let n = g.len();
    let k = g.num_sh();
    let flat3 = |v: &Vec<[f64; 3]>| v.iter().flatten().copied().collect::<Vec<_>>();
    let groups = vec![
        Group { name: "means", len: n * 3, add: Box::new(|g: &mut G, _: &mut C, j, d| g.means[j / 3][j % 3] += d), analytic: flat3(&gr.means) },
        Group { name: "quats", len: n * 4, add: Box::new(|g: &mut G, _: &mut C, j, d| g.quats_wxyz[j / 4][j % 4] += d), analytic: gr.quats_wxyz.iter().flatten().copied().collect() },
        Group { name: "scales", len: n * 3, add: Box::new(|g: &mut G, _: &mut C, j, d| g.scales[j / 3][j % 3] += d), analytic: flat3(&gr.scales) },
        Group { name: "opacities", len: n, add: Box::new(|g: &mut G, _: &mut C, j, d| g.opacities[j] += d), analytic: gr.opacities.clone() },
        Group { name: "sh", len: n * k * 3, add: Box::new(|g: &mut G, _: &mut C, j, d| g.sh[j / 3][j % 3] += d), analytic: flat3(&gr.sh) },
        Group { name: "w2c", len: 12, add: Box::new(|_: &mut G, c: &mut C, j, d| c.w2c[j / 4][j % 4] += d), analytic: gr.w2c[..3].iter().flatten().copied().collect() },
    ];
    let h_step = 1e-6;
    for grp in &groups {
        let mut fd = vec![0.0; grp.len];
        for (j, fdj) in fd.iter_mut().enumerate() {
            let (mut gp, mut cp) = (g.clone(), cam);
            (grp.add)(&mut gp, &mut cp, j, h_step);
            let (mut gm, mut cm) = (g.clone(), cam);
            (grp.add)(&mut gm, &mut cm, j, -h_step);
            let lp = loss(&gp, &cp, &o, &go);
            let lm = loss(&gm, &cm, &o, &go);
            // Perturbing a NaN/Inf parameter of a culled Gaussian gives NaN: its analytic gradient must be 0.
            *fdj = if lp.is_finite() && lm.is_finite() { (lp - lm) / (2.0 * h_step) } else { 0.0 };
        }
        let scale = fd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 1e-6, "{}: all finite differences vanish, the scene tests nothing", grp.name);
        let mut worst = 0.0f64;
        for j in 0..grp.len {
            let a = grp.analytic[j];
            assert!(a.is_finite(), "{}[{}] analytic gradient is not finite", grp.name, j);
            let err = (a - fd[j]).abs() / (fd[j].abs() + 1e-3 * scale);
            worst = worst.max(err);
            assert!(err < 1e-4, "{}[{}]: analytic {} vs finite difference {} (group max {})", grp.name, j, a, fd[j], scale);
        }
        eprintln!("seed {seed} deg {degree} aa {}: {:<9} max rel err {:.2e} (max |grad| {:.3e})", o.antialiased, grp.name, worst, scale);
    }
}

#[test]
fn gradients_match_finite_differences_sh3() {
    check(1, 3, RenderOptions { background: [0.2, 0.5, 0.9], ..Default::default() });
}

#[test]
fn gradients_match_finite_differences_sh1_antialiased() {
    check(2, 1, RenderOptions { antialiased: true, background: [1.0, 0.0, 0.3], ..Default::default() });
}

#[test]
fn gradients_match_finite_differences_sh0_second_scene() {
    check(3, 0, RenderOptions::default());
}

/// The 6-dof pose gradient against finite differences of left-multiplied perturbations, and the expected-depth
/// chain rule against finite differences of a loss on `depth / alpha`.
#[test]
fn pose_tangent_and_expected_depth_gradients() {
    let mut rng = Rng::new(8);
    let (w, h) = (32u32, 24u32);
    let cam = camera(&mut rng, w, h).cast::<f64>();
    let g = scene(&mut rng, 20, 2, 0.9, false).cast::<f64>();
    let o = RenderOptions::default();
    let npix = (w * h) as usize;
    let go = out_grads::<f64>(&mut rng, npix);
    let wd: Vec<f64> = (0..npix).map(|_| rng.uni(-1.0, 1.0) as f64).collect();
    // Loss = sum(go * outputs) + sum(wd * expected depth).
    let loss_ed = |g: &G, c: &C| {
        let out = cpu::render(g, c, &o).unwrap();
        let ed = out.expected_depth();
        loss(g, c, &o, &go) + ed.iter().zip(&wd).map(|(a, b)| a * b).sum::<f64>()
    };
    let out = cpu::render(&g, &cam, &o).unwrap();
    let mut go2 = go.clone();
    go2.add_expected_depth_grad(&out, &wd);
    let (_, gr) = cpu::render_backward(&g, &cam, &o, &go2).unwrap();
    let tangent = gr.w2c_tangent(&cam);
    let eps = 1e-6;
    for k in 0..6 {
        // Generator A_k: rho (k < 3) or omega (k >= 3), d w2c = A w2c.
        let mut a = [[0.0f64; 4]; 4];
        match k {
            0..=2 => a[k][3] = 1.0,
            3 => { a[1][2] = -1.0; a[2][1] = 1.0; }
            4 => { a[0][2] = 1.0; a[2][0] = -1.0; }
            _ => { a[0][1] = -1.0; a[1][0] = 1.0; }
        }
        let moved = |s: f64| {
            let mut c = cam;
            for i in 0..3 {
                for j in 0..4 {
                    let mut v = cam.w2c[i][j];
                    for m in 0..4 {
                        let row_m = if m == 3 { [0.0, 0.0, 0.0, 1.0] } else { cam.w2c[m] };
                        v += s * a[i][m] * row_m[j];
                    }
                    c.w2c[i][j] = v;
                }
            }
            c
        };
        let fd = (loss_ed(&g, &moved(eps)) - loss_ed(&g, &moved(-eps))) / (2.0 * eps);
        let err = (tangent[k] - fd).abs() / (fd.abs() + 1e-3);
        eprintln!("pose tangent {k}: analytic {:.6e} fd {:.6e} rel {err:.1e}", tangent[k], fd);
        assert!(err < 1e-5, "tangent {k}: {} vs {fd}", tangent[k]);
    }
    // Expected depth through the means.
    let mut worst = 0f64;
    for i in 0..g.len() {
        for a in 0..3 {
            let mut gp = g.clone();
            gp.means[i][a] += eps;
            let mut gm = g.clone();
            gm.means[i][a] -= eps;
            let fd = (loss_ed(&gp, &cam) - loss_ed(&gm, &cam)) / (2.0 * eps);
            let err = (gr.means[i][a] - fd).abs() / (fd.abs() + 1e-3);
            worst = worst.max(err);
            assert!(err < 1e-4, "mean {i}.{a}: {} vs {fd}", gr.means[i][a]);
        }
    }
    eprintln!("expected-depth loss, means: max rel err {worst:.1e}");
}
