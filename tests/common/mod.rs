//! Shared helpers of the parity tests: reference traces recorded by scripts/make_da3_fixtures.py.
#![allow(dead_code)]

pub mod cli;
pub mod schedule_fixture;
pub mod train;

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub fn fixture_dir(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(rel)
}

/// The device the network tests run on: `NODRIFT3R_TEST_DEVICE` = `cpu` (the default), `cuda` or `cuda:N` (a build
/// with `--features cuda`, e.g. `NODRIFT3R_TEST_DEVICE=cuda cargo test --release --features cuda --test parity`).
/// f32 matmuls on CUDA keep full f32 precision: TF32 is off (candle's default, set here so no test depends on it).
pub fn test_device() -> Device {
    static DEVICE: OnceLock<Device> = OnceLock::new();
    DEVICE
        .get_or_init(|| {
            let spec = std::env::var("NODRIFT3R_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
            let device: nodrift3r::pipeline::ComputeDevice =
                spec.parse().unwrap_or_else(|e| panic!("NODRIFT3R_TEST_DEVICE: {e:#}"));
            candle_core::cuda::set_gemm_reduced_precision_f32(false);
            device.candle().unwrap_or_else(|e| panic!("NODRIFT3R_TEST_DEVICE={spec}: {e:#}"))
        })
        .clone()
}

/// A tolerance measured on the CPU, widened for the test device: x1 on the CPU, x10 on CUDA (cuBLAS and candle's
/// CUDA kernels sum in other orders and use the GPU's libm, so the last-ulp differences that the bounds cover
/// grow; TF32 stays off).
pub fn device_tol(cpu_tol: f32) -> f32 {
    if test_device().is_cpu() {
        cpu_tol
    } else {
        10.0 * cpu_tol
    }
}

/// The named tensors of one reference trace file.
pub struct Trace {
    pub name: String,
    pub tensors: HashMap<String, Tensor>,
}

impl Trace {
    pub fn load(rel: &str) -> Result<Self> {
        let path = fixture_dir(rel);
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu)
            .with_context(|| format!("cannot read the reference trace {}", path.display()))?;
        Ok(Self { name: rel.to_string(), tensors: tensors.into_iter().collect() })
    }

    pub fn get(&self, key: &str) -> Result<Tensor> {
        self.tensors.get(key).cloned().with_context(|| format!("{}: trace has no `{key}`", self.name))
    }

    pub fn has(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    pub fn index(&self, key: &str) -> Result<usize> {
        let t = self.get(key)?.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?;
        ensure!(t.len() == 1, "{}: `{key}` is not a scalar", self.name);
        Ok(t[0] as usize)
    }
}

pub fn host(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Max |a - b| relative to the reference tensor's max magnitude; the element counts must agree
/// (leading batch axes of 1 are ignored by flattening).
pub fn rel_err(ours: &Tensor, reference: &Tensor) -> f32 {
    assert_eq!(ours.elem_count(), reference.elem_count(), "element count: ours {:?}, reference {:?}", ours.dims(), reference.dims());
    let (a, b) = (host(ours), host(reference));
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

pub fn assert_close(what: &str, ours: &Tensor, reference: &Tensor, tol: f32) -> f32 {
    let e = rel_err(ours, reference);
    eprintln!("{what}: relative error {e:.2e}");
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.0e}");
    e
}

pub fn assert_slices_close(what: &str, ours: &[f64], reference: &[f64], tol: f64) {
    assert_eq!(ours.len(), reference.len(), "{what}: length");
    let scale = reference.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-6);
    let e = ours.iter().zip(reference).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / scale;
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.0e}");
}

/// The read-back venv's python: `$NODRIFT3R_TOOLS_VENV`, else `$XDG_CACHE_HOME/nodrift3r/venv-tools` (absolute
/// only), else `~/.cache/nodrift3r/venv-tools`, as the fetch script installs it.
pub fn tools_python() -> PathBuf {
    let venv = match (std::env::var_os("NODRIFT3R_TOOLS_VENV"), std::env::var_os("XDG_CACHE_HOME")) {
        (Some(v), _) => PathBuf::from(v),
        (None, Some(x)) if Path::new(&x).is_absolute() => PathBuf::from(x).join("nodrift3r/venv-tools"),
        _ => PathBuf::from(std::env::var_os("HOME").expect("HOME is not set")).join(".cache/nodrift3r/venv-tools"),
    };
    let python = venv.join("bin/python");
    let ok = Command::new(&python).args(["-c", "import pycolmap, plyfile, numpy"]).output().is_ok_and(|o| o.status.success());
    assert!(ok, "{} cannot import pycolmap, plyfile and numpy: run scripts/fetch_readback_tools.sh first", python.display());
    python
}

