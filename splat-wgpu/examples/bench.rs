//! Benchmark: forward and forward+backward for 100k and 1M Gaussians at 1280x720 and 1920x1080, GPU (the
//! adapter at hand) against the CPU reference. Run: `cargo run -p splat-wgpu --example bench [--no-cpu] [N...]`.
use splat_wgpu::{cpu, Camera, Gaussians, OutputGrads, RenderOptions, Renderer};
use std::time::Instant;

struct Rng(u64);
impl Rng {
    fn uni(&mut self, lo: f32, hi: f32) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        lo + (hi - lo) * ((self.0 >> 40) as f32 / (1u64 << 24) as f32)
    }
}

/// A scene like a feed-forward reconstruction: splats filling the frustum between 2 and 10 m.
fn scene(n: usize, degree: u32) -> Gaussians {
    let mut r = Rng(0x1234_5678_9abc_def1);
    let k = ((degree + 1) * (degree + 1)) as usize;
    let mut g = Gaussians { sh_degree: degree, ..Default::default() };
    for _ in 0..n {
        let z = r.uni(2.0, 10.0);
        g.means.push([r.uni(-0.8, 0.8) * z, r.uni(-0.45, 0.45) * z, z]);
        let s = 0.004 * z * r.uni(0.5, 2.0);
        g.scales.push([s * r.uni(0.5, 1.5), s * r.uni(0.5, 1.5), s * r.uni(0.5, 1.5)]);
        g.quats_wxyz.push([r.uni(-1.0, 1.0), r.uni(-1.0, 1.0), r.uni(-1.0, 1.0), r.uni(-1.0, 1.0)]);
        g.opacities.push(r.uni(0.1, 0.9));
        for j in 0..k {
            let a = if j == 0 { 1.0 } else { 0.2 };
            g.sh.push([r.uni(-a, a), r.uni(-a, a), r.uni(-a, a)]);
        }
    }
    g
}

fn camera(w: u32, h: u32) -> Camera {
    let f = 0.6 * w as f32;
    Camera {
        w2c: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        fx: f,
        fy: f,
        cx: w as f32 / 2.0,
        cy: h as f32 / 2.0,
        width: w,
        height: h,
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let no_cpu = args.iter().any(|a| a == "--no-cpu");
    let ns: Vec<usize> = args.iter().filter_map(|a| a.parse().ok()).collect();
    let ns = if ns.is_empty() { vec![100_000, 1_000_000] } else { ns };
    let r = Renderer::new()?;
    println!("adapter: {} (native float atomics: {})", r.adapter_name(), r.native_float_atomics());
    let o = RenderOptions::default();
    // Warm-up: pipeline compilation and first allocations.
    r.render(&scene(1000, 3), &camera(128, 128), &o)?;
    println!("| N | resolution | path | forward s | fwd+bwd s | fwd Gaussians/s | fwd+bwd Gaussians/s | passes | intersections |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for &n in &ns {
        let g = scene(n, 3);
        for (w, h) in [(1280u32, 720u32), (1920, 1080)] {
            let cam = camera(w, h);
            let npix = (w * h) as usize;
            let mut go = OutputGrads::zeros(npix);
            for i in 0..npix {
                go.rgb[i] = [1.0, -0.5, 0.25];
                go.alpha[i] = 0.1;
            }
            let t = Instant::now();
            r.render(&g, &cam, &o)?;
            let tf = t.elapsed().as_secs_f64();
            let (passes, _, isect) = r.last_stats();
            let t = Instant::now();
            r.render_backward(&g, &cam, &o, &go)?;
            let tb = t.elapsed().as_secs_f64();
            println!("| {n} | {w}x{h} | GPU | {tf:.3} | {tb:.3} | {:.3e} | {:.3e} | {passes} | {isect} |", n as f64 / tf, n as f64 / tb);
            if !no_cpu {
                let t = Instant::now();
                cpu::render(&g, &cam, &o)?;
                let cf = t.elapsed().as_secs_f64();
                let t = Instant::now();
                cpu::render_backward(&g, &cam, &o, &go)?;
                let cb = t.elapsed().as_secs_f64();
                println!("| {n} | {w}x{h} | CPU reference (1 thread) | {cf:.3} | {cb:.3} | {:.3e} | {:.3e} | | |", n as f64 / cf, n as f64 / cb);
            }
        }
    }
    Ok(())
}
