//! The Middlebury Motorcycle scene (fixtures/motorcycle, half resolution, made by
//! scripts/make_motorcycle_fixture.py): one Gaussian per `block x block` pixels of the left photo at its
//! ground-truth depth. Shared by tests/motorcycle.rs and examples/raster_bench.rs (`#[path]` module).
#![allow(dead_code)]
use serde_json::Value;
use splat_wgpu::{Camera, Gaussians, SH_C0};

pub struct Fixture {
    pub lw: usize,
    pub rw: usize,
    pub h: usize,
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    pub depth_mm: Vec<u16>,
    pub meta: Value,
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

pub fn load() -> Fixture {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/motorcycle/");
    let meta: Value = serde_json::from_slice(&std::fs::read(format!("{dir}meta.json")).unwrap()).unwrap();
    let (lw, h, left) = png(&format!("{dir}left.png"));
    let (rw, rh, right) = png(&format!("{dir}right.png"));
    let (dw, dh, d) = png(&format!("{dir}left_depth_mm.png"));
    assert!(rh == h && dw == lw && dh == h && left.len() == lw * h * 3 && right.len() == rw * h * 3 && d.len() == lw * h * 2);
    let depth_mm = d.chunks(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect();
    Fixture { lw, rw, h, left, right, depth_mm, meta }
}

/// The fixture's camera (half resolution); `scale` 2 gives the original 741x500 photos' camera (pixel
/// centres at +0.5, so the principal point scales with the focal length).
pub fn camera_scaled(f: &Fixture, right: bool, scale: u32) -> Camera {
    let m = &f.meta;
    let g = |k: &str| m[k].as_f64().unwrap() as f32;
    let s = scale as f32;
    let tx = if right { -g("baseline_m") } else { 0.0 };
    // The half-resolution fixture dropped the odd last column of the 741-pixel-wide originals.
    let width = if scale == 2 { 741 } else { scale * if right { f.rw } else { f.lw } as u32 };
    Camera {
        w2c: [[1.0, 0.0, 0.0, tx], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        fx: s * g("fx"),
        fy: s * g("fy"),
        cx: s * if right { g("cx_right") } else { g("cx_left") },
        cy: s * g("cy"),
        width,
        height: scale * f.h as u32,
    }
}

pub fn camera(f: &Fixture, right: bool) -> Camera {
    camera_scaled(f, right, 1)
}

/// Block depths (mean of the known pixels of each block; 0 = unknown), with the unknown blocks filled from
/// their farthest known neighbour, repeatedly: Middlebury's holes are mostly occlusions, i.e. background.
fn block_depths(f: &Fixture, block: usize) -> (usize, usize, Vec<f32>) {
    let (bw, bh) = (f.lw / block, f.h / block);
    let mut d = vec![0f32; bw * bh];
    for by in 0..bh {
        for bx in 0..bw {
            let (mut z, mut n) = (0.0, 0);
            for dy in 0..block {
                for dx in 0..block {
                    let v = f.depth_mm[(block * by + dy) * f.lw + block * bx + dx];
                    if v > 0 {
                        z += v as f32 / 1000.0;
                        n += 1;
                    }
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

/// One Gaussian per `block x block` pixels (of the half-resolution left camera `cam`): at the block centre and
/// depth, with the block's mean colour, a disc facing the camera whose standard deviation is 0.45 block
/// (0.9 pixel for 2x2 blocks: best of 0.8 / 0.9 / 1.0 / 1.3).
pub fn splat_blocks(f: &Fixture, cam: &Camera, block: usize) -> Gaussians {
    let (bw, bh, depth) = block_depths(f, block);
    let mut g = Gaussians { sh_degree: 0, ..Default::default() };
    let b = block as f32;
    for by in 0..bh {
        for bx in 0..bw {
            let mut rgb = [0.0f32; 3];
            for dy in 0..block {
                for dx in 0..block {
                    let i = (block * by + dy) * f.lw + block * bx + dx;
                    for c in 0..3 {
                        rgb[c] += f.left[3 * i + c] as f32 / 255.0 / (block * block) as f32;
                    }
                }
            }
            let z = depth[by * bw + bx];
            let (u, v) = (b * (bx as f32 + 0.5), b * (by as f32 + 0.5));
            g.means.push([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z]);
            let s = 0.45 * b * z / cam.fx;
            g.scales.push([s, s, 0.1 * s]);
            g.quats_wxyz.push([1.0, 0.0, 0.0, 0.0]);
            g.opacities.push(0.98);
            g.sh.push(rgb.map(|c| ((c - 0.5) as f64 / SH_C0) as f32));
        }
    }
    g
}

/// The real-data test's scene: 2x2 blocks of the half-resolution photo (23k Gaussians).
pub fn splat(f: &Fixture, cam: &Camera) -> Gaussians {
    splat_blocks(f, cam, 2)
}
