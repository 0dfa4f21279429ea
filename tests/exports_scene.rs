//! `reconstruct --export colmap,transforms`: the posed datasets splatting trainers start from, read back by this
//! project's own readers and by third-party tools (pycolmap, plyfile and plain json in the venv that
//! scripts/fetch_readback_tools.sh installs; the test fails, naming that script, when the venv is missing).
//!
//! One run of the tiny model on the three example photos writes cameras.json, points.ply and both layouts; every
//! reader must see the same cameras (1e-9 relative), the processed images and the `points` export's cloud. The
//! COLMAP export's multi-view tracks are checked on a prediction with exact cameras and depth (the synthetic room),
//! against the views that truly see each point, and through pycolmap's bundle adjustment.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use image::RgbImage;
use nalgebra::{Matrix3, Matrix4, Vector4};
use nodrift3r::data::formats::{colmap, nerfstudio};
use nodrift3r::data::synthetic::{self, CameraPath};
use nodrift3r::data::{Frame, Scene};
use nodrift3r::export::cameras::{read_cameras, CameraRecord};
use nodrift3r::export::points::{colored_points, PointsOptions};
use nodrift3r::export::posed_scene::INIT_MAX_POINTS;
use nodrift3r::prediction::Prediction;
use serde_json::Value;

use common::cli::{repo, temp_dir};
use common::tools_python;

fn reconstruct(out: &Path, model: &str, extra: &[&str]) -> Output {
    common::cli::reconstruct(&[&repo("fixtures/examples")], &repo(model), out, extra)
}

/// The successful run every test reads (made once).
fn exported() -> &'static Path {
    static OUT: OnceLock<PathBuf> = OnceLock::new();
    OUT.get_or_init(|| {
        let out = temp_dir("ok").join("out");
        let o = reconstruct(&out, "fixtures/da3/anyview", &["--export", "cameras,points,colmap,transforms", "--colmap-text"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    })
}

fn cameras() -> Vec<CameraRecord> {
    read_cameras(&exported().join("cameras.json")).unwrap().cameras
}

fn close(what: &str, ours: f64, truth: f64) {
    assert!((ours - truth).abs() <= 1e-9 * truth.abs().max(1.0), "{what}: {ours} vs {truth}");
}

/// A reader's frames are the cameras of cameras.json, in order, with the processed images beside them.
fn assert_same_cameras(scene: &Scene, cams: &[CameraRecord], image_dir: &Path) {
    assert_eq!(scene.frames.len(), cams.len());
    for (f, c) in scene.frames.iter().zip(cams) {
        let Frame { name, image, width, height, k, w2c } = f;
        assert_eq!((name, *width, *height), (&c.name, c.width, c.height));
        assert_eq!(image, &image_dir.join(format!("{}.png", c.name)));
        for (what, ours, truth) in [("fx", k[(0, 0)], c.fx), ("fy", k[(1, 1)], c.fy), ("cx", k[(0, 2)], c.cx), ("cy", k[(1, 2)], c.cy)] {
            close(&format!("{name} {what}"), ours, truth);
        }
        for r in 0..4 {
            for col in 0..4 {
                close(&format!("{name} w2c[{r}][{col}]"), w2c[(r, col)], c.w2c[r][col]);
            }
        }
    }
}

/// (xyz, rgb) records of a `points_ply_bytes` file.
fn read_points_ply(path: &Path) -> Vec<([f32; 3], [u8; 3])> {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    bytes[end..]
        .chunks_exact(15)
        .map(|r| {
            let f = |i: usize| f32::from_le_bytes(r[4 * i..4 * i + 4].try_into().unwrap());
            ([f(0), f(1), f(2)], [r[12], r[13], r[14]])
        })
        .collect()
}

#[test]
fn images_are_the_processed_views_at_the_camera_size() {
    let paths: Vec<PathBuf> = (0..3).map(|i| repo(&format!("fixtures/examples/view_{i}.jpg"))).collect();
    let originals: Vec<_> = paths.iter().map(|p| nodrift3r::preprocess::load_rgb8(p).unwrap()).collect();
    let pre = nodrift3r::preprocess::preprocess(&originals, None, 98, "upper_bound_resize".parse().unwrap()).unwrap();
    for (c, seen) in cameras().iter().zip(&pre.images_u8) {
        for layout in ["colmap", "transforms"] {
            let png = image::open(exported().join(layout).join("images").join(format!("{}.png", c.name))).unwrap().to_rgb8();
            assert_eq!((png.width() as usize, png.height() as usize), (c.width, c.height), "{layout}/{}", c.name);
            assert!(png == *seen, "{layout}/images/{}.png is not the image the model saw", c.name);
        }
    }
}

#[test]
fn own_colmap_reader_sees_the_cameras_binary_and_text() {
    let (out, cams) = (exported(), cameras());
    let scene = colmap::read(&out.join("colmap")).unwrap();
    assert_same_cameras(&scene, &cams, &out.join("colmap/images"));
    // the text model on its own (binary wins when both are present)
    let text = temp_dir("text");
    std::fs::create_dir_all(text.join("sparse/0")).unwrap();
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        std::fs::copy(out.join("colmap/sparse/0").join(f), text.join("sparse/0").join(f)).unwrap();
    }
    std::os::unix::fs::symlink(out.join("colmap/images"), text.join("images")).unwrap();
    let from_text = colmap::read(&text).unwrap();
    assert_same_cameras(&from_text, &cams, &text.join("images"));
    let (bin_pts, text_pts) = (colmap::read_points3d(&out.join("colmap")).unwrap(), colmap::read_points3d(&text).unwrap());
    assert_eq!(bin_pts, text_pts, "text and binary points3D differ");
}

