//! COLMAP sparse models, text (`cameras.txt`, `images.txt`) or binary (`cameras.bin`, `images.bin`; binary wins
//! when both exist, as in COLMAP). Only undistorted cameras (PINHOLE, SIMPLE_PINHOLE) are accepted: we do not
//! undistort. Images are `images/<NAME>` in the scene folder (`S/images/`, `S/sparse/0/`). COLMAP poses are
//! already world-to-camera in OpenCV axes (quaternion `qw qx qy qz`, translation `t`). [`read_points3d`] reads the
//! model's 3D points (positions, colours, tracks).

use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::{file_name, natural_cmp, pinhole};
use crate::data::{Frame, Scene};

/// COLMAP's camera model ids (`CameraModelId`), for naming a rejected binary camera.
const MODEL_NAMES: &[&str] = &[
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "FOV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "SIMPLE_DIVISION",
    "DIVISION",
    "SIMPLE_FISHEYE",
    "FISHEYE",
    "EUCM",
    "EQUIRECTANGULAR",
];

struct Camera {
    width: usize,
    height: usize,
    k: Matrix3<f64>,
}

struct Image {
    name: String,
    camera_id: u32,
    qvec: [f64; 4],
    tvec: [f64; 3],
}

fn has_model(dir: &Path) -> bool {
    ["cameras.bin", "cameras.txt"].iter().any(|f| dir.join(f).is_file())
}

/// The model folder for `path`: a model folder itself, `path/sparse/0`, `path/sparse`, or (`path` = `sparse/`)
/// `path/0`. `None` when `path` holds no COLMAP model.
pub fn find_model(path: &Path) -> Option<PathBuf> {
    [path.to_path_buf(), path.join("sparse").join("0"), path.join("sparse"), path.join("0")]
        .into_iter()
        .find(|d| has_model(d))
}

/// Reads the COLMAP scene at `path` (see [`find_model`]); frames sorted by image name.
pub fn read(path: &Path) -> Result<Scene> {
    let model = find_model(path).with_context(|| {
        format!("{}: no COLMAP model (cameras.bin/.txt) here, in sparse/0 or in sparse/", path.display())
    })?;
    // the scene folder is the first of the model's parent and grandparent that holds `images/`
    let root = model
        .ancestors()
        .skip(1)
        .take(2)
        .find(|d| d.join("images").is_dir())
        .with_context(|| format!("{}: no images/ folder next to the sparse model", model.display()))?
        .to_path_buf();
    let binary = model.join("cameras.bin").is_file();
    let ext = if binary { "bin" } else { "txt" };
    let (c, i) = (model.join(format!("cameras.{ext}")), model.join(format!("images.{ext}")));
    let frames = parse_model(&model, binary, &read_file(&c)?, &read_file(&i)?)?.frames(&root)?;
    Ok(Scene { name: file_name(&root), source: root, frames })
}

/// A parsed sparse model: cameras by id and images (no file is touched).
pub struct Model {
    cameras: HashMap<u32, Camera>,
    images: Vec<Image>,
    /// `images.bin` / `images.txt` in the model folder, for messages
    images_file: PathBuf,
}

/// Parses the contents of `cameras.{bin,txt}` and `images.{bin,txt}` of the model folder `dir` (which only
/// labels errors).
pub fn parse_model(dir: &Path, binary: bool, cameras: &[u8], images: &[u8]) -> Result<Model> {
    let ext = if binary { "bin" } else { "txt" };
    let (c, i) = (dir.join(format!("cameras.{ext}")), dir.join(format!("images.{ext}")));
    let (cameras, images) = if binary {
        (cameras_bin(&c, cameras)?, images_bin(&i, images)?)
    } else {
        (cameras_text(&c, utf8(&c, cameras)?)?, images_text(&i, utf8(&i, images)?)?)
    };
    Ok(Model { cameras, images, images_file: i })
}

