//! Scene readers against fixtures/scenes (written by scripts/make_scene_fixtures.py: pycolmap for COLMAP, numpy
//! for the other formats' expected values), and the errors on bad data.

use nodrift3r::data::dataset::{load_dataset, validate};
use nodrift3r::data::formats::{colmap, nerfstudio};
use nodrift3r::data::Scene;
use serde_json::Value;
use std::path::{Path, PathBuf};

fn scenes_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/scenes")
}

/// A fresh copy of fixture scene `name` (a folder, or a RE10K `.txt` with its image folder) to break.
fn scratch(tag: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nodrift3r-data-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let src = scenes_dir().join(name);
    if src.is_file() {
        std::fs::copy(&src, dir.join(name)).unwrap();
        copy_dir(&src.with_extension(""), &dir.join(name).with_extension(""));
    } else {
        copy_dir(&src, &dir.join(name));
    }
    dir.join(name)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &dest)
        } else {
            std::fs::copy(&p, &dest).unwrap();
        }
    }
}

fn load(path: &Path) -> anyhow::Result<Vec<Scene>> {
    load_dataset(&[path.to_path_buf()])
}

fn load_one(path: &Path) -> Scene {
    let mut scenes = load(path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
    assert_eq!(scenes.len(), 1);
    scenes.pop().unwrap()
}

fn err_of<T: std::fmt::Debug>(r: anyhow::Result<T>) -> String {
    format!("{:#}", r.expect_err("expected an error"))
}

fn assert_has(msg: &str, parts: &[&str]) {
    eprintln!("MSG: {msg}");
    for p in parts {
        assert!(msg.contains(p), "error `{msg}` does not mention `{p}`");
    }
}

/// Compares a scene with its expected.json entry (image paths relative to `base`) to 1e-9.
fn check(scene: &Scene, key: &str, base: &Path) {
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(scenes_dir().join("expected.json")).unwrap()).unwrap();
    let frames = expected[key].as_array().unwrap_or_else(|| panic!("expected.json has no {key}"));
    assert_eq!(scene.frames.len(), frames.len(), "{key}: frame count");
    for (f, e) in scene.frames.iter().zip(frames) {
        assert_eq!(f.name, e["name"].as_str().unwrap(), "{key}: order / names");
        assert_eq!(f.image, base.join(e["image"].as_str().unwrap()), "{key}: image path");
        assert_eq!((f.width as u64, f.height as u64), (e["width"].as_u64().unwrap(), e["height"].as_u64().unwrap()));
        let close = |what: &str, ours: &[f64], rows: &Value| {
            let theirs: Vec<f64> = rows
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|r| r.as_array().unwrap())
                .map(|v| v.as_f64().unwrap())
                .collect();
            // nalgebra iterates column-major: compare as row-major
            let n = (theirs.len() as f64).sqrt() as usize;
            for (i, t) in theirs.iter().enumerate() {
                let o = ours[(i % n) * n + i / n];
                assert!((o - t).abs() <= 1e-9, "{key} `{}` {what}[{}][{}]: {o} vs {t}", f.name, i / n, i % n);
            }
        };
        close("K", f.k.as_slice(), &e["k"]);
        close("w2c", f.w2c.as_slice(), &e["w2c"]);
    }
}

#[test]
fn colmap_text_and_binary_match_pycolmap() {
    for key in ["colmap_text", "colmap_bin"] {
        let dir = scenes_dir().join(key);
        let scene = load_one(&dir);
        assert_eq!(scene.name, key);
        check(&scene, key, &dir);
        // the other accepted entry points: sparse/ and sparse/0 themselves
        for inner in ["sparse", "sparse/0"] {
            let s = load_one(&dir.join(inner));
            assert_eq!((s.name.as_str(), &s.frames), (key, &scene.frames), "{key} via {inner}");
        }
    }
}

