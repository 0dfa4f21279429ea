//! `reconstruct` on videos and posed scenes. Videos are made here by ffmpeg (`apt-get install ffmpeg`): frame n is
//! a flat colour with red = 8n, so a decoded frame tells which frame of the video it is.

mod common;

use common::cli::*;
use nodrift3r::inputs::video::{self, Sampling};
use nodrift3r::inputs::{collect, InputOptions};
use std::path::{Path, PathBuf};
use std::process::Command;

/// A 64x48, 10 fps, 3 s (30 frames) video in `dir`, encoded with `codec`, optionally tagged with a rotation.
fn make_video(dir: &Path, name: &str, codec: &[&str], rotate: Option<i32>) -> PathBuf {
    let path = dir.join(name);
    let mut c = Command::new("ffmpeg");
    c.args(["-v", "error", "-nostdin", "-y", "-f", "lavfi", "-i", "nullsrc=s=64x48:r=10:d=3,geq=r='N*8':g=128:b=40"]);
    c.args(codec).args(["-pix_fmt", "yuv420p"]);
    let encoded = if rotate.is_some() { dir.join(format!("unrotated_{name}")) } else { path.clone() };
    let out = c.arg(&encoded).output().expect("the tests need the ffmpeg program: apt-get install ffmpeg");
    assert!(out.status.success(), "ffmpeg: {}", String::from_utf8_lossy(&out.stderr));
    if let Some(r) = rotate {
        // FFmpeg 5.1 writes the rotation (a display matrix) only when remuxing, not while encoding
        let out = Command::new("ffmpeg")
            .args(["-v", "error", "-nostdin", "-y", "-i"])
            .arg(&encoded)
            .args(["-c", "copy", "-metadata:s:v:0", &format!("rotate={r}")])
            .arg(&path)
            .output()
            .unwrap();
        assert!(out.status.success(), "ffmpeg: {}", String::from_utf8_lossy(&out.stderr));
    }
    path
}

const H264: &[&str] = &["-c:v", "libx264"];

fn cameras(out: &Path) -> Vec<serde_json::Value> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    v["cameras"].as_array().unwrap().clone()
}

fn names(out: &Path) -> Vec<String> {
    cameras(out).iter().map(|c| c["name"].as_str().unwrap().to_string()).collect()
}