impl Model {
    /// The frames (images under `root/images/`), sorted by image name.
    pub fn frames(mut self, root: &Path) -> Result<Vec<Frame>> {
        let images_file = &self.images_file;
        self.images.sort_by(|a, b| natural_cmp(&a.name, &b.name)); // COLMAP's order is arbitrary
        self.images
            .into_iter()
            .map(|im| {
                let cam = self.cameras.get(&im.camera_id).with_context(|| {
                    format!(
                        "{}: image `{}` uses camera {}, which is not in cameras",
                        images_file.display(),
                        im.name,
                        im.camera_id
                    )
                })?;
                let w2c = pose(&im).with_context(|| format!("{}: image `{}`", images_file.display(), im.name))?;
                // the frame name is the image path inside images/ without its extension (keeps rig sub-folders apart)
                let name = Path::new(&im.name).with_extension("").to_string_lossy().into_owned();
                Ok(Frame {
                    name,
                    image: root.join("images").join(&im.name),
                    width: cam.width,
                    height: cam.height,
                    k: cam.k,
                    w2c,
                })
            })
            .collect()
    }
}

/// One `points3D` entry: position, colour and track (image id, 2D point index).
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub track: Vec<(u32, u32)>,
}

/// The model's `points3D.bin` (or `.txt`, binary winning as for the cameras) at `path` (see [`find_model`]).
pub fn read_points3d(path: &Path) -> Result<Vec<Point3D>> {
    let model = find_model(path)
        .with_context(|| format!("{}: no COLMAP model (cameras.bin/.txt) here, in sparse/0 or in sparse/", path.display()))?;
    if model.join("cameras.bin").is_file() {
        let f = model.join("points3D.bin");
        points_bin(&f, &read_file(&f)?)
    } else {
        let f = model.join("points3D.txt");
        points_text(&f, utf8(&f, &read_file(&f)?)?)
    }
}

fn pose(im: &Image) -> Result<Matrix4<f64>> {
    let [w, x, y, z] = im.qvec;
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    ensure!(n.is_finite() && n > 1e-12, "the quaternion {:?} is not a rotation", im.qvec);
    ensure!(im.tvec.iter().all(|v| v.is_finite()), "the translation {:?} is not finite", im.tvec);
    let r = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(im.tvec));
    Ok(m)
}

/// Builds a camera from COLMAP's parameters; any model with lens distortion is an error.
fn camera(file: &Path, id: u32, model: &str, width: u64, height: u64, params: &[f64]) -> Result<Camera> {
    let k = match (model, params) {
        ("PINHOLE", &[fx, fy, cx, cy]) => pinhole(fx, fy, cx, cy),
        ("SIMPLE_PINHOLE", &[f, cx, cy]) => pinhole(f, f, cx, cy),
        ("PINHOLE" | "SIMPLE_PINHOLE", _) => {
            bail!("{}: camera {id} ({model}) has {} parameters", file.display(), params.len())
        }
        _ => bail!(
            "{}: camera {id} uses the {model} model; only undistorted PINHOLE/SIMPLE_PINHOLE cameras are read \
             (no undistortion here): undistort first with `colmap image_undistorter --image_path images \
             --input_path sparse/0 --output_path undistorted` and point at the undistorted folder",
            file.display()
        ),
    };
    // sizes beyond u32 are corrupt headers, not images
    let size = |v: u64| usize::try_from(v).ok().filter(|&v| v > 0 && v <= u32::MAX as usize);
    let (Some(width), Some(height)) = (size(width), size(height)) else {
        bail!("{}: camera {id} has an invalid size {width}x{height}", file.display())
    };
    Ok(Camera { width, height, k })
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

fn utf8<'a>(path: &Path, bytes: &'a [u8]) -> Result<&'a str> {
    std::str::from_utf8(bytes).with_context(|| format!("{} is not UTF-8 text", path.display()))
}

// ---- text ----

