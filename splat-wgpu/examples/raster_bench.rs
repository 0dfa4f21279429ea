//! CPU rasterizer benchmark on the Motorcycle scene at its original 741x500: one Gaussian per pixel of the
//! half-resolution left photo (92,500 Gaussians, discs of 0.9 px std-dev at 741x500), rendered from the
//! right camera. Prints forward, backward and forward+backward times (best and median of the repeats) and
//! checks that 1 thread and `--threads` give bit-identical images and gradients.
//! `scripts/bench_gsplat_rules.py` times gsplat's rules in torch on the same scene.
//!
//! Run: `cargo run --release --example raster_bench -- [--threads 2] [--repeats 5] [--f64]`
#[path = "../tests/common/motorcycle.rs"]
mod motorcycle;
use splat_wgpu::{cpu, CameraOf, GaussiansOf, GradientsOf, OutputGradsOf, Real, RenderOptions, RenderOutputOf};
use std::time::Instant;

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// CPU seconds (user + system, all threads) this process has used, from /proc (Linux; 0 elsewhere): on a
/// contended machine wall time mostly measures the other jobs, CPU time does not.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name: utime and stime are the 12th and 13th, in 1/100 s.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let field = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (field(11) + field(12)) / 100.0
}

/// Best and median wall seconds and the median CPU seconds of `reps` runs of `f`.
fn time<R>(reps: usize, mut f: impl FnMut() -> R) -> (f64, f64, f64) {
    let mut ts: Vec<(f64, f64)> = (0..reps)
        .map(|_| {
            let (t, c) = (Instant::now(), cpu_seconds());
            std::hint::black_box(f());
            (t.elapsed().as_secs_f64(), cpu_seconds() - c)
        })
        .collect();
    let mut cpu: Vec<f64> = ts.iter().map(|t| t.1).collect();
    cpu.sort_by(|a, b| a.partial_cmp(b).unwrap());
    ts.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
    (ts[0].0, ts[ts.len() / 2].0, cpu[cpu.len() / 2])
}

fn bits<T: Real>(v: &[T]) -> Vec<u64> {
    v.iter().map(|x| x.to_f64().to_bits()).collect()
}

/// Every output and gradient value as bits, to compare runs exactly.
fn fingerprint<T: Real>(out: &RenderOutputOf<T>, gr: &GradientsOf<T>) -> Vec<u64> {
    let mut v = bits(out.rgb.as_flattened());
    v.extend(bits(&out.alpha));
    v.extend(bits(&out.depth));
    v.extend(bits(gr.means.as_flattened()));
    v.extend(bits(gr.quats_wxyz.as_flattened()));
    v.extend(bits(gr.scales.as_flattened()));
    v.extend(bits(&gr.opacities));
    v.extend(bits(gr.sh.as_flattened()));
    v.extend(bits(gr.w2c.as_flattened()));
    v
}

fn run<T: Real>(g: &GaussiansOf<T>, cam: &CameraOf<T>, target: &[[f32; 3]], threads: usize, reps: usize) -> anyhow::Result<()> {
    let o = RenderOptions::default();
    let npix = (cam.width * cam.height) as usize;
    // Gradient of 0.5 |render - photo|^2: a realistic, dense output gradient.
    let out = cpu::render(g, cam, &o)?;
    let mut go = OutputGradsOf::<T>::zeros(npix);
    for i in 0..npix {
        go.rgb[i] = [0, 1, 2].map(|c| out.rgb[i][c] - T::from_f64(target[i][c] as f64));
    }
    let pool = |n| rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
    let serial = pool(1).install(|| cpu::render_backward(g, cam, &o, &go))?;
    let par = pool(threads);
    par.install(|| -> anyhow::Result<()> {
        let proj = cpu::project_all(g, cam, &o)?;
        let bins = cpu::raster::bin(&proj, cam.width, cam.height, &o);
        let isect: usize = bins.lists.iter().map(|l| l.len()).sum();
        let visible = proj.iter().filter(|p| p.valid).count();
        println!("{} Gaussians ({visible} visible), {}x{}, {isect} tile intersections, {threads} threads", g.len(), cam.width, cam.height);
        let p = time(reps, || cpu::project_all(g, cam, &o).unwrap());
        let b = time(reps, || cpu::raster::bin(&proj, cam.width, cam.height, &o));
        let c = time(reps, || cpu::raster::composite(&proj, &bins, cam.width, cam.height, &o));
        let f = time(reps, || cpu::render(g, cam, &o).unwrap());
        let (_, state) = cpu::render_keep(g, cam, &o)?;
        let bw = time(reps, || cpu::backward(g, cam, &o, &state, &go).unwrap());
        let fb = time(reps, || cpu::render_backward(g, cam, &o, &go).unwrap());
        println!("| stage | best s | median s | median CPU s (all threads) |\n|---|---|---|---|");
        for (name, (best, med, cpu)) in [("project", p), ("bin + depth sort", b), ("composite", c), ("forward", f), ("backward (kept state)", bw), ("forward+backward", fb)] {
            println!("| {name} | {best:.4} | {med:.4} | {cpu:.2} |");
        }
        let (o2, g2) = cpu::render_backward(g, cam, &o, &go)?;
        let same = fingerprint(&serial.0, &serial.1) == fingerprint(&o2, &g2);
        println!("1 thread vs {threads} threads: images and gradients bit-identical: {same}");
        anyhow::ensure!(same, "the parallel result differs from the 1-thread result");
        Ok(())
    })
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let threads = arg(&args, "--threads", 2usize);
    let reps = arg(&args, "--repeats", 5usize);
    let f = motorcycle::load();
    let half_left = motorcycle::camera(&f, false);
    let g = motorcycle::splat_blocks(&f, &half_left, 1);
    let cam = motorcycle::camera_scaled(&f, true, 2);
    // The right photo, nearest-upsampled to 741x500 (the last column repeats the half-resolution edge).
    let mut target = Vec::with_capacity((cam.width * cam.height) as usize);
    for y in 0..cam.height as usize {
        for x in 0..cam.width as usize {
            let i = 3 * ((y / 2) * f.rw + (x / 2).min(f.rw - 1));
            target.push([0, 1, 2].map(|c| f.right[i + c] as f32 / 255.0));
        }
    }
    if args.iter().any(|a| a == "--f64") {
        println!("f64");
        run(&g.cast::<f64>(), &cam.cast::<f64>(), &target, threads, reps)
    } else {
        println!("f32");
        run(&g, &cam, &target, threads, reps)
    }
}