#[test]
fn nerfstudio_cameras_json_and_re10k_match_numpy() {
    for key in ["nerfstudio_shared", "nerfstudio_per_frame", "nerfstudio_dl3dv", "cameras_json"] {
        let dir = scenes_dir().join(key);
        check(&load_one(&dir), key, &dir);
    }
    check(
        &load_one(&scenes_dir().join("nerfstudio_shared/transforms.json")),
        "nerfstudio_shared",
        &scenes_dir().join("nerfstudio_shared"),
    );
    check(&load_one(&scenes_dir().join("re10k_scene.txt")), "re10k_scene", &scenes_dir());
}

#[test]
fn folder_of_scenes_and_list_files() {
    let all = load_dataset(&[scenes_dir()]).unwrap();
    let names: Vec<&str> = all.iter().map(|s| s.name.as_str()).collect();
    // bad/ is no scene and is not recursed into; re10k_scene/ (the images) is skipped, re10k_scene.txt read
    assert_eq!(
        names,
        [
            "cameras_json",
            "colmap_bin",
            "colmap_text",
            "nerfstudio_dl3dv",
            "nerfstudio_per_frame",
            "nerfstudio_shared",
            "re10k_scene"
        ]
    );
    validate(&all, 3).unwrap();

    let dir = scratch("list", "colmap_text").parent().unwrap().to_path_buf();
    let inner = dir.join("inner.list");
    std::fs::write(
        &inner,
        format!("# absolute entries work too\n{}\n", scenes_dir().join("re10k_scene.txt").display()),
    )
    .unwrap();
    let list = dir.join("train.txt");
    std::fs::write(&list, "# scenes\ncolmap_text\n\n  inner.list  \n").unwrap();
    let scenes = load(&list).unwrap();
    assert_eq!(scenes.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(), ["colmap_text", "re10k_scene"]);

    std::fs::write(&list, "colmap_text\nnot_there\n").unwrap();
    assert_has(&err_of(load(&list)), &["train.txt:2", "not_there", "no such file"]);
    std::fs::write(&inner, "train.txt\n").unwrap(); // a cycle: train.txt -> inner.list -> train.txt
    std::fs::write(&list, "inner.list\n").unwrap();
    assert_has(&err_of(load(&list)), &["train.txt: the list includes itself"]);
}

#[test]
fn missing_truncated_and_mismatched_images() {
    let dir = scratch("images", "colmap_text");
    let img = dir.join("images/frame_2.png");
    std::fs::remove_file(&img).unwrap();
    let scenes = load(&dir).unwrap();
    assert_has(&err_of(validate(&scenes, 1)), &["frame_2.png", "missing image", "frame `frame_2`"]);

    std::fs::write(&img, &std::fs::read(dir.join("images/frame_3.png")).unwrap()[..10]).unwrap();
    assert_has(&err_of(validate(&scenes, 1)), &["frame_2.png", "unreadable image"]);

    image::RgbImage::new(16, 16).save(&img).unwrap();
    assert_has(&err_of(validate(&scenes, 1)), &["frame_2.png", "16x16", "24x16"]);

    // formats that need the image's size at load time fail there, naming the frame
    let txt = scratch("re10k-missing", "re10k_scene.txt");
    std::fs::remove_file(txt.with_extension("").join("33367000.png")).unwrap();
    assert_has(&err_of(load(&txt)), &["re10k_scene.txt:3", "timestamp 33367000"]);
    let ns = scratch("ns-missing", "nerfstudio_dl3dv");
    std::fs::remove_file(ns.join("images_4/frame_00002.png")).unwrap();
    assert_has(&err_of(load(&ns)), &["transforms.json", "images/frame_00002.png", "images_4/"]);
}