#[test]
fn video_frames_are_sampled_by_fps_and_by_count() {
    let dir = temp_dir("video");
    let clip = make_video(&dir, "clip.mp4", H264, None);
    let out = dir.join("fps");
    let o = reconstruct(&[&clip], &tiny_model(), &out, &["--fps", "2", "--export", "cameras,npz"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want: Vec<String> = [0, 5, 10, 15, 20, 25].iter().map(|i| format!("clip_{i:06}")).collect();
    assert_eq!(names(&out), want, "one frame every 0.5 s of a 10 fps video");
    let err = stderr(&o);
    assert!(err.contains("clip.mp4: 64x48, 10.000 fps, 30 frames; took 6 at 0.00-2.50 s"), "{err}");
    assert!(err.contains("reconstructed 6 view(s) at 98x70"), "{err}");
    assert!(cameras(&out).iter().all(|c| (c["width"].as_u64(), c["height"].as_u64()) == (Some(98), Some(70))));

    let out = dir.join("count");
    let o = reconstruct(&[&clip], &tiny_model(), &out, &["--max-frames", "4", "--export", "cameras"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(names(&out), ["clip_000000", "clip_000010", "clip_000019", "clip_000029"], "first to last frame");
    // the default takes every frame of a video shorter than 32 frames; a video mixes with photos
    let out = dir.join("default");
    let photo = repo("fixtures/examples/view_0.jpg");
    let o = reconstruct(&[&photo, &clip], &tiny_model(), &out, &["--export", "cameras"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = names(&out);
    assert_eq!((got.len(), got[0].as_str(), got[1].as_str(), got[30].as_str()), (31, "view_0", "clip_000000", "clip_000029"));
    let o = reconstruct(&[&clip], &tiny_model(), &dir.join("both"), &["--fps", "2", "--max-frames", "3"]);
    assert!(!o.status.success() && stderr(&o).contains("cannot be used with"), "{}", stderr(&o));
}

/// The decoded files are the sampled frames themselves (their colour gives their index), of the video's size,
/// in every container; the temporary folder goes with the frames.
#[test]
fn decoded_frames_are_the_sampled_frames_in_every_container() {
    let dir = temp_dir("containers");
    let vp9 = ["-c:v", "libvpx-vp9", "-deadline", "realtime"];
    let mpeg4 = ["-c:v", "mpeg4", "-q:v", "2"];
    for (name, codec) in [("a.mp4", H264), ("b.mov", H264), ("c.mkv", H264), ("d.webm", &vp9[..]), ("e.avi", &mpeg4[..])] {
        let clip = make_video(&dir, name, codec, None);
        let frames = video::extract(&clip, Sampling::MaxFrames(4)).unwrap();
        assert_eq!(frames.indices, [0, 10, 19, 29], "{name}");
        assert_eq!(frames.timestamps(), [0.0, 1.0, 1.9, 2.9], "{name}");
        for (path, idx) in frames.paths.iter().zip(&frames.indices) {
            let im = image::open(path).unwrap().to_rgb8();
            assert_eq!(im.dimensions(), (64, 48), "{name}");
            let red = im.pixels().map(|p| p[0] as f64).sum::<f64>() / (64.0 * 48.0);
            assert!((red - 8.0 * *idx as f64).abs() < 4.0, "{name}: frame {idx} has red {red}");
            let stem = Path::new(name).file_stem().unwrap().to_str().unwrap();
            assert_eq!(path.file_name().unwrap().to_str().unwrap(), format!("{stem}_{idx:06}.png"));
        }
        let tmp = frames.dir.path().to_path_buf();
        drop(frames);
        assert!(!tmp.exists(), "{name}: the frames folder is removed");
    }
}

#[test]
fn rotated_video_gives_upright_frames() {
    let dir = temp_dir("rotated");
    let clip = make_video(&dir, "portrait.mp4", H264, Some(90));
    let frames = video::extract(&clip, Sampling::Fps(1.0)).unwrap();
    assert_eq!(frames.info.rotation.rem_euclid(180), 90, "{:?}", frames.info);
    assert_eq!(frames.info.display_size(), (48, 64));
    assert_eq!(frames.indices, [0, 10, 20]);
    for p in &frames.paths {
        assert_eq!(image::image_dimensions(p).unwrap(), (48, 64), "ffmpeg turns the frames upright");
    }
}

#[test]
fn missing_ffmpeg_is_named_with_its_package() {
    let dir = temp_dir("noffmpeg");
    let clip = dir.join("clip.mp4");
    std::fs::write(&clip, b"not decoded: ffprobe is not found first").unwrap();
    let empty = dir.join("empty-path");
    std::fs::create_dir_all(&empty).unwrap();
    let out = dir.join("out");
    let mut c = bin();
    c.env("PATH", &empty).arg("reconstruct").arg(&clip).arg("--model").arg(tiny_model()).arg("-o").arg(&out);
    let o = c.output().unwrap();
    assert_clean_failure(&o, &out, &["clip.mp4", "`ffprobe`", "not installed", "apt-get install ffmpeg"]);
}

#[test]
fn broken_videos_are_named() {
    let dir = temp_dir("badvideo");
    let junk = dir.join("junk.mp4");
    std::fs::write(&junk, (0..4000u32).map(|i| (i * 7919 % 251) as u8).collect::<Vec<_>>()).unwrap();
    let good = std::fs::read(make_video(&dir, "good.mp4", H264, None)).unwrap();
    let cut = dir.join("cut.mp4");
    std::fs::write(&cut, &good[..good.len() / 2]).unwrap();
    let audio = dir.join("audio.mkv");
    let made = Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-y", "-f", "lavfi", "-i", "sine=d=1", "-c:a", "flac"])
        .arg(&audio)
        .status()
        .unwrap();
    assert!(made.success());
    for (file, needle) in [(&junk, "not a readable video"), (&cut, "not a readable video"), (&audio, "no video stream")] {
        let out = dir.join("out");
        let o = reconstruct(&[file], &tiny_model(), &out, &[]);
        let name = file.file_name().unwrap().to_str().unwrap();
        assert_clean_failure(&o, &out, &[name, needle]);
    }
}

/// The frames of a scene in the reader's order, and the cameras file the scene gives them.
fn scene_views(scene: &Path) -> (Vec<PathBuf>, serde_json::Value) {
    let views = collect(&[scene.to_path_buf()], &InputOptions { use_known_cameras: true, ..Default::default() }).unwrap();
    (views.paths, serde_json::to_value(views.cameras.unwrap()).unwrap())
}

#[test]
fn scene_images_are_the_views_in_order() {
    let dir = temp_dir("scene-order");
    for (scene, want) in [
        ("colmap_text", vec!["frame_1", "frame_2", "frame_3", "frame_10"]),
        ("colmap_bin/sparse/0", vec!["frame_1", "frame_2", "frame_3", "frame_10"]),
        ("nerfstudio_shared/transforms.json", vec!["frame_00001", "frame_00002", "frame_00003", "frame_00004"]),
        ("nerfstudio_dl3dv", vec!["frame_00001", "frame_00002", "frame_00003", "frame_00004"]),
    ] {
        let path = repo("fixtures/scenes").join(scene);
        let out = dir.join(scene.replace('/', "_"));
        let o = reconstruct(&[&path], &tiny_model(), &out, &["--export", "cameras,npz"]);
        assert!(o.status.success(), "{scene}: {}", stderr(&o));
        assert_eq!(names(&out), want, "{scene}");
        // pose-free: the same as the scene's image files given one by one
        let (images, _) = scene_views(&path);
        let files = dir.join(format!("{}-files", scene.replace('/', "_")));
        let refs: Vec<&Path> = images.iter().map(|p| p.as_path()).collect();
        let o = reconstruct(&refs, &tiny_model(), &files, &["--export", "cameras,npz"]);
        assert!(o.status.success(), "{scene}: {}", stderr(&o));
        assert_same_outputs(&out, &files, scene);
    }
}

fn assert_same_outputs(a: &Path, b: &Path, what: &str) {
    for f in ["cameras.json", "results.npz"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{what}: {f} differs");
    }
}

/// `--use-known-cameras` on a scene is `--cameras` with the scene's cameras: the same cameras out (the given
/// extrinsics kept: those of pycolmap's / the transforms' ground truth in expected.json; the intrinsics rescaled
/// alike). Equal to rounding, not bit for bit: serde_json (without its `float_roundtrip` feature) parses some
/// 17-digit numbers of the cameras file one ulp off.
#[test]
fn known_scene_cameras_take_the_cameras_json_path() {
    let dir = temp_dir("scene-known");
    let expected: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo("fixtures/scenes/expected.json")).unwrap()).unwrap();
    for scene in ["colmap_text", "colmap_bin", "nerfstudio_per_frame", "nerfstudio_dl3dv"] {
        let path = repo("fixtures/scenes").join(scene);
        let out = dir.join(scene);
        let o = reconstruct(&[&path], &tiny_model(), &out, &["--use-known-cameras", "--export", "cameras,npz"]);
        assert!(o.status.success(), "{scene}: {}", stderr(&o));
        let (images, known) = scene_views(&path);
        let known_file = dir.join(format!("{scene}.json"));
        std::fs::write(&known_file, serde_json::to_vec(&known).unwrap()).unwrap();
        let refs: Vec<&Path> = images.iter().map(|p| p.as_path()).collect();
        let files = dir.join(format!("{scene}-files"));
        let o = reconstruct(&refs, &tiny_model(), &files, &["--cameras", known_file.to_str().unwrap(), "--export", "cameras,npz"]);
        assert!(o.status.success(), "{scene}: {}", stderr(&o));
        assert_same_cameras(&out, &files, scene);
        let size = |d: &Path| std::fs::metadata(d.join("results.npz")).unwrap().len();
        assert_eq!(size(&out), size(&files), "{scene}: results.npz holds the same arrays");
        for (got, truth) in cameras(&out).iter().zip(expected[scene].as_array().unwrap()) {
            assert_eq!(got["name"], truth["name"]);
            for r in 0..4 {
                for c in 0..4 {
                    let (g, t) = (got["w2c"][r][c].as_f64().unwrap(), truth["w2c"][r][c].as_f64().unwrap());
                    assert!((g - t).abs() < 1e-12, "{scene} `{}` w2c[{r}][{c}]: {g} vs {t}", truth["name"]);
                }
            }
        }
    }
}

fn assert_same_cameras(a: &Path, b: &Path, what: &str) {
    let (a, b) = (cameras(a), cameras(b));
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(&b) {
        for key in ["name", "width", "height"] {
            assert_eq!(x[key], y[key], "{what}: {key}");
        }
        let numbers = |c: &serde_json::Value| -> Vec<f64> {
            let k = ["fx", "fy", "cx", "cy"].map(|n| c[n].as_f64().unwrap());
            k.into_iter().chain(c["w2c"].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))).collect()
        };
        for (u, v) in numbers(x).iter().zip(numbers(y)) {
            assert!((u - v).abs() <= 1e-12 * u.abs().max(1.0), "{what} `{}`: {u} vs {v}", x["name"]);
        }
    }
}

/// A scene copied to a scratch folder, for breaking it.
fn copy_scene(name: &str, tag: &str) -> PathBuf {
    let dest = temp_dir(tag).join(name);
    let status = Command::new("cp").arg("-r").arg(repo("fixtures/scenes").join(name)).arg(&dest).status().unwrap();
    assert!(status.success());
    dest
}

#[test]
fn missing_and_wrong_scene_images_are_named() {
    let scene = copy_scene("colmap_text", "scene-bad");
    let frame = scene.join("images/frame_3.png");
    let out = scene.parent().unwrap().join("out");
    std::fs::remove_file(&frame).unwrap();
    let o = reconstruct(&[&scene], &tiny_model(), &out, &[]);
    assert_clean_failure(&o, &out, &["images/frame_3.png", "missing image"]);
    std::fs::write(&frame, b"not a png").unwrap();
    let o = reconstruct(&[&scene], &tiny_model(), &out, &["--use-known-cameras"]);
    assert_clean_failure(&o, &out, &["images/frame_3.png", "unreadable image"]);
    image::RgbImage::new(10, 10).save(&frame).unwrap();
    let o = reconstruct(&[&scene], &tiny_model(), &out, &["--use-known-cameras"]);
    assert_clean_failure(&o, &out, &["images/frame_3.png", "the image is 10x10 but its camera", "24x16"]);

    let ns = copy_scene("nerfstudio_shared", "scene-bad-ns");
    std::fs::remove_file(ns.join("images/frame_00002.png")).unwrap();
    let o = reconstruct(&[&ns.join("transforms.json")], &tiny_model(), &out, &[]);
    assert_clean_failure(&o, &out, &["transforms.json", "images/frame_00002.png"]);
}

#[test]
fn known_cameras_need_exactly_one_scene() {
    let dir = temp_dir("scene-one");
    let out = dir.join("out");
    let scene = repo("fixtures/scenes/colmap_text");
    let o = reconstruct(&[&repo("fixtures/examples")], &tiny_model(), &out, &["--use-known-cameras"]);
    assert_clean_failure(&o, &out, &["--use-known-cameras takes one input", "fixtures/examples"]);
    let o = reconstruct(&[&scene, &repo("fixtures/scenes/colmap_bin")], &tiny_model(), &out, &["--use-known-cameras"]);
    assert_clean_failure(&o, &out, &["--use-known-cameras takes one input", "colmap_bin"]);
    let o = reconstruct(&[&scene], &tiny_model(), &out, &["--use-known-cameras", "--cameras", "x.json"]);
    assert!(!o.status.success() && stderr(&o).contains("cannot be used with"), "{}", stderr(&o));
}
