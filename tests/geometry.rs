//! Geometry parity tests. Reference values come from fixtures/geometry/*.safetensors
//! (scripts/make_geometry_fixtures.py, run on the reference package) and fixtures/da3/
//! (the reference ray → pose solver, with its recorded torch.randperm tables).

#[path = "../src/geometry/mod.rs"]
#[allow(dead_code)]
mod geometry;

use anyhow::{bail, Context, Result};
use geometry::rotation::{project_to_so3, to_homogeneous, top_3x4};
use geometry::*;
use nalgebra::{DMatrix, Matrix3, Matrix3x4, Matrix4, Vector3};
use safetensors::{Dtype, SafeTensors};
use std::path::PathBuf;

struct Fixture {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Fixture {
    fn open(rel: &str) -> Self {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(rel);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()));
        Fixture { path, bytes }
    }

    fn has(&self, name: &str) -> bool {
        SafeTensors::deserialize(&self.bytes).unwrap().names().contains(&name)
    }

    fn names(&self) -> Vec<String> {
        SafeTensors::deserialize(&self.bytes).unwrap().names().into_iter().map(String::from).collect()
    }

    /// (values as f64, shape)
    fn get(&self, name: &str) -> Result<(Vec<f64>, Vec<usize>)> {
        let st = SafeTensors::deserialize(&self.bytes).with_context(|| format!("{}", self.path.display()))?;
        let t = st.tensor(name).with_context(|| format!("{}: no tensor {name}", self.path.display()))?;
        let d = t.data();
        let vals: Vec<f64> = match t.dtype() {
            Dtype::F64 => d.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
            Dtype::F32 => d.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            Dtype::I64 => d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            Dtype::I32 => d.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
            other => bail!("{name}: unsupported dtype {other:?}"),
        };
        Ok((vals, t.shape().to_vec()))
    }

    fn f64s(&self, name: &str) -> Vec<f64> {
        self.get(name).unwrap().0
    }

    fn f32s(&self, name: &str) -> Vec<f32> {
        self.f64s(name).into_iter().map(|v| v as f32).collect()
    }

    fn shape(&self, name: &str) -> Vec<usize> {
        self.get(name).unwrap().1
    }

    fn i64s_exact(&self, name: &str) -> Vec<i64> {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), Dtype::I64, "{name}");
        t.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()
    }

    fn mat3s(&self, name: &str) -> Vec<Matrix3<f64>> {
        self.f64s(name).chunks_exact(9).map(Matrix3::from_row_slice).collect()
    }

    fn mat34s(&self, name: &str) -> Vec<Matrix3x4<f64>> {
        let shape = self.shape(name);
        let (r, c) = (shape[shape.len() - 2], shape[shape.len() - 1]);
        assert!((r == 3 || r == 4) && c == 4, "{name}: shape {shape:?}");
        self.f64s(name).chunks_exact(r * c).map(|m| Matrix3x4::from_row_slice(&m[..12])).collect()
    }

    fn mat4s(&self, name: &str) -> Vec<Matrix4<f64>> {
        self.f64s(name).chunks_exact(16).map(Matrix4::from_row_slice).collect()
    }
}

