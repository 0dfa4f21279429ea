//! Scenes with exact ground truth: a room of Gaussians whose walls and floor carry a real photo's colours, rendered
//! with splat-wgpu along a smooth camera path and written as `cameras.json` + PNG frames (a scene folder the
//! dataset reader takes), optionally also as nerfstudio `transforms.json` or a COLMAP text model, with the z-depth
//! of every pixel (the rendered surface's; the box it approximates is known analytically, `exact_depth`).
//! Deterministic from the seed.

/// The `synthesize` command: its clap arguments and the function that runs them.
pub mod cli;

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use nalgebra::{Matrix3, Matrix4, Vector3};
use rand::{rngs::StdRng, Rng, SeedableRng};
use splat_wgpu::{Camera, Gaussians, RenderOptions};

use crate::export::cameras::{CameraFile, CameraRecord};
use crate::export::write_atomically;

/// The camera path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraPath {
    /// walking into the room with a gentle sway
    Forward,
    /// circling the room's centre, facing it
    Orbit,
    /// a random smooth wander (sum of low-frequency sines)
    Drift,
    /// a closed figure-eight whose lobes touch at the room's centre: it returns to its start and passes the centre
    /// stretch twice, heading and looking the same way, so long sequences have loops to find
    Loop,
}

impl std::str::FromStr for CameraPath {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "forward" => Self::Forward,
            "orbit" => Self::Orbit,
            "drift" => Self::Drift,
            "loop" => Self::Loop,
            _ => anyhow::bail!("unknown camera path `{s}` (forward | orbit | drift | loop)"),
        })
    }
}

#[derive(Clone, Debug)]
pub struct SyntheticSpec {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub path: CameraPath,
    /// horizontal field of view in degrees
    pub fov_deg: f64,
    /// the photo whose colours texture the room
    pub texture: PathBuf,
    /// Gaussians along the room's width (the density of the walls)
    pub resolution: usize,
    pub seed: u64,
}

const SH_C0: f32 = 0.282_094_8;

/// The room: back wall (z = 4), floor (y = 1), side walls (x = ±2) and ceiling (y = −1.5), each a grid of opaque
/// isotropic Gaussians coloured by the photo (mirrored per surface so the walls differ).
pub fn room(texture: &image::RgbImage, resolution: usize) -> Gaussians {
    let mut g = Gaussians { means: vec![], quats_wxyz: vec![], scales: vec![], opacities: vec![], sh: vec![], sh_degree: 0 };
    let spacing = 4.0 / resolution as f32;
    let (tw, th) = (texture.width() as f32, texture.height() as f32);
    let mut surface = |origin: [f32; 3], u: [f32; 3], v: [f32; 3], nu: usize, nv: usize, flip: bool| {
        for i in 0..nu {
            for j in 0..nv {
                let (a, b) = ((i as f32 + 0.5) / nu as f32, (j as f32 + 0.5) / nv as f32);
                let p: [f32; 3] = std::array::from_fn(|k| origin[k] + a * u[k] + b * v[k]);
                let tx = if flip { 1.0 - a } else { a };
                let px = texture.get_pixel(((tx * tw) as u32).min(texture.width() - 1), ((b * th) as u32).min(texture.height() - 1));
                g.means.push(p);
                g.quats_wxyz.push([1.0, 0.0, 0.0, 0.0]);
                g.scales.push([spacing * 0.7; 3]);
                g.opacities.push(0.99);
                g.sh.push(std::array::from_fn(|c| (px[c] as f32 / 255.0 - 0.5) / SH_C0));
            }
        }
    };
    let n = resolution;
    surface([-2.0, -1.5, 4.0], [4.0, 0.0, 0.0], [0.0, 2.5, 0.0], n, n * 5 / 8, false); // back wall
    surface([-2.0, 1.0, -2.0], [4.0, 0.0, 0.0], [0.0, 0.0, 6.0], n, n * 3 / 2, true); // floor
    surface([-2.0, -1.5, -2.0], [0.0, 0.0, 6.0], [0.0, 2.5, 0.0], n * 3 / 2, n * 5 / 8, true); // left wall
    surface([2.0, -1.5, 4.0], [0.0, 0.0, -6.0], [0.0, 2.5, 0.0], n * 3 / 2, n * 5 / 8, false); // right wall
    surface([-2.0, -1.5, -2.0], [4.0, 0.0, 0.0], [0.0, 0.0, 6.0], n, n * 3 / 2, false); // ceiling
    g
}

