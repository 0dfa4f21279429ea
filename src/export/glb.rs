//! Binary glTF 2.0 (`scene.glb`) of what DA3's own GLB exporter draws: the coloured points (a POINTS primitive
//! with COLOR_0, the points of `points.ply`) and each camera as a wireframe frustum (a LINES primitive: centre
//! to the four image corners and the image rectangle on the plane at depth `0.03 × scene size`, scene size =
//! the norm of the 5-95 % extent of the points, one hue per camera).
//!
//! Axes, as DA3: glTF is right-handed with +Y up and the viewer looking down −Z. The OpenCV world (x right,
//! y down, z forward) is first moved into the first input camera's frame (its w2c), then turned 180° about x
//! (y → −y, z → −z: a rotation, so handedness is kept), then shifted so the points' per-axis median is the
//! origin: `X_gltf = T(−median) · diag(1, −1, −1) · w2c₀ · X`. That 4×4 is stored in the scene's
//! `extras.world_to_gltf` (row-major), so the glb can be mapped back onto the other exports.

use anyhow::{ensure, Result};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};
use serde_json::{json, Value};

use super::points::{percentile, ColoredPoints};
use crate::prediction::Prediction;

const CAMERA_SIZE: f64 = 0.03;
const ARRAY_BUFFER: u32 = 34962;
const FLOAT: u32 = 5126;
const UNSIGNED_BYTE: u32 = 5121;
const POINTS: u32 = 0;
const LINES: u32 = 1;

/// One glTF primitive's vertices: positions and RGBA8 colours.
#[derive(Default)]
pub struct Vertices {
    pub xyz: Vec<[f32; 3]>,
    pub rgba: Vec<[u8; 4]>,
}

/// What the glb holds, already in glTF axes.
pub struct GlbScene {
    pub points: Vertices,
    /// two vertices per segment, 8 segments per camera
    pub lines: Vertices,
    pub world_to_gltf: Matrix4<f64>,
}

fn transform(m: &Matrix4<f64>, p: Vector3<f64>) -> Vector3<f64> {
    (m * Vector4::new(p.x, p.y, p.z, 1.0)).xyz()
}

/// Per-axis median of the points (numpy's, as DA3 centres by it); zero without points.
fn median(points: &[Vector3<f64>]) -> Vector3<f64> {
    Vector3::from_fn(|a, _| {
        let axis: Vec<f32> = points.iter().map(|p| p[a] as f32).collect();
        if axis.is_empty() { 0.0 } else { percentile(&axis, 50.0) }
    })
}

/// Norm of the 5-95 % per-axis extent (DA3's `_estimate_scene_scale`), 1 when there is none.
fn scene_scale(points: &[[f32; 3]]) -> f64 {
    if points.len() < 2 {
        return 1.0;
    }
    let extent = Vector3::from_fn(|a, _| {
        let axis: Vec<f32> = points.iter().map(|p| p[a]).collect();
        percentile(&axis, 95.0) - percentile(&axis, 5.0)
    });
    let d = extent.norm();
    if d.is_finite() && d > 0.0 { d } else { 1.0 }
}

/// DA3's per-camera colour: hue (i + 0.5)/n at saturation 0.85, value 0.95.
fn camera_colour(i: usize, n: usize) -> [u8; 4] {
    let h = (i as f64 + 0.5) / n.max(1) as f64 * 6.0;
    let (s, v) = (0.85, 0.95);
    let f = h - h.floor();
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    let [r, g, b] = match h as usize % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8, 255]
}

/// The points and camera frusta of a prediction in glTF axes.
pub fn scene_of(pred: &Prediction, points: &ColoredPoints) -> Result<GlbScene> {
    let (Some(ext), Some(ks)) = (&pred.extrinsics, &pred.intrinsics) else {
        anyhow::bail!("this model predicts no cameras, so the glb has no common frame; drop `glb` from --export");
    };
    let cameras: Vec<(Matrix3x4<f64>, Matrix3<f64>)> = ext.iter().copied().zip(ks.iter().copied()).collect();
    scene_of_cameras(&cameras, pred.width, pred.height, points)
}