/// A GLB's JSON and BIN chunks, after checking its framing.
pub fn read_glb(bytes: &[u8]) -> (serde_json::Value, &[u8]) {
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap()) as usize;
    assert_eq!((&bytes[..4], u32_at(4), u32_at(8)), (&b"glTF"[..], 2, bytes.len()));
    let json_len = u32_at(12);
    assert_eq!((&bytes[16..20], json_len % 4), (&b"JSON"[..], 0));
    let doc: serde_json::Value = serde_json::from_slice(&bytes[20..20 + json_len]).unwrap();
    let bin_at = 20 + json_len;
    assert_eq!(&bytes[bin_at + 4..bin_at + 8], b"BIN\0");
    (doc, &bytes[bin_at + 8..bin_at + 8 + u32_at(bin_at)])
}

/// The bytes of accessor `a` (tightly packed, as the writer lays them out).
pub fn glb_accessor<'a>(doc: &serde_json::Value, bin: &'a [u8], a: usize) -> (&'a [u8], usize) {
    let acc = &doc["accessors"][a];
    let view = &doc["bufferViews"][acc["bufferView"].as_u64().unwrap() as usize];
    let (at, len) = (view["byteOffset"].as_u64().unwrap() as usize, view["byteLength"].as_u64().unwrap() as usize);
    (&bin[at..at + len], acc["count"].as_u64().unwrap() as usize)
}

/// A COLMAP model's points (`colmap_dir` holds `sparse/0` with binary and text files), read from the binary files and
/// again from the text ones alone (copied into a scratch folder `tag`, so the reader cannot prefer the binary ones):
/// both must agree.
pub fn colmap_points_text_equals_binary(colmap_dir: &Path, tag: &str) -> Vec<nodrift3r::data::formats::colmap::Point3D> {
    use nodrift3r::data::formats::colmap::read_points3d;
    let pts = read_points3d(colmap_dir).unwrap();
    let text = cli::temp_dir(tag);
    for f in ["cameras.txt", "images.txt", "points3D.txt"] {
        std::fs::copy(colmap_dir.join("sparse/0").join(f), text.join(f)).unwrap();
    }
    assert_eq!(read_points3d(&text).unwrap(), pts, "text and binary points3D differ");
    let _ = std::fs::remove_dir_all(&text);
    pts
}

/// Bundle-adjusts the COLMAP model `model` (a `sparse/0` folder whose points are `pts`) with pycolmap
/// (`scripts/colmap_tracks_ba.py`, report written to `report`) and checks what multi-view tracks give BA: pycolmap
/// sees the same points and observations, every observation is the point's projection; as exported BA has nothing
/// to undo and must not drift; with poses and points perturbed, the tracks tie the moved cameras to the two held ones
/// and BA converges back to the exported poses.
pub fn assert_bundle_adjustment_uses_the_tracks(model: &Path, pts: &[nodrift3r::data::formats::colmap::Point3D], report: &Path) {
    let o = Command::new(tools_python()).arg(cli::repo("scripts/colmap_tracks_ba.py")).arg(model).arg(report).output().unwrap();
    assert!(o.status.success(), "pycolmap BA failed: {}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(report).unwrap()).unwrap();
    eprintln!("{}", serde_json::to_string_pretty(&r).unwrap());
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    let t = &r["tracks"];
    let observations: usize = pts.iter().map(|p| p.track.len()).sum();
    assert_eq!((t["points"].as_u64(), t["observations"].as_u64()), (Some(pts.len() as u64), Some(observations as u64)));
    assert!(t["min_track_length"].as_u64() >= Some(2) && f(&t["mean_track_length"]) > 2.0, "{t}");
    assert!(f(&t["max_reprojection_px"]) < 1e-3, "{t}");
    let a = &r["as_exported"];
    let (before, after) = (f(&a["mean_reprojection_px_before"]), f(&a["mean_reprojection_px_after"]));
    // (both are the f32 points' round-off, ~1e-7 px; BA moves it by as much)
    assert!(before < 1e-5 && after <= before + 1e-6, "{a}");
    assert!(f(&a["pose_change"]["max_rotation_deg"]) < 1e-3 && f(&a["pose_change"]["max_centre_distance"]) < 1e-4, "{a}");
    let p = &r["perturbed"];
    assert!(p["termination"] == "CONVERGENCE" && p["usable"] == true, "{p}");
    let (before, after) = (f(&p["mean_reprojection_px_before"]), f(&p["mean_reprojection_px_after"]));
    assert!(before > 1.0 && after < 1e-2, "{p}");
    assert!(f(&p["pose_offset_before"]["max_rotation_deg"]) > 0.9, "{p}");
    let spread = f(&p["camera_spread"]);
    assert!(f(&p["pose_offset_after"]["max_rotation_deg"]) < 0.01 && f(&p["pose_offset_after"]["max_centre_distance"]) < 1e-3 * spread, "{p}");
}