/// World-to-camera of a camera at `eye` looking at `target` (OpenCV axes, world y down).
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>) -> Matrix4<f64> {
    let fwd = (target - eye).normalize();
    let right = Vector3::new(0.0, 1.0, 0.0).cross(&fwd).normalize();
    let right = if right.x.is_finite() { right } else { Vector3::x() };
    let down = fwd.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), fwd.transpose()]);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-r * eye));
    m
}

/// The w2c of frame `i` of `n` on `path`.
pub fn path_pose(path: CameraPath, i: usize, n: usize, rng_phases: &[f64; 6]) -> Matrix4<f64> {
    let t = if n > 1 { i as f64 / (n - 1) as f64 } else { 0.0 };
    match path {
        CameraPath::Forward => {
            let eye = Vector3::new(0.3 * (t * 6.0).sin(), 0.1 * (t * 4.0).sin(), -1.5 + 3.0 * t);
            look_at(eye, eye + Vector3::new(0.25 * (t * 3.0).sin(), 0.05, 2.0))
        }
        CameraPath::Orbit => {
            let a = std::f64::consts::PI * (0.6 * t - 0.3);
            let centre = Vector3::new(0.0, 0.0, 2.0);
            look_at(centre + Vector3::new(1.4 * a.sin(), -0.1, -3.0 * a.cos()), centre)
        }
        CameraPath::Drift => {
            let p = rng_phases;
            let eye = Vector3::new(0.8 * (2.0 * t + p[0]).sin(), 0.3 * (3.0 * t + p[1]).sin(), -0.5 + 1.0 * (1.5 * t + p[2]).sin());
            let look = Vector3::new(0.8 * (2.5 * t + p[3]).sin(), 0.2 * (2.0 * t + p[4]).sin(), 3.0 + 0.5 * (t + p[5]).sin());
            look_at(eye, look)
        }
        CameraPath::Loop => loop_pose(i, n),
    }
}

/// The loop path's plan-view curve at angle `th` (x, z), the eye height y, and its yaw: see the module notes.
fn loop_place(th: f64) -> Vector3<f64> {
    let (s, c) = th.sin_cos();
    Vector3::new(1.2 * s * s * s, -0.15 - 0.05 * c, 0.7 + 1.2 * (2.0 * th).sin() + 0.35 * s)
}

/// Segments of the arc-length table that spaces the frames evenly.
const LOOP_ARC_SEGMENTS: usize = 2048;

/// The loop path (frame i of n at t = i/n of the arc length, so it closes: frame n would be frame 0). Plan view (x
/// right, z towards the back wall): `x = 1.2 sin³θ`, `z = 0.7 + 1.2 sin 2θ + 0.35 sin θ`, a figure-eight whose lobes
/// touch tangentially at the centre, so both passes through the centre (t = 1/4, 3/4) head along +z side by side,
/// about 10 cm apart, for a tenth of the path each; `0.35 sin θ` keeps the lobes from mirroring each other (the side
/// walls carry the same texture). The gaze depends on the position only (yaw 25° × x/1.2, 5° down), so a revisited
/// place is seen the same way and no frame faces the room's open front.
pub fn loop_pose(i: usize, n: usize) -> Matrix4<f64> {
    let t = if n > 0 { (i % n) as f64 / n as f64 } else { 0.0 };
    // start at the right lobe's outer point (th = pi/2); invert the arc length, tabulated as chords
    let th0 = std::f64::consts::FRAC_PI_2;
    let step = std::f64::consts::TAU / LOOP_ARC_SEGMENTS as f64;
    let mut arc = Vec::with_capacity(LOOP_ARC_SEGMENTS + 1);
    arc.push(0.0);
    let mut prev = loop_place(th0);
    for k in 1..=LOOP_ARC_SEGMENTS {
        let p = loop_place(th0 + k as f64 * step);
        arc.push(arc[k - 1] + ((p.x - prev.x).powi(2) + (p.z - prev.z).powi(2)).sqrt());
        prev = p;
    }
    let s = t * arc[LOOP_ARC_SEGMENTS];
    let k = arc.partition_point(|&a| a <= s).clamp(1, LOOP_ARC_SEGMENTS);
    let th = th0 + step * ((k - 1) as f64 + (s - arc[k - 1]) / (arc[k] - arc[k - 1]));
    let eye = loop_place(th);
    let (yaw, pitch) = ((25f64 * eye.x / 1.2).to_radians(), 5f64.to_radians());
    look_at(eye, eye + Vector3::new(yaw.sin() * pitch.cos(), pitch.sin(), yaw.cos() * pitch.cos()))
}