fn max_abs_diff(a: impl IntoIterator<Item = f64>, b: impl IntoIterator<Item = f64>) -> f64 {
    let (a, b): (Vec<f64>, Vec<f64>) = (a.into_iter().collect(), b.into_iter().collect());
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

// ---------------------------------------------------------------- quaternions

#[test]
fn quat_to_mat_matches_reference() {
    let fx = Fixture::open("geometry/quaternions.safetensors");
    let quats = fx.f64s("quat");
    let want = fx.mat3s("quat_to_mat");
    for (q, w) in quats.chunks_exact(4).zip(&want) {
        let got = quat_to_mat([q[0], q[1], q[2], q[3]]);
        assert!((got - w).abs().max() < 1e-12, "q={q:?}\n{got}\nvs\n{w}");
    }
}

#[test]
fn mat_to_quat_matches_reference_on_all_branches() {
    let fx = Fixture::open("geometry/quaternions.safetensors");
    let rots = fx.mat3s("rot");
    let want = fx.f64s("mat_to_quat");
    let mut branches = [false; 4];
    for (r, w) in rots.iter().zip(want.chunks_exact(4)) {
        let got = mat_to_quat(r);
        assert!(max_abs_diff(got, w.iter().copied()) < 1e-12, "{r}\n{got:?} vs {w:?}");
        assert!(got[3] >= 0.0);
        let q_abs = [
            1.0 + r[(0, 0)] + r[(1, 1)] + r[(2, 2)],
            1.0 + r[(0, 0)] - r[(1, 1)] - r[(2, 2)],
            1.0 - r[(0, 0)] + r[(1, 1)] - r[(2, 2)],
            1.0 - r[(0, 0)] - r[(1, 1)] + r[(2, 2)],
        ];
        let best = (0..4).fold(0, |b, c| if q_abs[c] > q_abs[b] { c } else { b });
        branches[best] = true;
    }
    assert_eq!(branches, [true; 4], "fixture must exercise every candidate");
}

#[test]
fn quaternion_round_trip_normalises_and_standardises() {
    let fx = Fixture::open("geometry/quaternions.safetensors");
    for q in fx.f64s("quat").chunks_exact(4) {
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let sign = if q[3] < 0.0 { -1.0 } else { 1.0 };
        let back = mat_to_quat(&quat_to_mat([q[0], q[1], q[2], q[3]]));
        assert!(max_abs_diff(back, q.iter().map(|v| sign * v / n)) < 1e-12, "{q:?} -> {back:?}");
    }
}

#[test]
fn gs_quaternion_quirk_matches_reference() {
    let fx = Fixture::open("geometry/quaternions.safetensors");
    let raw = fx.f64s("gs_raw");
    let c2w = fx.mat4s("gs_c2w");
    let want = fx.f64s("gs_world_quat");
    for ((r, m), w) in raw.chunks_exact(4).zip(&c2w).zip(want.chunks_exact(4)) {
        let rot = m.fixed_view::<3, 3>(0, 0).into_owned();
        let got = gs_world_quaternion([r[0], r[1], r[2], r[3]], &rot);
        assert!(max_abs_diff(got, w.iter().copied()) < 1e-12, "{got:?} vs {w:?}");
        // The quirk is real: reading raw as plain xyzw gives another rotation.
        let plain = mat_to_quat(&(rot * quat_to_mat([r[0], r[1], r[2], r[3]])));
        assert!(max_abs_diff(plain, w.iter().copied()) > 1e-3);
    }
}

#[test]
fn affine_inverse_inverts_rigid_transforms() {
    let fx = Fixture::open("geometry/quaternions.safetensors");
    for m in fx.mat4s("gs_c2w") {
        assert!((affine_inverse(&m) * m - Matrix4::identity()).abs().max() < 1e-12);
    }
}

// ---------------------------------------------------------------- pose encoding

#[test]
fn pose_encoding_decode_matches_reference() {
    let fx = Fixture::open("geometry/pose_encoding.safetensors");
    let hw = fx.f64s("hw");
    let (h, w) = (hw[0] as usize, hw[1] as usize);
    assert_ne!(h, w, "fixture must have H != W");
    let enc = fx.f64s("enc");
    let (want_e, want_k) = (fx.mat34s("dec_w2c"), fx.mat3s("dec_k"));
    for ((e, we), wk) in enc.chunks_exact(9).zip(&want_e).zip(&want_k) {
        let (got_e, got_k) = pose_encoding_to_extri_intri(e.try_into().unwrap(), h, w);
        assert!((got_e - we).abs().max() < 1e-12, "{got_e} vs {we}");
        // The reference allocates K in f32.
        assert!((got_k - wk).abs().max() < 1e-6 * wk.abs().max(), "{got_k} vs {wk}");
    }
}

#[test]
fn pose_encoding_encode_matches_reference_and_round_trips() {
    let fx = Fixture::open("geometry/pose_encoding.safetensors");
    let hw = fx.f64s("hw");
    let (h, w) = (hw[0] as usize, hw[1] as usize);
    let (ext, ks) = (fx.mat34s("w2c"), fx.mat3s("k"));
    let (want, want32) = (fx.f64s("enc_of_w2c"), fx.f64s("enc_of_w2c_f32"));
    for (i, (e, k)) in ext.iter().zip(&ks).enumerate() {
        let got = extri_intri_to_pose_encoding(e, k, h, w);
        assert!(max_abs_diff(got, want[i * 9..i * 9 + 9].iter().copied()) < 1e-12, "{got:?}");
        // What CameraEnc actually sees (the reference casts to f32).
        assert!(max_abs_diff(got, want32[i * 9..i * 9 + 9].iter().copied()) < 1e-6);
        let (e2, k2) = pose_encoding_to_extri_intri(&got, h, w);
        assert!((e2 - e).abs().max() < 1e-12, "extrinsics round trip");
        assert!((k2[(0, 0)] - k[(0, 0)]).abs() < 1e-9 && (k2[(1, 1)] - k[(1, 1)]).abs() < 1e-9);
    }
}

// ---------------------------------------------------------------- extrinsics

#[test]
fn normalize_extrinsics_matches_reference() {
    let fx = Fixture::open("geometry/normalize_extrinsics.safetensors");
    for case in ["odd", "even", "tiny"] {
        let got = normalize_extrinsics(&fx.mat4s(&format!("{case}.in"))).unwrap();
        let want = fx.mat4s(&format!("{case}.out"));
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs().max() < 1e-12, "{case}: {g} vs {w}");
        }
        assert!((got[0] - Matrix4::identity()).abs().max() < 1e-12, "{case}: view 0 is the identity");
    }
    assert!(normalize_extrinsics(&[]).is_err());
}

