//! `nodrift3r render`: Gaussian scenes (`.ply`) to images through splat-wgpu, for the cameras of a
//! `cameras.json` and/or an orbit around the scene (frames plus an animated GIF).

/// The `render` command: its clap arguments and the function that runs them.
pub mod cli;

use crate::geometry::quantile::quantile;
use anyhow::{bail, Context, Result};
use image::{codecs::gif::GifEncoder, Delay, Frame, ImageBuffer, Luma, Rgb, RgbImage, RgbaImage};
use std::path::{Path, PathBuf};

use crate::export::{cameras::CameraRecord, write_atomically};
use splat_wgpu::{Camera, Gaussians, RenderOptions, RenderOutput};

/// Which rasterizer draws the frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// splat-wgpu on the GPU adapter, else the CPU reference with a warning
    Auto,
    Gpu,
    Cpu,
}

impl std::str::FromStr for Backend {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "auto" => Self::Auto,
            "gpu" => Self::Gpu,
            "cpu" => Self::Cpu,
            other => bail!("unknown renderer `{other}` (auto | gpu | cpu)"),
        })
    }
}

pub struct Rasterizer {
    gpu: Option<splat_wgpu::Renderer>,
}

impl Rasterizer {
    pub fn new(backend: Backend) -> Result<Self> {
        match backend {
            Backend::Cpu => Ok(Self { gpu: None }),
            Backend::Gpu => Ok(Self { gpu: Some(splat_wgpu::Renderer::new()?) }),
            Backend::Auto => match splat_wgpu::Renderer::new() {
                Ok(r) => Ok(Self { gpu: Some(r) }),
                Err(e) => {
                    eprintln!("warning: {e:#}; rendering with the (slower) CPU reference instead");
                    Ok(Self { gpu: None })
                }
            },
        }
    }

    pub fn describe(&self) -> String {
        match &self.gpu {
            Some(r) => format!("splat-wgpu on {}", r.adapter_name()),
            None => "splat-wgpu CPU reference".into(),
        }
    }

    pub fn render(&self, g: &Gaussians, cam: &Camera, opts: &RenderOptions) -> Result<RenderOutput> {
        match &self.gpu {
            Some(r) => r.render(g, cam, opts),
            None => splat_wgpu::cpu::render(g, cam, opts),
        }
    }
}

pub fn camera_of(rec: &CameraRecord) -> Camera {
    Camera {
        w2c: rec.w2c.map(|r| r.map(|v| v as f32)),
        fx: rec.fx as f32,
        fy: rec.fy as f32,
        cx: rec.cx as f32,
        cy: rec.cy as f32,
        width: rec.width as u32,
        height: rec.height as u32,
    }
}

/// Parses `R,G,B` with components in [0, 1].
pub fn parse_background(s: &str) -> Result<[f32; 3]> {
    let parts: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>().with_context(|| format!("--background: `{p}` is not a number")))
        .collect::<Result<_>>()?;
    match parts.as_slice() {
        [r, g, b] if parts.iter().all(|v| (0.0..=1.0).contains(v)) => Ok([*r, *g, *b]),
        _ => bail!("--background needs three values in [0, 1] as R,G,B, got `{s}`"),
    }
}

pub fn to_image(out: &RenderOutput) -> RgbImage {
    let px = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    RgbImage::from_fn(out.width, out.height, |x, y| {
        let c = out.rgb[(y * out.width + x) as usize];
        Rgb([px(c[0]), px(c[1]), px(c[2])])
    })
}

/// 16-bit depth: value = round(depth * scale), 0 where nothing was hit (alpha < 0.5).
pub fn to_depth_image(out: &RenderOutput, scale: f32) -> ImageBuffer<Luma<u16>, Vec<u16>> {
    let depth = out.expected_depth();
    ImageBuffer::from_fn(out.width, out.height, |x, y| {
        let i = (y * out.width + x) as usize;
        let v = if out.alpha[i] >= 0.5 { (depth[i] * scale).round().clamp(0.0, 65535.0) } else { 0.0 };
        Luma([v as u16])
    })
}