/// On-disk layout of a generated scene (`cameras.json` is always written: it is the ground truth `eval` reads).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// frames + cameras.json in the scene folder
    CamerasJson,
    /// frames + transforms.json (c2w in OpenGL axes) in the scene folder
    Transforms,
    /// frames in `images/`, COLMAP text model in `sparse/0/`
    Colmap,
}

impl std::str::FromStr for Layout {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "cameras" => Self::CamerasJson,
            "transforms" => Self::Transforms,
            "colmap" => Self::Colmap,
            _ => anyhow::bail!("unknown layout `{s}` (cameras | transforms | colmap)"),
        })
    }
}

/// The room's box: x in [-2, 2], y in [-1.5, 1] (y down: the floor is y = 1), z in [-2, 4].
const ROOM_MIN: [f64; 3] = [-2.0, -1.5, -2.0];
const ROOM_MAX: [f64; 3] = [2.0, 1.0, 4.0];

/// Exact z-depth (camera z of the first surface hit) of every pixel centre, row-major, for a camera inside the room:
/// the ray leaves the box through the plane with the smallest positive exit distance. The box's open front (z = −2)
/// has no surface and gives 0.
pub fn exact_depth(w2c: &Matrix4<f64>, fx: f64, fy: f64, cx: f64, cy: f64, width: usize, height: usize) -> Vec<f32> {
    let r = w2c.fixed_view::<3, 3>(0, 0).transpose(); // camera -> world rotation
    let eye = -(r * w2c.fixed_view::<3, 1>(0, 3));
    let mut out = vec![0f32; width * height];
    for v in 0..height {
        for u in 0..width {
            // unit camera z, so the ray parameter is the z-depth
            let d = r * Vector3::new((u as f64 + 0.5 - cx) / fx, (v as f64 + 0.5 - cy) / fy, 1.0);
            let exit = (0..3)
                .filter(|&k| d[k].abs() > 1e-12)
                .map(|k| {
                    let bound = if d[k] > 0.0 { ROOM_MAX[k] } else { ROOM_MIN[k] };
                    ((bound - eye[k]) / d[k], k, d[k] > 0.0)
                })
                .fold((f64::INFINITY, 0, false), |best, c| if c.0 < best.0 { c } else { best });
            let open_front = exit.1 == 2 && !exit.2;
            out[v * width + u] = if exit.0.is_finite() && exit.0 > 0.0 && !open_front { exit.0 as f32 } else { 0.0 };
        }
    }
    out
}

/// The Gaussians [`generate_as`] renders for `spec`: the [`room`] textured by `spec.texture` at `spec.resolution`.
/// A scene folder holds no Gaussians; these regenerate them exactly (the seed moves only the `Drift` path, never the
/// room), e.g. to replay the ground truth as a prediction whose scores are known.
pub fn scene_gaussians(spec: &SyntheticSpec) -> Result<Gaussians> {
    let texture = image::open(&spec.texture).with_context(|| format!("cannot read the texture {}", spec.texture.display()))?.to_rgb8();
    Ok(room(&texture, spec.resolution))
}

/// Renders the scene into `out` in the cameras.json layout; see [`generate_as`].
pub fn generate(spec: &SyntheticSpec, out: &Path) -> Result<CameraFile> {
    generate_as(spec, out, Layout::CamerasJson)
}