#[test]
fn colmap_points_are_the_points_export_seen_by_two_views_or_more() {
    let out = exported();
    let pts = colmap::read_points3d(&out.join("colmap")).unwrap();
    let ply = read_points_ply(&out.join("points.ply"));
    // 3 views of 98x70 keep far fewer than INIT_MAX_POINTS, so no subsample: the `points` cloud, in its order, less
    // the points no second view confirms (the random-weight model's geometry is meaningless, so which ones is
    // arbitrary; the shape of the tracks is not)
    assert!(!pts.is_empty() && pts.len() <= ply.len(), "{} COLMAP points, {} in points.ply", pts.len(), ply.len());
    let mut rest = ply.iter();
    for (j, p) in pts.iter().enumerate() {
        assert_eq!(p.id, j as u64 + 1);
        assert!(rest.any(|(xyz, rgb)| p.xyz == xyz.map(f64::from) && &p.rgb == rgb), "point {j} is not in points.ply after point {}", j.max(1) - 1);
        let mut images: Vec<u32> = p.track.iter().map(|t| t.0).collect();
        images.sort_unstable();
        images.dedup();
        assert!(p.track.len() >= 2 && images.len() == p.track.len() && images.iter().all(|i| (1..=3).contains(i)), "point {j} track {:?}", p.track);
    }
    assert!(pts.iter().any(|p| p.rgb != pts[0].rgb), "every point has the same colour");
    eprintln!("{} of {} points seen by >= 2 views", pts.len(), ply.len());
}

#[test]
fn own_nerfstudio_reader_sees_the_cameras() {
    let out = exported();
    let scene = nerfstudio::read(&out.join("transforms")).unwrap();
    assert_same_cameras(&scene, &cameras(), &out.join("transforms/images"));
    let json: Value = serde_json::from_slice(&std::fs::read(out.join("transforms/transforms.json")).unwrap()).unwrap();
    assert_eq!(json["ply_file_path"], "sparse_pc.ply");
    assert_eq!(read_points_ply(&out.join("transforms/sparse_pc.ply")), read_points_ply(&out.join("points.ply")));
}