#[test]
fn world_points_match_reference() {
    let fx = Fixture::open("geometry/world_points.safetensors");
    let shape = fx.shape("depth");
    let (n, h, w) = (shape[0], shape[1], shape[2]);
    let depth = fx.f32s("depth");
    let (ks, ext) = (fx.mat3s("k"), fx.mat34s("w2c"));
    let want = fx.f64s("points");
    for v in 0..n {
        let got = depth_to_world_points(&depth[v * h * w..(v + 1) * h * w], &ext[v], &ks[v], h, w).unwrap();
        let got: Vec<f64> = got.iter().flat_map(|p| p.map(|c| c as f64)).collect();
        let want_v = &want[v * h * w * 3..(v + 1) * h * w * 3];
        let scale = want_v.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        let err = max_abs_diff(got, want_v.iter().copied());
        assert!(err < 2e-6 * scale, "view {v}: max error {err} (scale {scale})");
    }
    assert!(depth_to_world_points(&depth[..3], &ext[0], &ks[0], h, w).is_err());
}

// ---------------------------------------------------------------- numpy rng + umeyama

#[test]
fn numpy_default_rng_stream_is_bit_exact() {
    let fx = Fixture::open("geometry/umeyama.safetensors");
    let mut rng = numpy_rng::NumpyPcg64::from_seed(42);
    for want in fx.i64s_exact("rng42.raw") {
        assert_eq!(rng.next_u64(), want as u64);
    }
    for n in [10usize, 12, 25, 997, 12000] {
        let name = format!("rng42.choice{n}");
        let want = fx.i64s_exact(&name);
        let size = fx.shape(&name)[1];
        let mut rng = numpy_rng::NumpyPcg64::from_seed(42);
        for row in want.chunks_exact(size) {
            let got = rng.choice_without_replacement(n, size).unwrap();
            let row: Vec<usize> = row.iter().map(|&v| v as usize).collect();
            assert_eq!(got, row, "{name}");
        }
    }
}

#[test]
fn umeyama_alignment_matches_reference() {
    let fx = Fixture::open("geometry/umeyama.safetensors");
    for case in ["small", "ransac", "ransac_clean"] {
        let pred = fx.mat34s(&format!("{case}.pred"));
        let input = fx.mat34s(&format!("{case}.input"));
        let ransac = SimRansac::default();
        let use_ransac = input.len() >= 10;
        let (sim, aligned) = align_poses_umeyama(&pred, &input, use_ransac.then_some(&ransac)).unwrap();
        let r = Matrix3::from_row_slice(&fx.f64s(&format!("{case}.r")));
        let t = Vector3::from_row_slice(&fx.f64s(&format!("{case}.t")));
        let s = fx.f64s(&format!("{case}.s"))[0];
        assert!((sim.rotation - r).abs().max() < 1e-9, "{case}: rotation");
        assert!((sim.translation - t).abs().max() < 1e-9, "{case}: translation");
        assert!((sim.scale - s).abs() < 1e-9, "{case}: scale {} vs {s}", sim.scale);
        for (g, w) in aligned.iter().zip(fx.mat34s(&format!("{case}.aligned"))) {
            assert!((g - w).abs().max() < 1e-9, "{case}: aligned");
        }
        if case == "ransac" {
            // With outliers, the plain fit differs: the RANSAC path is what matched.
            let (plain, _) = align_poses_umeyama(&pred, &input, None).unwrap();
            assert!((plain.scale - s).abs() > 1e-4, "outliers must matter");
        }

        let depth = fx.f32s(&format!("{case}.depth"));
        let scaled = align_to_input_extrinsics(&pred, &input, true).unwrap();
        let mut d = depth.clone();
        scaled.apply_to_depth(&mut d);
        let want_d = fx.f32s(&format!("{case}.api_scaled.depth"));
        for (g, w) in d.iter().zip(&want_d) {
            assert!((g - w).abs() <= 2.0 * f32::EPSILON * w.abs(), "{case}: depth {g} vs {w}");
        }
        for (g, w) in scaled.extrinsics.iter().zip(fx.mat34s(&format!("{case}.api_scaled.extrinsics"))) {
            assert!((g - w).abs().max() < 1e-12, "{case}: scaled extrinsics are the input");
        }
        let mapped = align_to_input_extrinsics(&pred, &input, false).unwrap();
        let mut d = depth.clone();
        mapped.apply_to_depth(&mut d);
        assert_eq!(d, fx.f32s(&format!("{case}.api_mapped.depth")), "{case}: mapped keeps depth");
        for (g, w) in mapped.extrinsics.iter().zip(fx.mat34s(&format!("{case}.api_mapped.extrinsics"))) {
            assert!((g - w).abs().max() < 1e-9, "{case}: mapped extrinsics");
        }
    }
}