/// The points and the frusta of `cameras` (w2c, pixel intrinsics at `width` x `height`) in glTF axes, the first
/// camera's frame as the glTF world (a streamed run's merged cloud and every frame's camera).
pub fn scene_of_cameras(cameras: &[(Matrix3x4<f64>, Matrix3<f64>)], width: usize, height: usize, points: &ColoredPoints) -> Result<GlbScene> {
    ensure!(!cameras.is_empty(), "a glb needs at least one camera");
    let (ext, ks): (Vec<Matrix3x4<f64>>, Vec<Matrix3<f64>>) = cameras.iter().copied().unzip();
    let to4 = |e: &nalgebra::Matrix3x4<f64>| Matrix4::from_fn(|r, c| if r < 3 { e[(r, c)] } else { (c == 3) as u8 as f64 });
    let flip = Matrix4::from_diagonal(&Vector4::new(1.0, -1.0, -1.0, 1.0));
    let uncentred = flip * to4(&ext[0]);
    let moved: Vec<Vector3<f64>> = points.xyz.iter().map(|p| transform(&uncentred, Vector3::new(p[0], p[1], p[2]).cast())).collect();
    let world_to_gltf = Matrix4::new_translation(&-median(&moved)) * uncentred;
    let cast = |p: Vector3<f64>| [p.x as f32, p.y as f32, p.z as f32];
    let xyz: Vec<[f32; 3]> = points.xyz.iter().map(|p| cast(transform(&world_to_gltf, Vector3::new(p[0], p[1], p[2]).cast()))).collect();
    let size = scene_scale(&xyz) * CAMERA_SIZE;
    let mut lines = Vertices::default();
    let (w, h) = ((width - 1) as f64, (height - 1) as f64);
    for (i, (e, k)) in ext.iter().zip(&ks).enumerate() {
        let c2w = to4(e).try_inverse();
        let k_inv = k.try_inverse();
        let (Some(c2w), Some(k_inv)) = (c2w, k_inv) else { anyhow::bail!("camera {i} has a singular w2c or intrinsic matrix") };
        let to_gltf = world_to_gltf * c2w;
        let centre = cast(transform(&to_gltf, Vector3::zeros()));
        // the image corners (pixel indices, as DA3) on the plane z = size
        let corners = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]].map(|[u, v]| {
            let ray = k_inv * Vector3::new(u, v, 1.0);
            cast(transform(&to_gltf, ray / ray.z * size))
        });
        let colour = camera_colour(i, ext.len());
        for j in 0..4 {
            lines.xyz.extend([centre, corners[j], corners[j], corners[(j + 1) % 4]]);
        }
        lines.rgba.extend(std::iter::repeat(colour).take(16));
    }
    let points = Vertices { xyz, rgba: points.rgb.iter().map(|c| [c[0], c[1], c[2], 255]).collect() };
    Ok(GlbScene { points, lines, world_to_gltf })
}

/// Lays out a GLB: 12-byte header, the JSON chunk (space-padded) and the BIN chunk (zero-padded), 4-aligned.
pub fn to_glb_bytes(scene: &GlbScene) -> Result<Vec<u8>> {
    let mut bin: Vec<u8> = Vec::new();
    let (mut views, mut accessors, mut meshes, mut nodes) = (vec![], vec![], vec![], vec![]);
    for (name, v, mode) in [("points", &scene.points, POINTS), ("cameras", &scene.lines, LINES)] {
        ensure!(v.xyz.len() == v.rgba.len(), "glb: {name} has {} positions and {} colours", v.xyz.len(), v.rgba.len());
        ensure!(v.xyz.iter().flatten().all(|x| x.is_finite()), "glb: {name} has a non-finite position");
        if v.xyz.is_empty() {
            continue; // glTF accessors cannot be empty
        }
        // POSITION needs exact bounds (the validator compares them with the data)
        let bound = |pick: fn(f32, f32) -> f32| -> Vec<f64> {
            (0..3).map(|a| v.xyz.iter().map(|p| p[a]).reduce(pick).unwrap() as f64).collect()
        };
        let first = accessors.len();
        let at = bin.len();
        bin.extend(v.xyz.iter().flatten().flat_map(|x| x.to_le_bytes()));
        views.push(json!({"buffer": 0, "byteOffset": at, "byteLength": bin.len() - at, "target": ARRAY_BUFFER}));
        accessors.push(json!({"bufferView": views.len() - 1, "componentType": FLOAT, "count": v.xyz.len(), "type": "VEC3",
                              "min": bound(f32::min), "max": bound(f32::max)}));
        let at = bin.len();
        bin.extend(v.rgba.iter().flatten());
        views.push(json!({"buffer": 0, "byteOffset": at, "byteLength": bin.len() - at, "target": ARRAY_BUFFER}));
        accessors.push(json!({"bufferView": views.len() - 1, "componentType": UNSIGNED_BYTE, "normalized": true,
                              "count": v.rgba.len(), "type": "VEC4"}));
        meshes.push(json!({"name": name, "primitives": [{"attributes": {"POSITION": first, "COLOR_0": first + 1}, "mode": mode}]}));
        nodes.push(json!({"name": name, "mesh": meshes.len() - 1}));
    }
    let m = &scene.world_to_gltf;
    let rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|c| m[(r, c)]).collect()).collect();
    let mut doc = json!({
        "asset": {"version": "2.0", "generator": concat!("nodrift3r ", env!("CARGO_PKG_VERSION"))},
        "scene": 0,
        "scenes": [{"nodes": (0..nodes.len()).collect::<Vec<_>>(), "extras": {"world_to_gltf": rows}}],
        "nodes": nodes,
    });
    if !meshes.is_empty() {
        let obj = doc.as_object_mut().unwrap();
        obj.insert("meshes".into(), Value::from(meshes));
        obj.insert("accessors".into(), Value::from(accessors));
        obj.insert("bufferViews".into(), Value::from(views));
        obj.insert("buffers".into(), json!([{"byteLength": bin.len()}]));
    }
    let mut json_chunk = serde_json::to_vec(&doc)?;
    json_chunk.resize(json_chunk.len().next_multiple_of(4), b' ');
    bin.resize(bin.len().next_multiple_of(4), 0);
    let total = 12 + 8 + json_chunk.len() + if bin.is_empty() { 0 } else { 8 + bin.len() };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&u32::try_from(total)?.to_le_bytes());
    out.extend_from_slice(&(json_chunk.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json_chunk);
    if !bin.is_empty() {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
    }
    Ok(out)
}