#[test]
fn unsupported_cameras() {
    let bad = scenes_dir().join("bad/colmap_opencv");
    assert_has(&err_of(colmap::read(&bad)), &["cameras.bin", "camera 1", "OPENCV", "image_undistorter"]);

    let dir = scratch("radial", "colmap_text");
    let cams = dir.join("sparse/0/cameras.txt");
    let text = std::fs::read_to_string(&cams)
        .unwrap()
        .replace("2 SIMPLE_PINHOLE 24 16 20 12.5 7.5", "2 SIMPLE_RADIAL 24 16 20 12.5 7.5 0.01");
    std::fs::write(&cams, text).unwrap();
    assert_has(&err_of(load(&dir)), &["cameras.txt", "camera 2", "SIMPLE_RADIAL", "undistort"]);

    let dir = scratch("ns-distorted", "nerfstudio_shared");
    let json = dir.join("transforms.json");
    let text = std::fs::read_to_string(&json).unwrap().replacen("\"k2\": 0.0", "\"k2\": 0.05", 1);
    std::fs::write(&json, text).unwrap();
    assert_has(&err_of(nerfstudio::read(&dir)), &["transforms.json", "k2 = 0.05", "undistort"]);
    let text = std::fs::read_to_string(&json).unwrap().replace("\"OPENCV\"", "\"OPENCV_FISHEYE\"");
    std::fs::write(&json, text).unwrap();
    assert_has(&err_of(nerfstudio::read(&dir)), &["transforms.json", "OPENCV_FISHEYE"]);
}

#[test]
fn hostile_and_truncated_binary_models() {
    let dir = scratch("hostile", "colmap_bin");
    let images = dir.join("sparse/0/images.bin");
    let good = std::fs::read(&images).unwrap();
    let mut bytes = good.clone();
    bytes[..8].copy_from_slice(&1_000_000_000u64.to_le_bytes());
    std::fs::write(&images, &bytes).unwrap();
    assert_has(&err_of(load(&dir)), &["images.bin", "claims 1000000000 images"]);

    // the first image's 2D point count (after id, 7 doubles, camera id and `frame_10.png\0`)
    let at = 8 + 4 + 56 + 4 + "frame_10.png".len() + 1;
    let mut bytes = good.clone();
    bytes[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&images, &bytes).unwrap();
    assert_has(&err_of(load(&dir)), &["images.bin", "claims 18446744073709551615 2D points"]);

    std::fs::write(&images, &good[..good.len() / 2]).unwrap();
    assert_has(&err_of(load(&dir)), &["images.bin", "truncated"]);

    std::fs::write(&images, &good).unwrap();
    let cameras = dir.join("sparse/0/cameras.bin");
    let mut bytes = std::fs::read(&cameras).unwrap();
    bytes[..8].copy_from_slice(&1_000_000_000u64.to_le_bytes());
    std::fs::write(&cameras, &bytes).unwrap();
    assert_has(&err_of(load(&dir)), &["cameras.bin", "claims 1000000000 cameras"]);
}

#[test]
fn dataset_level_checks() {
    assert_has(&err_of(validate(&[], 1)), &["no scenes"]);
    assert_has(&err_of(load_dataset(&[])), &["no dataset given"]);
    let empty = std::env::temp_dir().join(format!("nodrift3r-data-empty-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    assert_has(&err_of(load(&empty)), &["nodrift3r-data-empty", "no scenes here"]);

    let scene = load_one(&scenes_dir().join("colmap_text"));
    assert_has(&err_of(validate(std::slice::from_ref(&scene), 6)), &["colmap_text", "has 4 frames", "--views needs at least 6"]);
    assert_has(&err_of(validate(&[scene.clone(), scene.clone()], 1)), &["listed more than once"]);

    let broken = |f: &dyn Fn(&mut Scene)| {
        let mut s = scene.clone();
        f(&mut s);
        err_of(validate(&[s], 1))
    };
    assert_has(&broken(&|s| s.frames[1].name = s.frames[0].name.clone()), &["two frames are named `frame_1`"]);
    assert_has(&broken(&|s| s.frames[0].k[(0, 0)] = -1.0), &["frame_1.png", "focal lengths must be positive"]);
    assert_has(&broken(&|s| s.frames[0].w2c[(0, 3)] = f64::NAN), &["frame_1.png", "non-finite"]);
    assert_has(&broken(&|s| s.frames[0].w2c[(0, 0)] *= 2.0), &["frame_1.png", "not a rigid transform"]);
}
