//! Real data: a splat built from the Middlebury Motorcycle left photo and its ground-truth depth (one
//! Gaussian per 2x2 block), rendered from the right camera, must reproduce the right photo (PSNR > 20 dB).
//! Fixture: fixtures/motorcycle (half resolution, made by scripts/make_motorcycle_fixture.py). Unknown depth
//! is filled from the farthest known neighbour and unseen pixels get the left photo's mean colour.
use serde_json::Value;
use splat_wgpu::{Camera, Gaussians, RenderOptions, RenderOutput, Renderer, SH_C0};

struct Fixture {
    lw: usize,
    rw: usize,
    h: usize,
    left: Vec<u8>,
    right: Vec<u8>,
    depth_mm: Vec<u16>,
    meta: Value,
}

/// Decodes a PNG to (width, height, bytes); 16-bit samples come back big-endian as PNG stores them.
fn png(path: &str) -> (usize, usize, Vec<u8>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap_or_else(|e| panic!("{path}: {e}")));
    let mut reader = png::Decoder::new(file).read_info().unwrap_or_else(|e| panic!("{path}: {e}"));
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap_or_else(|e| panic!("{path}: {e}"));
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}

fn load() -> Fixture {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/motorcycle/");
    let meta: Value = serde_json::from_slice(&std::fs::read(format!("{dir}meta.json")).unwrap()).unwrap();
    let (lw, h, left) = png(&format!("{dir}left.png"));
    let (rw, rh, right) = png(&format!("{dir}right.png"));
    let (dw, dh, d) = png(&format!("{dir}left_depth_mm.png"));
    assert!(rh == h && dw == lw && dh == h && left.len() == lw * h * 3 && right.len() == rw * h * 3 && d.len() == lw * h * 2);
    let depth_mm = d.chunks(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect();
    Fixture { lw, rw, h, left, right, depth_mm, meta }
}

fn camera(f: &Fixture, right: bool) -> Camera {
    let m = &f.meta;
    let g = |k: &str| m[k].as_f64().unwrap() as f32;
    let tx = if right { -g("baseline_m") } else { 0.0 };
    Camera {
        w2c: [[1.0, 0.0, 0.0, tx], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        fx: g("fx"),
        fy: g("fy"),
        cx: if right { g("cx_right") } else { g("cx_left") },
        cy: g("cy"),
        width: if right { f.rw } else { f.lw } as u32,
        height: f.h as u32,
    }
}

/// Block depths (mean of the known pixels of each 2x2 block; 0 = unknown), with the unknown blocks filled from
/// their farthest known neighbour, repeatedly: Middlebury's holes are mostly occlusions, i.e. background.
fn block_depths(f: &Fixture) -> (usize, usize, Vec<f32>) {
    let (bw, bh) = (f.lw / 2, f.h / 2);
    let mut d = vec![0f32; bw * bh];
    for by in 0..bh {
        for bx in 0..bw {
            let (mut z, mut n) = (0.0, 0);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let v = f.depth_mm[(2 * by + dy) * f.lw + 2 * bx + dx];
                if v > 0 {
                    z += v as f32 / 1000.0;
                    n += 1;
                }
            }
            if n > 0 {
                d[by * bw + bx] = z / n as f32;
            }
        }
    }
    while d.contains(&0.0) {
        let prev = d.clone();
        for by in 0..bh {
            for bx in 0..bw {
                if prev[by * bw + bx] > 0.0 {
                    continue;
                }
                let mut far = 0f32;
                for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (x, y) = (bx as i64 + dx, by as i64 + dy);
                    if x >= 0 && y >= 0 && (x as usize) < bw && (y as usize) < bh {
                        far = far.max(prev[y as usize * bw + x as usize]);
                    }
                }
                d[by * bw + bx] = far;
            }
        }
    }
    (bw, bh, d)
}

/// One Gaussian per 2x2 block: at the block centre and depth, with the block's mean colour, a disc facing
/// the camera whose standard deviation is 0.9 pixel at that depth (best of 0.8 / 0.9 / 1.0 / 1.3).
fn splat(f: &Fixture, cam: &Camera) -> Gaussians {
    let (bw, bh, depth) = block_depths(f);
    let mut g = Gaussians { sh_degree: 0, ..Default::default() };
    for by in 0..bh {
        for bx in 0..bw {
            let mut rgb = [0.0f32; 3];
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let i = (2 * by + dy) * f.lw + 2 * bx + dx;
                for c in 0..3 {
                    rgb[c] += f.left[3 * i + c] as f32 / 255.0 / 4.0;
                }
            }
            let z = depth[by * bw + bx];
            let (u, v) = (2.0 * bx as f32 + 1.0, 2.0 * by as f32 + 1.0);
            g.means.push([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z]);
            let s = 0.9 * z / cam.fx;
            g.scales.push([s, s, 0.1 * s]);
            g.quats_wxyz.push([1.0, 0.0, 0.0, 0.0]);
            g.opacities.push(0.98);
            g.sh.push(rgb.map(|c| ((c - 0.5) as f64 / SH_C0) as f32));
        }
    }
    g
}

fn psnr(out: &RenderOutput, photo: &[u8]) -> f64 {
    let mut se = 0.0f64;
    for (i, p) in out.rgb.iter().enumerate() {
        for c in 0..3 {
            let d = p[c].clamp(0.0, 1.0) as f64 - photo[3 * i + c] as f64 / 255.0;
            se += d * d;
        }
    }
    10.0 * (1.0 / (se / (out.rgb.len() * 3) as f64)).log10()
}

#[test]
fn left_splat_reproduces_the_right_photo() {
    let f = load();
    let left_cam = camera(&f, false);
    let right_cam = camera(&f, true);
    let g = splat(&f, &left_cam);
    let r = Renderer::new().unwrap();
    // Background: the left photo's mean colour (what a viewer would fill unseen regions with).
    let mut mean = [0f64; 3];
    for p in f.left.chunks(3) {
        for c in 0..3 {
            mean[c] += p[c] as f64 / 255.0 / (f.lw * f.h) as f64;
        }
    }
    let o = RenderOptions { background: mean.map(|v| v as f32), ..Default::default() };
    let left = r.render(&g, &left_cam, &o).unwrap();
    let right = r.render(&g, &right_cam, &o).unwrap();
    let (p_left, p_right) = (psnr(&left, &f.left), psnr(&right, &f.right));
    // The same real scene through the CPU reference.
    let c = splat_wgpu::cpu::render(&g, &right_cam, &o).unwrap();
    let e = c.rgb.iter().flatten().zip(right.rgb.iter().flatten()).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(e <= 1e-5, "GPU and CPU renders differ by {e}");
    // Baseline: the left photo (same crop window) compared with the right one, i.e. ignoring the camera motion.
    let mut as_out = RenderOutput { width: f.rw as u32, height: f.h as u32, ..Default::default() };
    for y in 0..f.h {
        for x in 0..f.rw {
            let i = 3 * (y * f.lw + x);
            as_out.rgb.push([0, 1, 2].map(|c| f.left[i + c] as f32 / 255.0));
        }
    }
    let p_naive = psnr(&as_out, &f.right);
    eprintln!("GPU vs CPU max {e:.1e}; {} Gaussians; PSNR left view {p_left:.2} dB, right view {p_right:.2} dB (left photo as the right one: {p_naive:.2} dB)", g.len());
    assert!(p_right > 20.0, "right-view PSNR {p_right:.2} dB");
    assert!(p_right > p_naive + 3.0, "rendering with the true pose should beat ignoring it");
    assert!(p_left > p_right);
}
