//! The synthetic scene generator: deterministic from its seed, and its three layouts (cameras.json, nerfstudio
//! transforms.json, COLMAP text) read back by the dataset readers as the same cameras.

mod common;

use nodrift3r::data::dataset::load_dataset;
use nodrift3r::data::synthetic::{generate_as, CameraPath, Layout, SyntheticSpec};

fn spec(path: CameraPath, seed: u64) -> SyntheticSpec {
    SyntheticSpec {
        frames: 6,
        width: 40,
        height: 30,
        path,
        fov_deg: 65.0,
        texture: common::fixture_dir("examples/view_1.jpg"),
        resolution: 40,
        seed,
    }
}

#[test]
fn every_layout_reads_back_as_the_generated_cameras() {
    let root = std::env::temp_dir().join(format!("nodrift3r-synth-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    for path in [CameraPath::Forward, CameraPath::Orbit, CameraPath::Drift, CameraPath::Loop] {
        for (layout, name) in [(Layout::CamerasJson, "cameras"), (Layout::Transforms, "transforms"), (Layout::Colmap, "colmap")] {
            let dir = root.join(format!("{path:?}-{name}"));
            let truth = generate_as(&spec(path, 4), &dir, layout).unwrap();
            let scenes = load_dataset(&[dir.clone()]).unwrap();
            assert_eq!(scenes.len(), 1);
            let frames = &scenes[0].frames;
            assert_eq!(frames.len(), 6, "{path:?} {name}");
            for (f, c) in frames.iter().zip(&truth.cameras) {
                assert_eq!(f.name, c.name);
                assert_eq!((f.width, f.height), (c.width, c.height));
                let k_err = [(f.k[(0, 0)], c.fx), (f.k[(1, 1)], c.fy), (f.k[(0, 2)], c.cx), (f.k[(1, 2)], c.cy)]
                    .iter()
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                let t_err = (0..4).flat_map(|r| (0..4).map(move |k| (r, k))).map(|(r, k)| (f.w2c[(r, k)] - c.w2c[r][k]).abs()).fold(0.0, f64::max);
                assert!(k_err < 1e-9 && t_err < 1e-9, "{path:?} {name} {}: K {k_err:e}, w2c {t_err:e}", f.name);
                assert!(f.image.is_file());
            }
            let depth = candle_core::safetensors::load(dir.join("depth.safetensors"), &candle_core::Device::Cpu).unwrap();
            let d = depth["frame_00000"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(d.len(), 40 * 30);
            assert!(d.iter().filter(|v| **v > 0.3 && **v < 8.0).count() > 1000, "the room fills the view at plausible depths");
        }
    }
    // deterministic: the same seed gives the same bytes, another seed another drift
    let a = root.join("a");
    let b = root.join("b");
    let c = root.join("c");
    generate_as(&spec(CameraPath::Drift, 7), &a, Layout::CamerasJson).unwrap();
    generate_as(&spec(CameraPath::Drift, 7), &b, Layout::CamerasJson).unwrap();
    generate_as(&spec(CameraPath::Drift, 8), &c, Layout::CamerasJson).unwrap();
    let read = |d: &std::path::Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(read(&a, "cameras.json"), read(&b, "cameras.json"));
    assert_eq!(read(&a, "frame_00003.png"), read(&b, "frame_00003.png"));
    assert_ne!(read(&a, "cameras.json"), read(&c, "cameras.json"));
    std::fs::remove_dir_all(&root).unwrap();
}
