//! `nodrift3r render`: a reconstruction's Gaussians and cameras back to images, orbits, depth, and
//! clear errors on bad input. Most tests use the CPU reference; the GPU-vs-CPU comparison asks for
//! `--renderer gpu` and so fails (rather than comparing the CPU with itself) when no adapter exists
//! (lavapipe: `apt-get install mesa-vulkan-drivers libvulkan1`).

use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::cli::{bin, repo, stderr, temp_dir};

fn render(args: &[&str], scene: &Path, out: &Path) -> Output {
    bin().arg("render").arg(scene).arg("-o").arg(out).args(args).output().unwrap()
}

/// A scene and its cameras from the bundled tiny model.
fn reconstruction(tag: &str) -> PathBuf {
    let out = temp_dir(tag).join("recon");
    let o = bin()
        .arg("reconstruct")
        .arg(repo("fixtures/examples/view_0.jpg"))
        .arg(repo("fixtures/examples/view_1.jpg"))
        .args(["--model"])
        .arg(repo("fixtures/da3/anyview"))
        .args(["--process-res", "98", "--export", "gs_ply,cameras", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

#[test]
fn renders_every_camera_depth_and_an_orbit() {
    let recon = reconstruction("views");
    let out = recon.parent().unwrap().join("frames");
    let cams = recon.join("cameras.json");
    let o = render(&["--cameras", cams.to_str().unwrap(), "--depth", "--orbit", "4", "--renderer", "cpu"], &recon.join("gaussians.ply"), &out);
    assert!(o.status.success(), "{}", stderr(&o));
    for name in ["view_0", "view_1"] {
        let img = image::open(out.join(format!("{name}.png"))).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (98, 70));
        let lit = img.pixels().filter(|p| p.0 != [0, 0, 0]).count();
        assert!(lit > 98 * 70 / 2, "{name}: only {lit} pixels covered from its own camera");
        let depth = image::open(out.join(format!("{name}_depth.png"))).unwrap();
        assert_eq!(depth.color(), image::ColorType::L16);
    }
    for i in 0..4 {
        assert!(out.join(format!("orbit_{i:03}.png")).is_file());
    }
    let gif = std::fs::read(out.join("orbit.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
    let frames = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(gif)).unwrap();
    assert_eq!(image::AnimationDecoder::into_frames(frames).count(), 4);
    let scale: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("depth_scale.json")).unwrap()).unwrap();
    assert!(scale["scale"].as_f64().unwrap() > 0.0);
}

#[test]
fn gpu_and_cpu_renderers_agree() {
    let recon = reconstruction("agree");
    let cams = recon.join("cameras.json");
    let mut images = Vec::new();
    // `gpu`, not `auto`: auto falls back to the CPU reference without an adapter, and the test would then
    // compare the CPU with itself. Without an adapter this must fail.
    for renderer in ["gpu", "cpu"] {
        let out = recon.parent().unwrap().join(renderer);
        let o = render(&["--cameras", cams.to_str().unwrap(), "--renderer", renderer], &recon.join("gaussians.ply"), &out);
        assert!(o.status.success(), "--renderer {renderer} failed (no GPU adapter?): {}", stderr(&o));
        assert!(!stderr(&o).contains("CPU reference instead"), "--renderer {renderer} fell back to the CPU: {}", stderr(&o));
        images.push(image::open(out.join("view_0.png")).unwrap().to_rgb8());
    }
    let max_diff = images[0].as_raw().iter().zip(images[1].as_raw()).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
    assert!(max_diff <= 1, "renderers differ by {max_diff} levels");
}

#[test]
fn background_fills_empty_pixels() {
    let dir = temp_dir("background");
    // one small Gaussian in front of the default camera, everything else is background
    let g = splat_wgpu::Gaussians {
        means: vec![[0.0, 0.0, 4.0]],
        quats_wxyz: vec![[1.0, 0.0, 0.0, 0.0]],
        scales: vec![[0.05, 0.05, 0.05]],
        opacities: vec![0.9],
        sh: vec![[1.0, 1.0, 1.0]],
        sh_degree: 0,
    };
    let scene = dir.join("one.ply");
    splat_wgpu::ply::write_ply(&scene, &g).unwrap();
    let cams = dir.join("cams.json");
    std::fs::write(
        &cams,
        r#"{"cameras": [{"name": "front", "width": 64, "height": 48, "fx": 60, "fy": 60, "cx": 32, "cy": 24,
            "w2c": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#,
    )
    .unwrap();
    let out = dir.join("out");
    let o = render(&["--cameras", cams.to_str().unwrap(), "--background", "0,0.5,1", "--renderer", "cpu"], &scene, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(out.join("front.png")).unwrap().to_rgb8();
    assert_eq!(img.get_pixel(0, 0).0, [0, 128, 255]);
    assert_ne!(img.get_pixel(32, 24).0, [0, 128, 255], "the Gaussian covers the centre");
}

#[test]
fn bad_render_inputs_are_clear_errors() {
    let dir = temp_dir("bad");
    let out = dir.join("out");
    let cams = dir.join("cams.json");
    std::fs::write(&cams, r#"{"cameras": [{"name": "a", "width": 0, "height": 48, "fx": 60, "fy": 60, "cx": 32, "cy": 24, "w2c": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}"#).unwrap();
    let not_ply = dir.join("scene.ply");
    std::fs::write(&not_ply, b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n").unwrap();
    let recon = reconstruction("bad");
    let scene = recon.join("gaussians.ply");
    for (args, scene, needle) in [
        (vec!["--orbit", "3"], dir.join("missing.ply"), "missing.ply"),
        (vec!["--orbit", "3"], not_ply.clone(), "scene.ply"),
        (vec!["--cameras", cams.to_str().unwrap()], scene.clone(), "cams.json"),
        (vec!["--orbit", "2", "--background", "2,0,0"], scene.clone(), "--background"),
        (vec![], scene.clone(), "nothing to render"),
    ] {
        let o = render(&args, &scene, &out);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(needle) && !err.contains("panicked"), "{args:?}: {err}");
        assert!(!out.exists() || std::fs::read_dir(&out).unwrap().next().is_none(), "{args:?} left files");
    }
}