fn third_party_report() -> Value {
    let report = temp_dir("report").join("report.json");
    let o = Command::new(tools_python())
        .arg(repo("scripts/readback_scene_exports.py"))
        .arg(exported())
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "read-back failed: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn pycolmap_and_plyfile_read_the_same_scene() {
    let (report, cams) = (third_party_report(), cameras());
    let ply = read_points_ply(&exported().join("points.ply"));
    let col = &report["colmap"];
    let images = col["images"].as_array().unwrap();
    assert_eq!(images.len(), cams.len());
    for (im, c) in images.iter().zip(&cams) {
        assert_eq!(im["name"], format!("{}.png", c.name));
        let cam = &col["cameras"][im["camera_id"].to_string()];
        assert_eq!((cam["model"].as_str(), cam["width"].as_u64(), cam["height"].as_u64()), (Some("PINHOLE"), Some(c.width as u64), Some(c.height as u64)));
        for (i, truth) in [c.fx, c.fy, c.cx, c.cy].into_iter().enumerate() {
            close(&format!("pycolmap {} param {i}", c.name), f(&cam["params"][i]), truth);
        }
        for r in 0..3 {
            for k in 0..4 {
                close(&format!("pycolmap {} cam_from_world[{r}][{k}]", c.name), f(&im["cam_from_world"][r][k]), c.w2c[r][k]);
            }
        }
    }
    let points = col["points"].as_array().unwrap();
    let ours = colmap::read_points3d(&exported().join("colmap")).unwrap();
    assert_eq!(points.len(), ours.len());
    let total: u64 = images.iter().map(|im| im["num_points2D"].as_u64().unwrap()).sum();
    let observations: usize = ours.iter().map(|p| p.track.len()).sum();
    assert_eq!(total as usize, observations, "one 2D point per track element");
    for (p, q) in points.iter().zip(&ours) {
        // serde_json parses floats to within an ulp, not exactly
        assert!((0..3).all(|i| (f(&p["xyz"][i]) - q.xyz[i]).abs() <= 1e-12 && p["rgb"][i].as_u64() == Some(q.rgb[i] as u64)), "{p} vs {q:?}");
        assert_eq!(p["track_length"].as_u64(), Some(q.track.len() as u64), "pycolmap's track of {q:?}");
    }
    // pycolmap's own projection puts each point on every pixel that observes it (the pose convention is right)
    assert!(f(&col["colmap_max_reprojection_px"]) < 1e-3, "reprojection {}", col["colmap_max_reprojection_px"]);

    let tf = &report["transforms"];
    assert_eq!(tf["camera_model"], "PINHOLE");
    let frames = tf["frames"].as_array().unwrap();
    assert_eq!(frames.len(), cams.len());
    for (fr, c) in frames.iter().zip(&cams) {
        assert_eq!(fr["file_path"], format!("images/{}.png", c.name));
        assert_eq!((fr["w"].as_u64(), fr["h"].as_u64()), (Some(c.width as u64), Some(c.height as u64)));
        for (key, truth) in [("fl_x", c.fx), ("fl_y", c.fy), ("cx", c.cx), ("cy", c.cy)] {
            close(&format!("transforms {} {key}", c.name), f(&fr[key]), truth);
        }
        for r in 0..4 {
            for k in 0..4 {
                close(&format!("transforms {} w2c[{r}][{k}]", c.name), f(&fr["w2c"][r][k]), c.w2c[r][k]);
            }
        }
    }
    assert!(f(&tf["transforms_max_reprojection_px"]) < 1e-3, "OpenGL reprojection {}", tf["transforms_max_reprojection_px"]);
    let cloud = &tf["cloud"];
    assert_eq!(cloud["properties"], serde_json::json!(["x", "y", "z", "red", "green", "blue"]));
    assert_eq!(cloud["xyz"].as_array().unwrap().len(), ply.len());
    let first = &ply[0];
    assert!((0..3).all(|i| (f(&cloud["xyz"][0][i]) - first.0[i] as f64).abs() <= 1e-12 && cloud["rgb"][0][i].as_u64() == Some(first.1[i] as u64)));
}

#[test]
fn bad_requests_fail_before_writing_anything() {
    let dir = temp_dir("bad");
    for (model, extra, needle) in [
        ("fixtures/da3/metric", &["--export", "npz,colmap"][..], "no camera head"),
        ("fixtures/da3/metric", &["--export", "transforms"][..], "no camera head"),
        ("fixtures/da3/anyview", &["--export", "npz,transforms", "--colmap-text"][..], "--colmap-text needs `colmap`"),
    ] {
        let out = dir.join("out");
        let o = reconstruct(&out, model, extra);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{extra:?}: {err}");
        assert!(err.contains(needle) && !err.contains("panicked"), "{extra:?}: {err}");
        let left: Vec<_> = std::fs::read_dir(&out).map(|d| d.map(|e| e.unwrap().file_name()).collect()).unwrap_or_default();
        assert!(left.is_empty(), "{extra:?} left {left:?}");
    }
}

/// The synthetic room ([`synthetic::exact_depth`]) seen by `n` cameras on its orbit path, as a prediction whose
/// cameras and depth are exact: the depth of pixel (col, row) is the room's along the ray through image coordinates
/// (col, row), the lifting's convention, hence `exact_depth`'s pixel-centre offset moved by half a pixel.
fn exact_room_prediction(n: usize, width: usize, height: usize, fov_deg: f64) -> Prediction {
    let f = width as f64 / 2.0 / (fov_deg.to_radians() / 2.0).tan();
    let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
    let k = Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0);
    let w2c: Vec<Matrix4<f64>> = (0..n).map(|i| synthetic::path_pose(CameraPath::Orbit, i, n, &[0.0; 6])).collect();
    let depth: Vec<f32> = w2c.iter().flat_map(|m| synthetic::exact_depth(m, f, f, cx + 0.5, cy + 0.5, width, height)).collect();
    let image = RgbImage::from_fn(width as u32, height as u32, |x, y| image::Rgb([(x * 255 / width as u32) as u8, (y * 255 / height as u32) as u8, 128]));
    let cpu = candle_core::Device::Cpu;
    Prediction {
        names: (0..n).map(|i| format!("frame_{i:05}")).collect(),
        height,
        width,
        images: vec![image; n],
        depth: candle_core::Tensor::from_vec(depth, (n, height, width), &cpu).unwrap(),
        conf: candle_core::Tensor::full(2f32, (n, height, width), &cpu).unwrap(),
        ray: None,
        ray_conf: None,
        sky: None,
        extrinsics: Some(w2c.iter().map(|m| m.fixed_view::<3, 4>(0, 0).into_owned()).collect()),
        intrinsics: Some(vec![k; n]),
        gaussians: None,
        reference_view: 0,
        is_metric: false,
    }
}