/// Renders the scene into `out` (`frame_NNNNN.png`, `cameras.json`, `depth.safetensors` with one [H, W] f32 z-depth
/// per frame name: the rendered expected depth, 0 where nothing was hit; and the layout's own camera file) and
/// returns the cameras.
pub fn generate_as(spec: &SyntheticSpec, out: &Path, layout: Layout) -> Result<CameraFile> {
    ensure!(spec.frames >= 1 && spec.width > 0 && spec.height > 0, "a synthetic scene needs frames and a size");
    ensure!(spec.fov_deg > 0.0 && spec.fov_deg < 170.0, "field of view {} is not in (0, 170) degrees", spec.fov_deg);
    let scene = scene_gaussians(spec)?;
    let frames_dir = if layout == Layout::Colmap { out.join("images") } else { out.to_path_buf() };
    std::fs::create_dir_all(&frames_dir).with_context(|| format!("cannot create {}", frames_dir.display()))?;
    let mut depths = std::collections::HashMap::new();
    let mut rng = StdRng::seed_from_u64(spec.seed);
    let phases: [f64; 6] = std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU));
    let fx = spec.width as f64 / 2.0 / (spec.fov_deg.to_radians() / 2.0).tan();
    let options = RenderOptions::default();
    let mut cameras = Vec::with_capacity(spec.frames);
    for i in 0..spec.frames {
        let w2c = path_pose(spec.path, i, spec.frames, &phases);
        let rec = CameraRecord {
            name: format!("frame_{i:05}"),
            width: spec.width as usize,
            height: spec.height as usize,
            fx,
            fy: fx,
            cx: spec.width as f64 / 2.0,
            cy: spec.height as f64 / 2.0,
            w2c: std::array::from_fn(|r| std::array::from_fn(|c| w2c[(r, c)])),
        };
        let cam = Camera {
            w2c: rec.w2c.map(|r| r.map(|v| v as f32)),
            fx: fx as f32,
            fy: fx as f32,
            cx: rec.cx as f32,
            cy: rec.cy as f32,
            width: spec.width,
            height: spec.height,
        };
        let rendered = splat_wgpu::cpu::render(&scene, &cam, &options)?;
        let img = crate::render::to_image(&rendered);
        let dest = frames_dir.join(format!("{}.png", rec.name));
        write_atomically(&dest, |tmp| Ok(img.save_with_format(tmp, image::ImageFormat::Png)?))?;
        let (w, h) = (spec.width as usize, spec.height as usize);
        // the depth the images show: the rendered surface's expected depth (see `exact_depth` for how close to the
        // box's planes it lies)
        let depth = rendered.expected_depth();
        depths.insert(rec.name.clone(), candle_core::Tensor::from_vec(depth, (h, w), &candle_core::Device::Cpu)?);
        cameras.push(rec);
    }
    let file = CameraFile { cameras };
    write_atomically(&out.join("depth.safetensors"), |tmp| Ok(candle_core::safetensors::save(&depths, tmp)?))?;
    match layout {
        Layout::CamerasJson => {}
        Layout::Transforms => {
            crate::export::scene_files::write_transforms(&out.join("transforms.json"), &file.cameras, |c| format!("{}.png", c.name), 1.0)?
        }
        Layout::Colmap => crate::export::scene_files::write_colmap_text(&out.join("sparse/0"), &file.cameras, |c| format!("{}.png", c.name))?,
    }
    write_atomically(&out.join("cameras.json"), |tmp| Ok(std::fs::write(tmp, serde_json::to_string_pretty(&file)?)?))?;
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// synthetic.rs's room: x in [-2, 2], y in [-1.5, 1] (floor y = 1), z in [-2, 4]; the front (z = -2) is open
    const ROOM_MIN: [f64; 3] = [-2.0, -1.5, -2.0];
    const ROOM_MAX: [f64; 3] = [2.0, 1.0, 4.0];

    #[test]
    fn the_loop_path_closes_stays_in_the_room_and_revisits_its_centre() {
        let n = 1000;
        let poses: Vec<Matrix4<f64>> = (0..=n).map(|i| path_pose(CameraPath::Loop, i, n, &[0.0; 6])).collect();
        let eye = |m: &Matrix4<f64>| -(m.fixed_view::<3, 3>(0, 0).transpose() * m.fixed_view::<3, 1>(0, 3));
        let fwd = |m: &Matrix4<f64>| Vector3::new(m[(2, 0)], m[(2, 1)], m[(2, 2)]);
        // closed, at constant speed: frame n is frame 0, every step within 2 % of the mean
        assert!((poses[n] - poses[0]).norm() < 1e-12);
        let steps: Vec<f64> = poses.windows(2).map(|w| (eye(&w[1]) - eye(&w[0])).norm()).collect();
        let mean = steps.iter().sum::<f64>() / n as f64;
        assert!(steps.iter().all(|s| (s / mean - 1.0).abs() < 0.02));
        // inside the room, 0.75 from every face, and every pixel of a 90 degree camera on a textured surface
        for m in &poses[..n] {
            let e = eye(m);
            for k in 0..3 {
                assert!(e[k] - ROOM_MIN[k] > 0.75 && ROOM_MAX[k] - e[k] > 0.75);
            }
            assert!(exact_depth(m, 12.0, 12.0, 12.0, 12.0, 24, 24).iter().all(|&d| d > 0.0));
        }
        // the mid-way revisit: frames near n/4 and 3n/4 within 15 cm, looking the same way within 20 degrees
        let (i, j) = (n / 4, 3 * n / 4);
        assert!((eye(&poses[i]) - eye(&poses[j])).norm() < 0.15 && fwd(&poses[i]).dot(&fwd(&poses[j])) > 20f64.to_radians().cos());
    }

    #[test]
    fn the_rendered_room_lies_on_the_exact_box() {
        let texture = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 128]));
        let scene = room(&texture, 80);
        let (w, h, f) = (48usize, 36usize, 30.0);
        for w2c in [Matrix4::identity(), path_pose(CameraPath::Forward, 3, 10, &[0.0; 6])] {
            let cam = Camera {
                w2c: std::array::from_fn(|r| std::array::from_fn(|c| w2c[(r, c)] as f32)),
                fx: f,
                fy: f,
                cx: 24.0,
                cy: 18.0,
                width: w as u32,
                height: h as u32,
            };
            let out = splat_wgpu::cpu::render(&scene, &cam, &RenderOptions::default()).unwrap();
            let rendered = out.expected_depth();
            let exact = exact_depth(&w2c, f as f64, f as f64, 24.0, 18.0, w, h);
            let mut errs: Vec<f64> =
                (0..w * h).filter(|&i| exact[i] > 0.0).map(|i| ((rendered[i] - exact[i]) / exact[i]) as f64).collect();
            assert!(errs.len() > w * h * 3 / 4, "most pixels see a wall");
            errs.sort_by(|a, b| a.partial_cmp(b).unwrap());
            // opaque Gaussians of 0.7 x spacing make a surface about 3 sigma thick where it is seen at a grazing angle:
            // rendered depths lie a few per cent in front of the planes, never behind them
            assert!(errs[errs.len() / 2].abs() < 0.1 && errs[errs.len() - 1] < 1e-3, "relative errors {:?}", (errs[0], errs[errs.len() / 2], errs[errs.len() - 1]));
        }
        // the back wall seen head-on sits on its plane
        let out = splat_wgpu::cpu::render(&scene, &Camera { w2c: Matrix4::<f32>::identity().into(), fx: f, fy: f, cx: 24.0, cy: 18.0, width: w as u32, height: h as u32 }, &RenderOptions::default()).unwrap();
        assert!((out.expected_depth()[18 * w + 24] - 4.0).abs() < 1e-4);
    }

    #[test]
    fn cameras_look_where_they_should() {
        let m = look_at(Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.0, 0.0, 1.0));
        assert!((m - Matrix4::identity()).norm() < 1e-12, "looking down +z from the origin is the identity");
        let m = look_at(Vector3::new(1.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 5.0));
        let p = m * nalgebra::Vector4::new(1.0, 0.0, 5.0, 1.0);
        assert!(p.x.abs() < 1e-12 && p.y.abs() < 1e-12 && (p.z - 5.0).abs() < 1e-12);
        let r = m.fixed_view::<3, 3>(0, 0);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }
}
