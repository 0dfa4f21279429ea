//! `reconstruct --export colmap,transforms`: the posed datasets splatting trainers start from, read back by this
//! project's own readers and by third-party tools (pycolmap, plyfile and plain json in the venv that
//! scripts/fetch_readback_tools.sh installs; the test fails, naming that script, when the venv is missing).
//!
//! One run of the tiny model on the three example photos writes cameras.json, points.ply and both layouts; every
//! reader must see the same cameras (1e-9 relative), the processed images and the `points` export's cloud.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use nodrift3r::data::formats::{colmap, nerfstudio};
use nodrift3r::data::{Frame, Scene};
use nodrift3r::export::cameras::{read_cameras, CameraRecord};
use serde_json::Value;

const FETCH_SCRIPT: &str = "scripts/fetch_readback_tools.sh";

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn reconstruct(out: &Path, model: &str, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_nodrift3r"))
        .arg("reconstruct")
        .arg(repo("fixtures/examples"))
        .arg("--model")
        .arg(repo(model))
        .arg("-o")
        .arg(out)
        .args(["--process-res", "98", "--threads", "2"])
        .args(extra)
        .output()
        .unwrap()
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nodrift3r-scene-exports-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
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
fn colmap_points_are_the_points_export_with_one_observation_each() {
    let out = exported();
    let pts = colmap::read_points3d(&out.join("colmap")).unwrap();
    let ply = read_points_ply(&out.join("points.ply"));
    // 3 views of 98x70 keep far fewer than INIT_MAX_POINTS, so no subsample: the same cloud as `points`
    assert!(!pts.is_empty() && pts.len() == ply.len(), "{} COLMAP points, {} in points.ply", pts.len(), ply.len());
    for (j, (p, (xyz, rgb))) in pts.iter().zip(&ply).enumerate() {
        assert_eq!(p.id, j as u64 + 1);
        assert_eq!(p.xyz, xyz.map(f64::from), "point {j}");
        assert_eq!(&p.rgb, rgb, "point {j} colour");
        assert!(p.track.len() == 1 && (1..=3).contains(&p.track[0].0), "point {j} track {:?}", p.track);
    }
    assert!(pts.iter().any(|p| p.rgb != pts[0].rgb), "every point has the same colour");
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

/// The read-back venv's python: `$NODRIFT3R_TOOLS_VENV`, else `$XDG_CACHE_HOME/nodrift3r/venv-tools` (absolute
/// only), else `~/.cache/nodrift3r/venv-tools`, as the fetch script installs it.
fn tools_python() -> PathBuf {
    let venv = match (std::env::var_os("NODRIFT3R_TOOLS_VENV"), std::env::var_os("XDG_CACHE_HOME")) {
        (Some(v), _) => PathBuf::from(v),
        (None, Some(x)) if Path::new(&x).is_absolute() => PathBuf::from(x).join("nodrift3r/venv-tools"),
        _ => PathBuf::from(std::env::var_os("HOME").expect("HOME is not set")).join(".cache/nodrift3r/venv-tools"),
    };
    let python = venv.join("bin/python");
    let ok = Command::new(&python).args(["-c", "import pycolmap, plyfile, numpy"]).output().is_ok_and(|o| o.status.success());
    assert!(ok, "{} cannot import pycolmap, plyfile and numpy: run {FETCH_SCRIPT} first", python.display());
    python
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
    assert_eq!(points.len(), ply.len());
    let total: u64 = images.iter().map(|im| im["num_points2D"].as_u64().unwrap()).sum();
    assert_eq!(total as usize, ply.len(), "one 2D observation per point");
    for (p, (xyz, rgb)) in points.iter().zip(&ply) {
        // serde_json parses floats to within an ulp, not exactly
        assert!((0..3).all(|i| (f(&p["xyz"][i]) - xyz[i] as f64).abs() <= 1e-12 && p["rgb"][i].as_u64() == Some(rgb[i] as u64)), "{p} vs {xyz:?} {rgb:?}");
    }
    // pycolmap's own projection puts each point on the pixel that observed it (the pose convention is right)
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