/// `--export colmap` of a scene with exact cameras and depth: points join every view that sees them, and COLMAP's
/// bundle adjustment (pycolmap, `scripts/colmap_tracks_ba.py`) uses the tracks: it leaves the exact model where it
/// is, and pulls perturbed cameras back to it with only two frames held.
#[test]
fn colmap_tracks_join_the_views_of_an_exact_scene_and_bundle_adjust() {
    let (n, w, h) = (8, 80, 60);
    let pred = exact_room_prediction(n, w, h, 60.0);
    let dir = temp_dir("tracks");
    for (rel, bytes) in nodrift3r::export::posed_scene::colmap_files(&pred, 0, true).unwrap() {
        let path = dir.join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, bytes).unwrap();
    }
    let model = dir.join("colmap/sparse/0");
    let pts = common::colmap_points_text_equals_binary(&dir.join("colmap"), "tracks-text");

    // the truth: the room is convex and the cameras are inside it, so a point is seen by exactly the views it lies
    // in front of and projects into (the grid hull the bilinear lookup covers); only pixels beside the open front,
    // whose depth is 0, cannot confirm it
    let cams = nodrift3r::export::cameras::cameras_of(&pred).unwrap().cameras;
    let visible = |xyz: [f64; 3]| -> Vec<u32> {
        let x = Vector4::new(xyz[0], xyz[1], xyz[2], 1.0);
        let sees = |c: &CameraRecord| {
            let cam = Matrix4::from_fn(|r, k| c.w2c[r][k]) * x;
            let (u, v) = (c.fx * cam.x / cam.z + c.cx, c.fy * cam.y / cam.z + c.cy);
            // (slack for the lifting view's own border pixels, which the f32 points reproject to within 1e-6 px)
            let inside = |x: f64, n: usize| (-1e-4..=(n - 1) as f64 + 1e-4).contains(&x);
            cam.z > 0.0 && inside(u, w) && inside(v, h)
        };
        cams.iter().enumerate().filter(|(_, c)| sees(c)).map(|(i, _)| i as u32 + 1).collect()
    };
    // every lifted point (all pixels pass: exact depth > 0 except the open front, uniform confidence) that two views
    // or more truly see should be in the model, with (nearly) all of those views
    let lifted = colored_points(&pred, &PointsOptions { max_points: INIT_MAX_POINTS, ..Default::default() }).unwrap();
    let multi = lifted.xyz.iter().filter(|p| visible(p.map(f64::from)).len() >= 2).count();
    let (mut seen, mut truly) = (0usize, 0usize);
    for p in &pts {
        let vis = visible(p.xyz);
        assert!(p.track.iter().all(|t| vis.contains(&t.0)), "point {} observed where it is not visible: {:?} vs {vis:?}", p.id, p.track);
        seen += p.track.len();
        truly += vis.len();
    }
    let recall = seen as f64 / truly as f64;
    let mean = seen as f64 / pts.len() as f64;
    eprintln!(
        "{} lifted points, {multi} seen by >= 2 views, {} kept; {seen} observations of the kept points' {truly} true ones (recall {recall:.4}), mean track {mean:.3}",
        lifted.xyz.len(),
        pts.len()
    );
    assert!(pts.len() <= multi && pts.len() as f64 >= 0.98 * multi as f64, "{} points kept of {multi} seen by >= 2 views", pts.len());
    assert!(recall > 0.98, "the 1 % depth check drops true observations: recall {recall}");
    assert!(mean > 2.0, "mean track {mean}");

    common::assert_bundle_adjustment_uses_the_tracks(&model, &pts, &dir.join("ba.json"));
}

/// One view has nothing to bundle-adjust: its model keeps every lifted point, each with its one observation.
#[test]
fn a_single_view_colmap_model_keeps_its_points() {
    let pred = exact_room_prediction(1, 40, 30, 60.0);
    let dir = temp_dir("single");
    for (rel, bytes) in nodrift3r::export::posed_scene::colmap_files(&pred, 0, false).unwrap() {
        let path = dir.join(rel);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, bytes).unwrap();
    }
    let pts = colmap::read_points3d(&dir.join("colmap")).unwrap();
    let lifted = colored_points(&pred, &PointsOptions { max_points: INIT_MAX_POINTS, ..Default::default() }).unwrap();
    assert_eq!(pts.len(), lifted.xyz.len());
    for (j, (p, xyz)) in pts.iter().zip(&lifted.xyz).enumerate() {
        assert_eq!(p.xyz, xyz.map(f64::from));
        assert_eq!(p.track, [(1, j as u32)], "point {}", p.id); // the image lists its 2D points in point order
    }
}