#[test]
fn umeyama_recovers_an_exact_similarity() {
    let r = quat_to_mat([0.3, -0.2, 0.5, 0.8]);
    let (t, s) = (Vector3::new(0.5, -1.0, 2.0), 1.7);
    let x: Vec<Vector3<f64>> = (0..7).map(|i| Vector3::new(i as f64, (i * i) as f64 * 0.3, (i as f64).sin())).collect();
    let y: Vec<Vector3<f64>> = x.iter().map(|p| r * p * s + t).collect();
    let sim = umeyama::umeyama_alignment(&x, &y).unwrap();
    assert!((sim.rotation - r).abs().max() < 1e-12 && (sim.translation - t).abs().max() < 1e-12);
    assert!((sim.scale - s).abs() < 1e-12);
    let collinear: Vec<Vector3<f64>> = (0..5).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
    assert!(umeyama::umeyama_alignment(&collinear, &collinear).is_err(), "rank-1 covariance");
}

// ---------------------------------------------------------------- SH rotation

#[test]
fn sh_rotation_matches_e3nn() {
    let fx = Fixture::open("geometry/sh_rotation.safetensors");
    let rots = fx.mat3s("rot");
    let d_want: Vec<Vec<f64>> = (0..3).map(|l| fx.f64s(&format!("D{l}"))).collect();
    let coeffs = fx.f64s("coeffs");
    let rotated = fx.f64s("rotated_f32");
    for (i, r) in rots.iter().enumerate() {
        let d = sh_rotation_matrices(r);
        for l in 0..3 {
            let n = 2 * l + 1;
            let want = DMatrix::from_row_slice(n, n, &d_want[l][i * n * n..(i + 1) * n * n]);
            assert!((&d[l] - &want).abs().max() < 1e-10, "rot {i} l={l}:\n{}\nvs\n{want}", d[l]);
            let eye = DMatrix::<f64>::identity(n, n);
            assert!((d[l].transpose() * &d[l] - eye).abs().max() < 1e-12, "D^{l} orthogonal");
        }
        for c in 0..3 {
            let off = (i * 3 + c) * 9;
            let mut sh: [f64; 9] = coeffs[off..off + 9].try_into().unwrap();
            rotate_sh9(&mut sh, &d);
            // The reference rotates in f32.
            assert!(max_abs_diff(sh, rotated[off..off + 9].iter().copied()) < 2e-5, "rot {i} colour {c}");
        }
    }
    // D⁰ is 1 and the identity rotation maps to identity matrices.
    let d = sh_rotation_matrices(&Matrix3::identity());
    assert!((d[0][(0, 0)] - 1.0).abs() < 1e-12);
    assert!((&d[2] - DMatrix::<f64>::identity(5, 5)).abs().max() < 1e-12);
}

#[test]
fn so3_projection_fixes_reflections_and_scale() {
    let r = quat_to_mat([0.1, 0.7, -0.2, 0.4]);
    let p = project_to_so3(&(r * 1.3));
    assert!((p - r).abs().max() < 1e-12);
    assert!((p.determinant() - 1.0).abs() < 1e-12);
}