/// Robust scene centre (per-axis median of the means) and radius (90th percentile distance).
fn scene_extent(g: &Gaussians) -> Result<([f32; 3], f32)> {
    if g.is_empty() {
        bail!("the scene has no Gaussians to orbit around");
    }
    let finite_quantile = |v: Vec<f32>, q: f64| quantile(&v.into_iter().filter(|v| v.is_finite()).collect::<Vec<_>>(), q).ok();
    let median = |axis: usize| finite_quantile(g.means.iter().map(|m| m[axis]).collect(), 0.5).unwrap_or(0.0);
    let c = [median(0), median(1), median(2)];
    let d: Vec<f32> = g.means.iter().map(|m| ((m[0] - c[0]).powi(2) + (m[1] - c[1]).powi(2) + (m[2] - c[2]).powi(2)).sqrt()).collect();
    let r = finite_quantile(d, 0.9).unwrap_or(1.0).max(1e-3);
    Ok((c, r))
}

fn look_at(eye: glam::Vec3, target: glam::Vec3, down: glam::Vec3) -> [[f32; 4]; 4] {
    // OpenCV axes: z forward, y down, x right
    let z = (target - eye).normalize();
    let x = down.cross(z).normalize();
    let y = z.cross(x);
    let t = glam::Vec3::new(-x.dot(eye), -y.dot(eye), -z.dot(eye));
    [[x.x, x.y, x.z, t.x], [y.x, y.y, y.z, t.y], [z.x, z.y, z.z, t.z], [0.0, 0.0, 0.0, 1.0]]
}

/// `frames` cameras on a circle around the scene centre, at the height and distance of `start` when it
/// is given (its intrinsics are kept), else at 2.5 scene radii with a 60° horizontal field of view.
pub fn orbit_cameras(g: &Gaussians, start: Option<&Camera>, frames: usize) -> Result<Vec<Camera>> {
    let (center, radius) = scene_extent(g)?;
    let center = glam::Vec3::from(center);
    let (eye0, down, template) = match start {
        Some(c) => {
            let eye = glam::Vec3::from(c.position());
            let down = glam::Vec3::new(c.w2c[1][0], c.w2c[1][1], c.w2c[1][2]); // camera y axis in world
            (eye, down, *c)
        }
        None => {
            let (w, h) = (640u32, 480u32);
            let f = (w as f32 / 2.0) / (30f32.to_radians()).tan();
            let eye = center - glam::Vec3::Z * 2.5 * radius;
            let cam = Camera { w2c: [[0.0; 4]; 4], fx: f, fy: f, cx: w as f32 / 2.0, cy: h as f32 / 2.0, width: w, height: h };
            (eye, glam::Vec3::Y, cam)
        }
    };
    let axis = -down.normalize();
    let offset = eye0 - center;
    if offset.length() < 1e-6 {
        bail!("the start camera sits at the scene centre; cannot orbit");
    }
    Ok((0..frames)
        .map(|i| {
            let angle = std::f32::consts::TAU * i as f32 / frames as f32;
            let eye = center + glam::Quat::from_axis_angle(axis, angle) * offset;
            Camera { w2c: look_at(eye, center, down), ..template }
        })
        .collect())
}

fn save_png(img: &impl Fn(&Path) -> image::ImageResult<()>, dest: &Path) -> Result<()> {
    write_atomically(dest, |tmp| {
        img(tmp).with_context(|| format!("cannot encode {}", dest.display()))?;
        Ok(())
    })
}

pub fn write_rgb_png(img: &RgbImage, dest: &Path) -> Result<()> {
    save_png(&|p: &Path| img.save_with_format(p, image::ImageFormat::Png), dest)
}