/// Data lines (1-based line number, trimmed text), comments and blank lines skipped.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn parse<T: std::str::FromStr>(file: &Path, line: usize, what: &str, tok: Option<&str>) -> Result<T> {
    let tok = tok.with_context(|| format!("{}:{line}: missing {what}", file.display()))?;
    tok.parse().ok().with_context(|| format!("{}:{line}: bad {what} `{tok}`", file.display()))
}

fn cameras_text(file: &Path, text: &str) -> Result<HashMap<u32, Camera>> {
    let mut cameras = HashMap::new();
    for (n, line) in data_lines(text) {
        let mut t = line.split_whitespace();
        let id: u32 = parse(file, n, "camera id", t.next())?;
        let model = t.next().with_context(|| format!("{}:{n}: missing camera model", file.display()))?;
        let width: u64 = parse(file, n, "width", t.next())?;
        let height: u64 = parse(file, n, "height", t.next())?;
        let params = t.map(|p| parse(file, n, "camera parameter", Some(p))).collect::<Result<Vec<f64>>>()?;
        cameras.insert(id, camera(file, id, model, width, height, &params)?);
    }
    Ok(cameras)
}

/// `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, each followed by one POINTS2D line (possibly empty, so it is
/// skipped by position, as COLMAP does, not by content).
fn images_text(file: &Path, text: &str) -> Result<Vec<Image>> {
    let mut images = Vec::new();
    let mut lines = text.lines().enumerate();
    while let Some((i, line)) = lines.next() {
        let (n, line) = (i + 1, line.trim());
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut t = line.split_whitespace();
        let _id: u32 = parse(file, n, "image id", t.next())?;
        let mut v = [0.0; 7];
        for (slot, what) in v.iter_mut().zip(["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"]) {
            *slot = parse(file, n, what, t.next())?;
        }
        let camera_id = parse(file, n, "camera id", t.next())?;
        let name = t.collect::<Vec<_>>().join(" ");
        ensure!(!name.is_empty(), "{}:{n}: missing image name", file.display());
        images.push(Image { name, camera_id, qvec: [v[0], v[1], v[2], v[3]], tvec: [v[4], v[5], v[6]] });
        lines.next(); // POINTS2D
    }
    Ok(images)
}

/// `POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...`
fn points_text(file: &Path, text: &str) -> Result<Vec<Point3D>> {
    let mut points = Vec::new();
    for (n, line) in data_lines(text) {
        let mut t = line.split_whitespace();
        let id = parse(file, n, "point id", t.next())?;
        let mut xyz = [0.0; 3];
        for (v, what) in xyz.iter_mut().zip(["X", "Y", "Z"]) {
            *v = parse(file, n, what, t.next())?;
        }
        let mut rgb = [0u8; 3];
        for (v, what) in rgb.iter_mut().zip(["R", "G", "B"]) {
            *v = parse(file, n, what, t.next())?;
        }
        let _error: f64 = parse(file, n, "error", t.next())?;
        let rest: Vec<u32> = t.map(|v| parse(file, n, "track entry", Some(v))).collect::<Result<_>>()?;
        ensure!(rest.len() % 2 == 0, "{}:{n}: the track needs (IMAGE_ID, POINT2D_IDX) pairs", file.display());
        points.push(Point3D { id, xyz, rgb, track: rest.chunks(2).map(|p| (p[0], p[1])).collect() });
    }
    Ok(points)
}

// ---- binary (little endian) ----

/// A bounds-checked reader over a whole binary model file.
struct Bin<'a> {
    file: &'a Path,
    data: &'a [u8],
    pos: usize,
}

