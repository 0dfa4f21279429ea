//! Real data: a splat built from the Middlebury Motorcycle left photo and its ground-truth depth (one
//! Gaussian per 2x2 block), rendered from the right camera, must reproduce the right photo (PSNR > 20 dB).
//! Fixture: fixtures/motorcycle (half resolution, made by scripts/make_motorcycle_fixture.py). Unknown depth
//! is filled from the farthest known neighbour and unseen pixels get the left photo's mean colour.
#[path = "common/motorcycle.rs"]
mod motorcycle;
use motorcycle::{camera, load, splat};
use splat_wgpu::{RenderOptions, RenderOutput, Renderer};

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