pub fn write_depth_png(img: &ImageBuffer<Luma<u16>, Vec<u16>>, dest: &Path) -> Result<()> {
    save_png(&|p: &Path| img.save_with_format(p, image::ImageFormat::Png), dest)
}

pub fn write_gif(frames: &[RgbImage], dest: &Path, fps: u32) -> Result<()> {
    write_atomically(dest, |tmp| {
        let file = std::fs::File::create(tmp)?;
        let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite)?;
        for f in frames {
            let rgba: RgbaImage = image::DynamicImage::ImageRgb8(f.clone()).to_rgba8();
            enc.encode_frame(Frame::from_parts(rgba, 0, 0, Delay::from_numer_denom_ms(1000, fps.max(1))))?;
        }
        Ok(())
    })
}

/// Everything `render` writes, rendered in memory first.
pub struct Rendered {
    pub files: Vec<PathBuf>,
}

pub struct RenderJob<'a> {
    pub scene: &'a Gaussians,
    pub cameras: Vec<(String, Camera)>,
    pub orbit: Option<usize>,
    pub depth: bool,
    pub options: RenderOptions,
}

pub fn run(job: &RenderJob, rasterizer: &Rasterizer, out_dir: &Path) -> Result<Rendered> {
    let mut views: Vec<(String, RenderOutput)> = Vec::new();
    for (name, cam) in &job.cameras {
        let out = rasterizer.render(job.scene, cam, &job.options).with_context(|| format!("rendering camera `{name}`"))?;
        views.push((name.clone(), out));
    }
    let mut orbit_frames = Vec::new();
    if let Some(n) = job.orbit {
        let start = job.cameras.first().map(|c| &c.1);
        for (i, cam) in orbit_cameras(job.scene, start, n)?.iter().enumerate() {
            let out = rasterizer.render(job.scene, cam, &job.options).with_context(|| format!("rendering orbit frame {i}"))?;
            orbit_frames.push(out);
        }
    }
    // one depth scale for every image, so depths compare across files
    let max_depth = views
        .iter()
        .map(|v| &v.1)
        .chain(&orbit_frames)
        .flat_map(|o| o.expected_depth().into_iter().zip(o.alpha.clone()).filter(|(_, a)| *a >= 0.5).map(|(d, _)| d))
        .fold(0f32, f32::max);
    let depth_scale = if max_depth > 0.0 { 65535.0 / max_depth } else { 1.0 };

    std::fs::create_dir_all(out_dir).with_context(|| format!("cannot create {}", out_dir.display()))?;
    let mut files = Vec::new();
    let emit = |name: &str, out: &RenderOutput, files: &mut Vec<PathBuf>| -> Result<RgbImage> {
        let img = to_image(out);
        let p = out_dir.join(format!("{name}.png"));
        write_rgb_png(&img, &p)?;
        files.push(p);
        if job.depth {
            let p = out_dir.join(format!("{name}_depth.png"));
            write_depth_png(&to_depth_image(out, depth_scale), &p)?;
            files.push(p);
        }
        Ok(img)
    };
    for (name, out) in &views {
        emit(name, out, &mut files)?;
    }
    let mut gif_frames = Vec::new();
    for (i, out) in orbit_frames.iter().enumerate() {
        gif_frames.push(emit(&format!("orbit_{i:03}"), out, &mut files)?);
    }
    if !gif_frames.is_empty() {
        let p = out_dir.join("orbit.gif");
        write_gif(&gif_frames, &p, 12)?;
        files.push(p);
    }
    if job.depth {
        let p = out_dir.join("depth_scale.json");
        let note = serde_json::json!({ "scale": depth_scale, "meaning": "depth = png_value / scale; 0 = nothing hit (alpha < 0.5)" });
        write_atomically(&p, |tmp| Ok(std::fs::write(tmp, serde_json::to_vec_pretty(&note)?)?))?;
        files.push(p);
    }
    Ok(Rendered { files })
}