impl<'a> Bin<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let left = self.data.len() - self.pos;
        ensure!(
            n <= left,
            "{}: truncated at byte {} (needs {n} more bytes, {left} left)",
            self.file.display(),
            self.pos
        );
        self.pos += n;
        Ok(&self.data[self.pos - n..self.pos])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f64s<const N: usize>(&mut self) -> Result<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = f64::from_le_bytes(self.take(8)?.try_into().unwrap());
        }
        Ok(out)
    }
    /// A record count, checked against the bytes left (each record needs at least `min_bytes`), so a corrupt
    /// or hostile header is an error before any work or allocation depends on it.
    fn count(&mut self, what: &str, min_bytes: usize) -> Result<usize> {
        let at = self.pos;
        let n = self.u64()?;
        let left = (self.data.len() - self.pos) as u64;
        ensure!(
            n.checked_mul(min_bytes as u64).is_some_and(|b| b <= left),
            "{}: byte {at} claims {n} {what}, but only {left} bytes follow (corrupt or truncated file)",
            self.file.display()
        );
        Ok(n as usize)
    }
    fn name(&mut self) -> Result<String> {
        let rest = &self.data[self.pos..];
        let len = rest.iter().position(|&b| b == 0).with_context(|| {
            format!("{}: truncated at byte {} (unterminated image name)", self.file.display(), self.pos)
        })?;
        let name = String::from_utf8(self.take(len + 1)?[..len].to_vec())
            .with_context(|| format!("{}: an image name is not UTF-8", self.file.display()))?;
        Ok(name)
    }
}

/// `u64 count`, then per camera `u32 id, i32 model, u64 width, u64 height, f64 params[..]`.
fn cameras_bin(file: &Path, data: &[u8]) -> Result<HashMap<u32, Camera>> {
    let mut b = Bin { file, data, pos: 0 };
    let n = b.count("cameras", 4 + 4 + 8 + 8 + 2 * 8)?; // the smallest model has 2 parameters
    let mut cameras = HashMap::new();
    for _ in 0..n {
        let id = b.u32()?;
        let model_id = b.u32()? as i32;
        let (width, height) = (b.u64()?, b.u64()?);
        let unknown = format!("unknown (id {model_id})");
        let model = usize::try_from(model_id).ok().and_then(|i| MODEL_NAMES.get(i).copied()).unwrap_or(&unknown);
        // the parameter count follows from the model; only the two accepted models are ever read on
        let params: Vec<f64> = match model {
            "SIMPLE_PINHOLE" => b.f64s::<3>()?.to_vec(),
            "PINHOLE" => b.f64s::<4>()?.to_vec(),
            _ => Vec::new(),
        };
        cameras.insert(id, camera(file, id, model, width, height, &params)?);
    }
    Ok(cameras)
}

/// `u64 count`, then per point `u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 track_length,
/// (u32 image_id, u32 point2D_idx)[track_length]`.
fn points_bin(file: &Path, data: &[u8]) -> Result<Vec<Point3D>> {
    let mut b = Bin { file, data, pos: 0 };
    let n = b.count("3D points", 8 + 3 * 8 + 3 + 8 + 8)?;
    let mut points = Vec::with_capacity(n);
    for _ in 0..n {
        let id = b.u64()?;
        let xyz = b.f64s::<3>()?;
        let rgb: [u8; 3] = b.take(3)?.try_into().unwrap();
        let _error = b.f64s::<1>()?;
        let len = b.count("track elements", 8)?;
        let track = (0..len).map(|_| Ok((b.u32()?, b.u32()?))).collect::<Result<_>>()?;
        points.push(Point3D { id, xyz, rgb, track });
    }
    Ok(points)
}

/// `u64 count`, then per image `u32 id, f64 qvec[4], f64 tvec[3], u32 camera_id, name\0, u64 num_points2D,
/// (f64 x, f64 y, u64 point3D_id)[num_points2D]`.
fn images_bin(file: &Path, data: &[u8]) -> Result<Vec<Image>> {
    let mut b = Bin { file, data, pos: 0 };
    let n = b.count("images", 4 + 7 * 8 + 4 + 1 + 8)?;
    let mut images = Vec::new();
    for _ in 0..n {
        let _id = b.u32()?;
        let qvec = b.f64s::<4>()?;
        let tvec = b.f64s::<3>()?;
        let camera_id = b.u32()?;
        let name = b.name()?;
        let points = b.count("2D points", 24)?;
        b.take(points * 24)?;
        images.push(Image { name, camera_id, qvec, tvec });
    }
    Ok(images)
}
