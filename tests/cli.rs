//! The `nodrift3r reconstruct` command on good and bad input: outputs readable by their formats' rules,
//! and for every bad input one clear message naming the file, a non-zero exit, no panic and no output.

mod common;

use common::cli::*;
use std::path::{Path, PathBuf};

fn example(i: usize) -> PathBuf {
    repo(&format!("fixtures/examples/view_{i}.jpg"))
}

#[test]
fn directory_of_views_gives_all_outputs() {
    let out = temp_dir("ok").join("out");
    let o = reconstruct(&[&repo("fixtures/examples")], &tiny_model(), &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("reconstructed 3 view(s) at 98x70"), "summary line: {err}");
    let npz = std::fs::read(out.join("results.npz")).unwrap();
    assert_eq!(&npz[..2], b"PK", "npz is a zip archive");
    for name in ["depth.npy", "conf.npy", "extrinsics.npy", "intrinsics.npy", "image.npy", "ray.npy", "ray_conf.npy"] {
        assert!(npz.windows(name.len()).any(|w| w == name.as_bytes()), "results.npz lacks {name}");
    }
    let cams: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    let list = cams["cameras"].as_array().unwrap();
    assert_eq!(list.len(), 3);
    assert_eq!(list[0]["name"], "view_0");
    assert_eq!(list[0]["w2c"][3], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
    let ply = std::fs::read(out.join("points.ply")).unwrap();
    let header_end = ply.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8_lossy(&ply[..header_end]);
    let count: usize = header.lines().find(|l| l.starts_with("element vertex")).unwrap()[15..].trim().parse().unwrap();
    assert!(count > 0 && count <= 3 * 98 * 70, "point count {count}");
    assert_eq!(ply.len() - header_end, count * 15, "binary body of x,y,z float + r,g,b uchar");
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

#[test]
fn one_view_works() {
    let out = temp_dir("one").join("out");
    let o = reconstruct(&[&example(0)], &tiny_model(), &out, &["--export", "npz,cameras"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("results.npz").is_file() && out.join("cameras.json").is_file());
}

#[test]
fn grayscale_rgba_16bit_and_mixed_sizes_are_converted() {
    let dir = temp_dir("formats");
    image::GrayImage::from_fn(120, 90, |x, y| image::Luma([((x * 2 + y) % 256) as u8])).save(dir.join("a_gray.png")).unwrap();
    image::RgbaImage::from_fn(100, 80, |x, y| image::Rgba([x as u8, y as u8, 90, 128])).save(dir.join("b_rgba.png")).unwrap();
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_fn(110, 70, |x, y| image::Rgb([(x * 500) as u16, (y * 900) as u16, 30000]))
        .save(dir.join("c_16bit.png"))
        .unwrap();
    let out = dir.join("out");
    let o = reconstruct(&[&dir], &tiny_model(), &out, &["--export", "cameras"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cams: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    let list = cams["cameras"].as_array().unwrap();
    assert_eq!(list.len(), 3);
    // mixed sizes are centre-cropped to the smallest processed size
    for c in list {
        assert_eq!((c["width"].as_u64(), c["height"].as_u64()), (list[0]["width"].as_u64(), list[0]["height"].as_u64()));
    }
}

#[test]
fn empty_directory_is_a_clear_error() {
    let dir = temp_dir("empty");
    let input = dir.join("nothing_here");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::write(input.join("notes.txt"), "not an image").unwrap();
    let out = dir.join("out");
    let o = reconstruct(&[&input], &tiny_model(), &out, &[]);
    assert_clean_failure(&o, &out, &["nothing_here", "contains no images"]);
}

#[test]
fn missing_input_is_a_clear_error() {
    let dir = temp_dir("missing");
    let out = dir.join("out");
    let o = reconstruct(&[&dir.join("no_such.png")], &tiny_model(), &out, &[]);
    assert_clean_failure(&o, &out, &["no_such.png"]);
}

#[test]
fn non_image_and_truncated_image_are_clear_errors() {
    let dir = temp_dir("bad-images");
    let fake = dir.join("fake.png");
    std::fs::write(&fake, b"this is text, not a PNG").unwrap();
    let out = dir.join("out");
    let o = reconstruct(&[&example(0), &fake], &tiny_model(), &out, &[]);
    assert_clean_failure(&o, &out, &["fake.png"]);

    let full = std::fs::read(example(1)).unwrap();
    let cut = dir.join("cut.jpg");
    std::fs::write(&cut, &full[..full.len() / 3]).unwrap();
    let o = reconstruct(&[&example(0), &cut], &tiny_model(), &out, &[]);
    assert_clean_failure(&o, &out, &["cut.jpg"]);
}

fn copy_model(tag: &str) -> PathBuf {
    let d = temp_dir(tag).join("model");
    std::fs::create_dir_all(&d).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(tiny_model().join(f), d.join(f)).unwrap();
    }
    d
}

#[test]
fn missing_and_corrupt_models_are_clear_errors() {
    let dir = temp_dir("models");
    let out = dir.join("out");
    let o = reconstruct(&[&example(0)], &dir.join("no_model_here"), &out, &[]);
    assert_clean_failure(&o, &out, &["no_model_here"]);

    let m = copy_model("no-weights");
    std::fs::remove_file(m.join("model.safetensors")).unwrap();
    let o = reconstruct(&[&example(0)], &m, &out, &[]);
    assert_clean_failure(&o, &out, &["model.safetensors"]);

    let m = copy_model("corrupt-weights");
    std::fs::write(m.join("model.safetensors"), b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}").unwrap();
    let o = reconstruct(&[&example(0)], &m, &out, &[]);
    assert_clean_failure(&o, &out, &["model.safetensors"]);

    let m = copy_model("corrupt-config");
    std::fs::write(m.join("config.json"), b"{\"model_name\": ").unwrap();
    let o = reconstruct(&[&example(0)], &m, &out, &[]);
    assert_clean_failure(&o, &out, &["config.json"]);
}

fn edit_config(model: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = model.join("config.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

#[test]
fn weights_that_do_not_fit_the_architecture_are_named() {
    let out = temp_dir("shapes").join("out");
    // the head's fusion width no longer matches the stored tensors
    let m = copy_model("wrong-shape");
    edit_config(&m, |v| v["config"]["head"]["features"] = serde_json::json!(16));
    let o = reconstruct(&[&example(0)], &m, &out, &[]);
    assert_clean_failure(&o, &out, &["model.safetensors", "has shape", "the model expects"]);

    // without the Gaussian head in the config, its stored tensors are unexpected
    let m = copy_model("unexpected");
    edit_config(&m, |v| {
        let c = v["config"].as_object_mut().unwrap();
        c.remove("gs_head");
        c.remove("gs_adapter");
    });
    let o = reconstruct(&[&example(0)], &m, &out, &[]);
    assert_clean_failure(&o, &out, &["unexpected tensor", "gs_head"]);
}

#[test]
fn offline_repo_id_fails_fast_with_a_hint() {
    let dir = temp_dir("offline");
    let out = dir.join("out");
    let mut c = bin();
    c.env("HF_HOME", dir.join("hf")).env("HF_HUB_OFFLINE", "1");
    let o = c
        .args(["reconstruct"])
        .arg(example(0))
        .args(["--model", "depth-anything/DA3-LARGE-1.1", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    assert_clean_failure(&o, &out, &["depth-anything/DA3-LARGE-1.1", "--model /path/to/that/folder"]);
}

#[test]
fn bad_options_are_rejected() {
    let out = temp_dir("options").join("out");
    for (flag, value, needle) in [
        ("--process-res-method", "sideways", "sideways"),
        ("--ref-view-strategy", "best", "best"),
        ("--export", "obj", "obj"),
    ] {
        let o = reconstruct(&[&example(0)], &tiny_model(), &out, &[flag, value]);
        assert_clean_failure(&o, &out, &[needle]);
    }
}

#[test]
fn repo_id_resolves_from_the_hf_cache_offline() {
    // hf-hub's cache layout: $HF_HOME/hub/models--<owner>--<name>/{refs/main, snapshots/<commit>/...}
    let dir = temp_dir("hf-cache");
    let repo = dir.join("hf/hub/models--test-org--da3-tiny");
    let snapshot = repo.join("snapshots/0123456789abcdef");
    std::fs::create_dir_all(&snapshot).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), "0123456789abcdef").unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(tiny_model().join(f), snapshot.join(f)).unwrap();
    }
    let out = dir.join("out");
    let o = bin()
        .env("HF_HOME", dir.join("hf"))
        .env("HF_HUB_OFFLINE", "1")
        .arg("reconstruct")
        .arg(example(0))
        .args(["--model", "test-org/da3-tiny", "--process-res", "98", "--export", "cameras", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("cameras.json").is_file());
}

#[test]
fn gaussians_export_reads_back_as_a_3dgs_ply() {
    let out = temp_dir("gs").join("out");
    let o = reconstruct(&[&example(0), &example(1)], &tiny_model(), &out, &["--export", "gs_ply,cameras"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let g = splat_wgpu::ply::read_ply(&out.join("gaussians.ply")).unwrap();
    // 2 views of 98x70 minus a 2-pixel border, minus the deepest 10 % of each view
    let interior = 2 * (98 - 2 * 3) * (70 - 2 * 2);
    assert!(g.len() > interior * 8 / 10 && g.len() <= interior, "{} Gaussians of {interior}", g.len());
    assert!(g.means.iter().flatten().all(|v| v.is_finite()));
    assert!(g.opacities.iter().all(|&o| (0.0..=1.0).contains(&o)));
}

/// `--export depth`: one float32 [H, W] .npy per view, equal to results.npz's depth of that view.
#[test]
fn depth_maps_export_one_npy_per_view_equal_to_the_npz_depth() {
    let out = temp_dir("depth").join("out");
    let o = reconstruct(&[&example(0), &example(1)], &tiny_model(), &out, &["--export", "depth,npz"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let npz = candle_core::Tensor::read_npz(out.join("results.npz")).unwrap();
    let depth = &npz.iter().find(|(k, _)| k == "depth").unwrap().1;
    for (i, name) in ["view_0", "view_1"].iter().enumerate() {
        let d = candle_core::Tensor::read_npy(out.join("depth").join(format!("{name}.npy"))).unwrap();
        assert_eq!(d.to_vec2::<f32>().unwrap(), depth.get(i).unwrap().to_vec2::<f32>().unwrap(), "{name}");
    }
}

#[test]
fn exports_the_model_cannot_make_fail_before_writing_anything() {
    let out = temp_dir("metric").join("out");
    let o = reconstruct(&[&example(0)], &repo("fixtures/da3/metric"), &out, &["--export", "npz,cameras"]);
    assert_clean_failure(&o, &out, &["no camera head"]);
    let o = reconstruct(&[&example(0)], &tiny_model(), &out, &["--export", "npz", "--use-ray-pose"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = reconstruct(&[&example(0)], &repo("fixtures/da3/swiglu"), &out.join("gs"), &["--export", "gs_ply"]);
    assert_clean_failure(&o, &out.join("gs"), &["no Gaussian head"]);
}

#[test]
fn known_cameras_condition_the_model_and_are_kept() {
    let dir = temp_dir("conditioned");
    let cams: Vec<serde_json::Value> = (0..3)
        .map(|i| {
            serde_json::json!({
                "name": format!("view_{i}"), "width": 370, "height": 250,
                "fx": 330.0, "fy": 332.0, "cx": 184.0, "cy": 126.0,
                "w2c": [[1.0, 0.0, 0.0, -0.2 * i as f64], [0.0, 1.0, 0.0, 0.05 * (i * i) as f64], [0.0, 0.0, 1.0, 0.1 + 0.03 * i as f64], [0.0, 0.0, 0.0, 1.0]]
            })
        })
        .collect();
    let cam_file = dir.join("known.json");
    std::fs::write(&cam_file, serde_json::to_vec(&serde_json::json!({ "cameras": cams })).unwrap()).unwrap();
    let out = dir.join("out");
    let o = reconstruct(&[&repo("fixtures/examples")], &tiny_model(), &out, &["--export", "cameras", "--cameras", cam_file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    for (i, c) in got["cameras"].as_array().unwrap().iter().enumerate() {
        // the given extrinsics are kept; the intrinsics follow the resize 370x250 -> 98x70 (rows scaled)
        assert_eq!(c["w2c"], cams[i]["w2c"], "view {i}");
        let fx = c["fx"].as_f64().unwrap();
        assert!((fx - 330.0 * 98.0 / 370.0).abs() < 1e-3 * fx, "fx {fx}");
    }
    // two views: the Sim(3) is undetermined, the scale falls back to the centre spread (with a warning)
    let o = reconstruct(&[&example(0), &example(1)], &tiny_model(), &dir.join("two"), &["--export", "cameras", "--cameras", cam_file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("camera-centre spread"), "{}", stderr(&o));
    // a camera for a different image size is refused with the camera's name
    let mut wrong = cams.clone();
    wrong[1]["width"] = serde_json::json!(640);
    std::fs::write(&cam_file, serde_json::to_vec(&serde_json::json!({ "cameras": wrong })).unwrap()).unwrap();
    let out2 = dir.join("out2");
    let o = reconstruct(&[&repo("fixtures/examples")], &tiny_model(), &out2, &["--cameras", cam_file.to_str().unwrap()]);
    assert_clean_failure(&o, &out2, &["view_1", "640x250"]);
}

#[test]
fn bench_ops_times_every_piece_of_a_block() {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_nodrift3r"))
        .args(["bench", "--ops", "--preset", "da3-small", "--views", "2", "--res", "56", "--repeats", "1", "--threads", "1"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    let pieces = [
        "block per view", "block across views", "qkv", "proj", "fc1", "fc2", "qkv q8_0 (candle)", "fc1 q8_0 (candle)", "qkv int8 (ours)",
        "fc1 int8 (ours)", "proj int8 (ours)", "fc2 int8 (ours)", "gelu", "layernorm",
        "attention per view", "attention across views",
    ];
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), pieces.len(), "{out}");
    for (line, piece) in lines.iter().zip(pieces) {
        let (head, time) = line.rsplit_once(' ').and_then(|(h, _ms)| h.trim_end().rsplit_once(' ')).expect(line);
        assert!(head.starts_with("da3-small ops, 2 views: ") && head.contains(piece), "{line}");
        let ms: f64 = time.parse().unwrap_or_else(|_| panic!("{line}"));
        assert!(ms > 0.0 && ms.is_finite(), "{line}");
    }
}

/// `NODRIFT3R_GENERIC_OPS=1` announces itself in one stderr line, runs the whole reconstruction on the device-generic
/// paths (a CPU kernel would be an error naming it) and gives the fast paths' cameras to float precision.
#[test]
fn generic_ops_mode_announces_itself_and_reconstructs_the_same_cameras() {
    let dir = temp_dir("generic-mode");
    let cameras = |out: &Path| -> Vec<f64> {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
        v["cameras"].as_array().unwrap().iter().flat_map(|c| {
            let w2c = c["w2c"].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect::<Vec<_>>();
            w2c.into_iter().chain(["fx", "fy", "cx", "cy"].map(|k| c[k].as_f64().unwrap()))
        }).collect()
    };
    let fast = reconstruct(&[&repo("fixtures/examples")], &tiny_model(), &dir.join("fast"), &["--export", "cameras"]);
    assert!(fast.status.success(), "{}", stderr(&fast));
    assert!(!stderr(&fast).contains("generic ops"), "{}", stderr(&fast));
    let mut c = bin();
    c.arg("reconstruct").arg(repo("fixtures/examples")).arg("--model").arg(tiny_model()).arg("-o").arg(dir.join("generic"));
    let generic = c.args(["--process-res", "98", "--threads", "2", "--export", "cameras"]).env("NODRIFT3R_GENERIC_OPS", "1").output().unwrap();
    let err = stderr(&generic);
    assert!(generic.status.success(), "{err}");
    assert_eq!(err.lines().filter(|l| l.contains("generic ops")).count(), 1, "one announcement line: {err}");
    let (a, b) = (cameras(&dir.join("fast")), cameras(&dir.join("generic")));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-3 * x.abs().max(1.0), "fast {x} vs generic {y}");
    }
    // `--dtype int8` on the generic path (what a CUDA tensor takes): the int8 kernels are CPU-only, so the linears
    // take the generic f32 product and give the generic f32 run's cameras exactly
    let mut c = bin();
    c.arg("reconstruct").arg(repo("fixtures/examples")).arg("--model").arg(tiny_model()).arg("-o").arg(dir.join("generic-int8"));
    let int8 = c.args(["--process-res", "98", "--threads", "2", "--export", "cameras", "--dtype", "int8"]).env("NODRIFT3R_GENERIC_OPS", "1").output().unwrap();
    assert!(int8.status.success(), "{}", stderr(&int8));
    assert_eq!(cameras(&dir.join("generic-int8")), b, "int8 on the generic path changed the result");
}

#[test]
fn an_unknown_attention_kernel_name_is_a_clear_error() {
    let dir = temp_dir("attention-kernel");
    for value in ["avx1024", ""] {
        let out = dir.join(format!("out-{}", value.len()));
        let mut c = bin();
        c.arg("reconstruct").arg(repo("fixtures/examples")).arg("--model").arg(tiny_model()).arg("-o").arg(&out);
        let o = c.args(["--process-res", "98"]).env("NODRIFT3R_ATTENTION", value).output().unwrap();
        assert_clean_failure(&o, &out, &["NODRIFT3R_ATTENTION", "unknown"]);
    }
}

#[test]
fn an_unknown_int8_kernel_name_is_a_clear_error() {
    let dir = temp_dir("int8-kernel");
    for (value, needle) in [("vnni9000", "not a kernel"), ("", "not a kernel")] {
        let out = dir.join(format!("out-{}", value.len()));
        let mut c = bin();
        c.arg("reconstruct").arg(repo("fixtures/examples")).arg("--model").arg(tiny_model()).arg("-o").arg(&out);
        let o = c.args(["--process-res", "98", "--dtype", "int8"]).env("NODRIFT3R_INT8_KERNEL", value).output().unwrap();
        assert_clean_failure(&o, &out, &["NODRIFT3R_INT8_KERNEL", needle]);
    }
}
