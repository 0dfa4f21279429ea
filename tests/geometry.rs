//! Geometry parity tests. Reference values come from fixtures/geometry/*.safetensors
//! (scripts/make_geometry_fixtures.py, run on the reference package) and fixtures/da3/
//! (the reference ray → pose solver, with its recorded torch.randperm tables).

use anyhow::{bail, Context, Result};
use nodrift3r::geometry::rotation::{project_to_so3, to_homogeneous, top_3x4};
use nodrift3r::geometry::*;
use nalgebra::{DMatrix, Matrix3, Matrix3x4, Matrix4, Vector3};
use safetensors::{Dtype, SafeTensors};
use std::path::PathBuf;

struct Fixture {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Fixture {
    fn open(rel: &str) -> Self {
        // NODRIFT3R_FIXTURES points the tests at a freshly generated fixture tree.
        let root = std::env::var_os("NODRIFT3R_FIXTURES")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures"));
        let path = root.join(rel);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()));
        Fixture { path, bytes }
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
fn gs_pose_scale_follows_the_reference_rules() {
    let fx = Fixture::open("geometry/umeyama.safetensors");
    let (pred, input) = (fx.mat34s("small.pred"), fx.mat34s("small.input"));
    // ref = first argument, as batch_align_poses_umeyama(gt, predicted).
    let s = fx.f64s("small.s")[0];
    assert!((gs_pose_scale(&pred, &input).unwrap() - s).abs() < 1e-9);
    assert_eq!(gs_pose_scale(&input, &input), None, "equal poses: no scaling");
    let same_centre = vec![input[0]; input.len()];
    assert_eq!(gs_pose_scale(&same_centre, &input), Some(1.0), "failed alignment falls back to 1");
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
    // Non-finite input does not panic.
    let d = sh_rotation_matrices(&Matrix3::from_element(f64::NAN));
    assert!(d[1].iter().all(|v| v.is_nan()));
}

#[test]
fn so3_projection_fixes_reflections_and_scale() {
    let r = quat_to_mat([0.1, 0.7, -0.2, 0.4]);
    let p = project_to_so3(&(r * 1.3));
    assert!((p - r).abs().max() < 1e-12);
    assert!((p.determinant() - 1.0).abs() < 1e-12);
}

// ---------------------------------------------------------------- torch argsort

#[test]
fn argsort_reproduces_torch_tie_order() {
    let fx = Fixture::open("geometry/torch_sort.safetensors");
    for case in ["a", "b", "c", "d"] {
        let keys = fx.f64s(&format!("{case}.keys"));
        let want: Vec<usize> = fx.f64s(&format!("{case}.argsort")).into_iter().map(|v| v as usize).collect();
        let got = torch_sort::argsort_descending(&keys);
        assert_eq!(got, want, "case {case}");
        // Ties really are reordered (a stable sort would differ).
        let mut stable: Vec<usize> = (0..keys.len()).collect();
        stable.sort_by(|&a, &b| keys[b].total_cmp(&keys[a]));
        if case != "c" {
            assert_ne!(stable, want, "case {case} must contain reordered ties");
        }
    }
    assert_eq!(torch_sort::argsort_descending(&[1.0, f64::NAN, 3.0]), vec![1, 2, 0], "NaN first");
}

// ---------------------------------------------------------------- ray → pose (synthetic)

struct SynthCamera {
    c2w: Matrix3<f64>,
    centre: Vector3<f64>,
    focal: [f64; 2],
}

/// Ray map of a camera with a centred principal point (spec c.1 convention, NDC units):
/// direction = R·(x/f_x, y/f_y, 1), origin = camera centre.
fn synth_rays(cam: &SynthCamera, h: usize, w: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = numpy_rng::NumpyPcg64::from_seed(seed);
    let (mut ray, mut conf) = (Vec::new(), Vec::new());
    for i in 0..h {
        for j in 0..w {
            let x = -1.0 + (2 * j + 1) as f64 / w as f64;
            let y = -1.0 + (2 * i + 1) as f64 / h as f64;
            let d = cam.c2w * Vector3::new(x / cam.focal[0], y / cam.focal[1], 1.0) * 0.7;
            ray.extend([d.x, d.y, d.z, cam.centre.x, cam.centre.y, cam.centre.z].map(|v| v as f32));
            conf.push(1.0 + 2.0 * (rng.next_u64() as f64 / u64::MAX as f64) as f32);
        }
    }
    (ray, conf)
}

fn synth_cameras() -> Vec<SynthCamera> {
    vec![
        SynthCamera { c2w: Matrix3::identity(), centre: Vector3::zeros(), focal: [1.2, 1.6] },
        SynthCamera {
            c2w: quat_to_mat([0.1, -0.15, 0.05, 0.95]),
            centre: Vector3::new(0.3, -0.2, 0.5),
            focal: [0.9, 1.4],
        },
        SynthCamera {
            c2w: quat_to_mat([-0.2, 0.1, 0.12, 0.9]),
            centre: Vector3::new(-1.0, 0.4, -0.3),
            focal: [2.1, 2.0],
        },
    ]
}

fn assert_recovers(pose: &RayPose, cam: &SynthCamera, tol: f64, what: &str) {
    eprintln!(
        "{what}: |dR| {:.1e}, |dt| {:.1e}, |df| {:.1e}, |dpp| {:.1e}",
        (pose.c2w_rotation - cam.c2w).abs().max(),
        (pose.translation - cam.centre).abs().max(),
        max_abs_diff(pose.focal, cam.focal),
        max_abs_diff(pose.principal_point, [1.0, 1.0]),
    );
    assert!((pose.c2w_rotation - cam.c2w).abs().max() < tol, "{what}: R\n{}\nvs\n{}", pose.c2w_rotation, cam.c2w);
    assert!((pose.translation - cam.centre).abs().max() < tol, "{what}: t {}", pose.translation);
    for a in 0..2 {
        assert!((pose.focal[a] - cam.focal[a]).abs() < tol * cam.focal[a], "{what}: focal {:?}", pose.focal);
        assert!((pose.principal_point[a] - 1.0).abs() < tol, "{what}: pp {:?}", pose.principal_point);
    }
}

/// Wraps a sampler and logs each call's (n, k).
struct Logged<'a> {
    inner: &'a mut dyn RansacSampler,
    calls: Vec<(usize, usize)>,
    draws: Vec<Vec<usize>>,
}

impl RansacSampler for Logged<'_> {
    fn randperm_prefix(&mut self, n: usize, k: usize) -> Result<Vec<usize>> {
        let out = self.inner.randperm_prefix(n, k)?;
        self.calls.push((n, k));
        self.draws.push(out.clone());
        Ok(out)
    }
}

fn stack_views(cams: &[SynthCamera], h: usize, w: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut ray, mut conf) = (Vec::new(), Vec::new());
    for (v, cam) in cams.iter().enumerate() {
        let (r, c) = synth_rays(cam, h, w, 7 + v as u64);
        ray.extend(r);
        conf.extend(c);
    }
    (ray, conf)
}

#[test]
fn ray_pose_recovers_synthetic_cameras() {
    let cams = synth_cameras();
    let (h, w) = (40, 56);
    let (ray, conf) = stack_views(&cams, h, w);
    let mut seeded = SeededSampler::default();
    let mut log = Logged { inner: &mut seeded, calls: vec![], draws: vec![] };
    let poses = solve_ray_poses(&ray, &conf, cams.len(), h, w, &mut log).unwrap();
    // 100 hypothesis rows from randperm(int(0.3·N))[:8], no subsample (N < 8000).
    assert_eq!(log.calls, vec![((h * w * 3) / 10, 8); 100]);
    for (v, (p, cam)) in poses.iter().zip(&cams).enumerate() {
        assert_recovers(p, cam, 1e-5, &format!("view {v}"));
        // Pixel intrinsics and w2c as the net stores them.
        let (img_h, img_w) = (280, 392);
        let k = p.intrinsics(img_h, img_w);
        assert!((k[(0, 0)] - cam.focal[0] / 2.0 * img_w as f64).abs() < 1e-5 * k[(0, 0)]);
        assert!((k[(1, 1)] - cam.focal[1] / 2.0 * img_h as f64).abs() < 1e-5 * k[(1, 1)]);
        assert!((k[(0, 2)] - img_w as f64 / 2.0).abs() < 1e-3 && (k[(1, 2)] - img_h as f64 / 2.0).abs() < 1e-3);
        let w2c = to_homogeneous(&p.w2c());
        assert!((w2c * p.c2w() - Matrix4::identity()).abs().max() < 1e-12);
    }
    // Same seed, same answer; the recorded draws replay to the same answer.
    let again = solve_ray_poses(&ray, &conf, cams.len(), h, w, &mut SeededSampler::default()).unwrap();
    assert_eq!(again, poses);
    let mut replay = RecordedPermutations::from_table_and_permutations(&log.draws, (h * w * 3) / 10, vec![]).unwrap();
    let replayed = solve_ray_poses(&ray, &conf, cams.len(), h, w, &mut replay).unwrap();
    assert_eq!(replayed, poses);
    assert_eq!(replay.remaining(), 0);
    // ray_pose_cameras is the same solve, converted.
    let cams_out = ray_pose_cameras(&ray, &conf, cams.len(), h, w, 280, 392, &mut SeededSampler::default()).unwrap();
    assert_eq!(cams_out[1].0, poses[1].w2c());
}

#[test]
fn ray_pose_subsamples_large_inlier_sets() {
    let cams = synth_cameras();
    let (h, w) = (96, 96);
    let (ray, conf) = stack_views(&cams[1..2], h, w);
    let mut seeded = SeededSampler::new(3);
    let mut log = Logged { inner: &mut seeded, calls: vec![], draws: vec![] };
    let poses = solve_ray_poses(&ray, &conf, 1, h, w, &mut log).unwrap();
    assert_recovers(&poses[0], &cams[1], 1e-5, "96x96");
    // All 9216 cells are inliers: keep max(int(0.95·9216), 8000) = 8755, draw 8000 of them.
    assert_eq!(log.calls.len(), 101);
    assert_eq!(log.calls[100], (8755, 8000));
    let mut sorted = log.draws[100].clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!(sorted.len(), 8000, "distinct subsample indices");
}

#[test]
fn ray_pose_handles_a_full_resolution_ray_map() {
    // A 504x504 input gives a 288x288 ray map (83k cells, 24.9k candidates).
    let cam = &synth_cameras()[1];
    let (h, w) = (288, 288);
    let (ray, conf) = synth_rays(cam, h, w, 21);
    let start = std::time::Instant::now();
    let poses = solve_ray_poses(&ray, &conf, 1, h, w, &mut SeededSampler::default()).unwrap();
    eprintln!("288x288 ray map solved in {:?}", start.elapsed());
    assert_recovers(&poses[0], cam, 1e-5, "288x288");
}

#[test]
fn ray_pose_ignores_outliers_and_masked_cells() {
    let cam = &synth_cameras()[2];
    let (h, w) = (48, 64);
    let (mut ray, mut conf) = synth_rays(cam, h, w, 11);
    let mut rng = numpy_rng::NumpyPcg64::from_seed(5);
    let mut n_masked = 0;
    for c in 0..h * w {
        match rng.next_bounded(10) {
            // Outliers: wrong directions, highest confidence (they are RANSAC candidates).
            0 => {
                ray[c * 6] += 3.0 * ray[c * 6 + 2];
                ray[c * 6 + 1] -= 2.5 * ray[c * 6 + 2];
                conf[c] = 5.0;
            }
            // Failing the z test: weight 0, so even absurd origins do not move t.
            1 => {
                ray[c * 6 + 2] = 1e-5;
                for o in 3..6 {
                    ray[c * 6 + o] = 1e4;
                }
                n_masked += 1;
            }
            _ => {}
        }
    }
    assert!(n_masked > 100);
    let poses = solve_ray_poses(&ray, &conf, 1, h, w, &mut SeededSampler::default()).unwrap();
    assert_recovers(&poses[0], cam, 1e-5, "outliers");
}

#[test]
fn ray_pose_rejects_bad_input() {
    let cam = &synth_cameras()[0];
    let (ray, conf) = synth_rays(cam, 8, 8, 1);
    let mut s = SeededSampler::default();
    assert!(solve_ray_poses(&ray[..ray.len() - 6], &conf, 1, 8, 8, &mut s).is_err());
    assert!(solve_ray_poses(&ray[..12], &conf[..2], 1, 1, 2, &mut s).is_err(), "fewer than 8 cells");
    let mut nan = ray.clone();
    nan[0] = f32::NAN;
    assert!(solve_ray_poses(&nan, &conf, 1, 8, 8, &mut s).is_err());
    // A recording drawn from another population size is refused, not silently misused.
    let mut wrong = RecordedPermutations::from_permutations(vec![(0..20).collect()]).unwrap();
    assert!(solve_ray_poses(&ray, &conf, 1, 8, 8, &mut wrong).is_err());
    assert!(RecordedPermutations::from_permutations(vec![vec![0, 0, 1]]).is_err());
}

// ---------------------------------------------------------------- ray → pose vs the reference

/// (w2c, K) per view, as the net stores them.
type Cameras = Vec<(Matrix3x4<f64>, Matrix3<f64>)>;

/// Replays a reference solve: hypothesis table `sample_idx` [100, 8] then the given
/// subsample permutations; returns the solved poses and the (w2c, K) the net stores.
fn replay_reference(
    fx: &Fixture,
    prefix: &str,
    later: Vec<Vec<usize>>,
) -> (Vec<RayPose>, Cameras, usize) {
    let shape = fx.shape(&format!("{prefix}ray"));
    let (views, h, w) = (shape[1], shape[2], shape[3]);
    let ray = fx.f32s(&format!("{prefix}ray"));
    let conf = fx.f32s(&format!("{prefix}ray_conf"));
    let table: Vec<Vec<usize>> =
        fx.f64s(&format!("{prefix}sample_idx")).chunks_exact(8).map(|r| r.iter().map(|&v| v as usize).collect()).collect();
    let n_sample = ray_pose::candidate_count(h * w);
    let mut replay = RecordedPermutations::from_table_and_permutations(&table, n_sample, later.clone()).unwrap();
    let poses = solve_ray_poses(&ray, &conf, views, h, w, &mut replay).unwrap();
    assert_eq!(replay.remaining(), 0, "every recorded draw is used");
    let hw = fx.f64s(&format!("{prefix}image_hw"));
    let mut replay = RecordedPermutations::from_table_and_permutations(&table, n_sample, later).unwrap();
    let cams = ray_pose_cameras(&ray, &conf, views, h, w, hw[0] as usize, hw[1] as usize, &mut replay).unwrap();
    (poses, cams, views)
}

#[test]
fn ray_pose_matches_reference_with_subsampled_refit() {
    let fx = Fixture::open("geometry/raypose_large.safetensors");
    let later: Vec<Vec<usize>> = ["subsample0", "subsample1"]
        .iter()
        .map(|k| fx.f64s(k).into_iter().map(|v| v as usize).collect())
        .collect();
    assert_eq!(fx.f64s("n_sample")[0] as usize, ray_pose::candidate_count(96 * 96));
    let (poses, cams, views) = replay_reference(&fx, "", later);
    let (c2w, focal, pp) = (fx.mat4s("solver.c2w"), fx.f64s("solver.focal"), fx.f64s("solver.pp"));
    let (ext, ks) = (fx.mat34s("extrinsics"), fx.mat3s("intrinsics"));
    for v in 0..views {
        // The reference solves in f32 (SVD of a 16000x9 system); measured agreement ~1e-6.
        let p = &poses[v];
        eprintln!(
            "large view {v} vs reference: |dc2w| {:.1e}, |dK|/|K| {:.1e}",
            (p.c2w() - c2w[v]).abs().max(),
            (cams[v].1 - ks[v]).abs().max() / ks[v].abs().max()
        );
        assert!((p.c2w() - c2w[v]).abs().max() < 1e-5, "view {v}: c2w\n{}\nvs\n{}", p.c2w(), c2w[v]);
        assert!(max_abs_diff(p.focal, focal[v * 2..v * 2 + 2].iter().copied()) < 1e-5, "view {v}: focal");
        assert!(max_abs_diff(p.principal_point, pp[v * 2..v * 2 + 2].iter().copied()) < 1e-5, "view {v}: pp");
        assert!((cams[v].0 - ext[v]).abs().max() < 1e-5, "view {v}: w2c");
        assert!((cams[v].1 - ks[v]).abs().max() < 1e-5 * ks[v].abs().max(), "view {v}: K {} vs {}", cams[v].1, ks[v]);
    }
}

/// The recorded torch.randperm calls of one reference solve (scripts/da3_trace.py:
/// `record_randperm`): `<prefix>sample_idx` [100, 8] (the first 8 values of the 100 hypothesis
/// draws), `<prefix>randperm{k}` for every later call k >= 100 (full permutations), and
/// `<prefix>randperm_count`. Returns a sampler that replays them in order.
fn recorded_sampler(fx: &Fixture, prefix: &str, n_sample: usize) -> RecordedPermutations {
    let count = fx.i64s_exact(&format!("{prefix}randperm_count"))[0] as usize;
    assert!(count >= 100, "{}: {count} randperm calls", fx.path.display());
    let table: Vec<Vec<usize>> = fx
        .i64s_exact(&format!("{prefix}sample_idx"))
        .chunks_exact(8)
        .map(|r| r.iter().map(|&v| v as usize).collect())
        .collect();
    assert_eq!(table.len(), 100);
    let later: Vec<Vec<usize>> = (100..count)
        .map(|k| fx.i64s_exact(&format!("{prefix}randperm{k}")).into_iter().map(|v| v as usize).collect())
        .collect();
    RecordedPermutations::from_table_and_permutations(&table, n_sample, later).unwrap()
}

/// Solves a recorded ray map by replaying every recorded torch.randperm call in order.
fn replay_recorded(
    fx: &Fixture,
    ray_key: &str,
    conf_key: &str,
    perm_prefix: &str,
    image_hw: (usize, usize),
) -> (Vec<RayPose>, Cameras) {
    let shape = fx.shape(ray_key);
    let (views, h, w) = (shape[1], shape[2], shape[3]);
    let (ray, conf) = (fx.f32s(ray_key), fx.f32s(conf_key));
    let n_sample = ray_pose::candidate_count(h * w);
    let mut replay = recorded_sampler(fx, perm_prefix, n_sample);
    let poses = solve_ray_poses(&ray, &conf, views, h, w, &mut replay).unwrap();
    assert_eq!(replay.remaining(), 0, "the solver makes exactly the recorded draws");
    let mut replay = recorded_sampler(fx, perm_prefix, n_sample);
    let cams = ray_pose_cameras(&ray, &conf, views, h, w, image_hw.0, image_hw.1, &mut replay).unwrap();
    (poses, cams)
}

#[test]
fn ray_pose_matches_reference_on_synthetic_cameras() {
    let fx = Fixture::open("da3/raypose_synthetic.safetensors");
    let hw = fx.f64s("image_hw");
    let (poses, cams) = replay_recorded(&fx, "ray", "ray_conf", "", (hw[0] as usize, hw[1] as usize));
    let (r, t) = (fx.mat3s("solver.R"), fx.f64s("solver.t"));
    let (focal, pp) = (fx.f64s("solver.focal"), fx.f64s("solver.pp"));
    let (ext, ks) = (fx.mat34s("extrinsics"), fx.mat3s("intrinsics"));
    let (gt_c2w, gt_f, gt_pp) = (fx.mat4s("gt.c2w"), fx.f64s("gt.focal_ndc"), fx.f64s("gt.pp_ndc"));
    for (v, p) in poses.iter().enumerate() {
        eprintln!(
            "synthetic view {v} vs reference: |dR| {:.1e}, |dw2c| {:.1e}, |dK|/|K| {:.1e}",
            (p.c2w_rotation - r[v]).abs().max(),
            (cams[v].0 - ext[v]).abs().max(),
            (cams[v].1 - ks[v]).abs().max() / ks[v].abs().max()
        );
        // Against the reference solver (which runs in f32).
        assert!((p.c2w_rotation - r[v]).abs().max() < 1e-5, "view {v}: R");
        assert!(max_abs_diff(p.translation.iter().copied(), t[v * 3..v * 3 + 3].iter().copied()) < 1e-5);
        assert!(max_abs_diff(p.focal, focal[v * 2..v * 2 + 2].iter().copied()) < 1e-5, "view {v}: focal");
        assert!(max_abs_diff(p.principal_point, pp[v * 2..v * 2 + 2].iter().copied()) < 1e-5, "view {v}: pp");
        assert!((cams[v].0 - ext[v]).abs().max() < 1e-5, "view {v}: w2c");
        assert!((cams[v].1 - ks[v]).abs().max() < 1e-5 * ks[v].abs().max(), "view {v}: K");
        // Against the known camera, for the views with a centred principal point.
        if gt_pp[v * 2] == 0.0 && gt_pp[v * 2 + 1] == 0.0 {
            let rot = gt_c2w[v].fixed_view::<3, 3>(0, 0).into_owned();
            let centre = gt_c2w[v].fixed_view::<3, 1>(0, 3).into_owned();
            let cam = SynthCamera { c2w: rot, centre, focal: [gt_f[v * 2], gt_f[v * 2 + 1]] };
            assert_recovers(p, &cam, 1e-5, &format!("synthetic view {v}"));
        }
    }
}

fn anyview() -> Fixture {
    Fixture::open("da3/anyview/trace.safetensors")
}

fn image_hw(fx: &Fixture) -> (usize, usize) {
    let s = fx.shape("input.images");
    (s[s.len() - 2], s[s.len() - 1])
}

#[test]
fn ray_pose_matches_reference_on_network_rays() {
    let fx = anyview();
    let (_poses, cams) = replay_recorded(&fx, "ray", "ray_conf", "raypose.", image_hw(&fx));
    let (ext, ks) = (fx.mat34s("raypose.extrinsics"), fx.mat3s("raypose.intrinsics"));
    assert_eq!(cams.len(), ext.len());
    for (v, (e, k)) in cams.iter().enumerate() {
        eprintln!("network view {v}: |dw2c| {:.1e}, |dK|/|K| {:.1e}", (e - ext[v]).abs().max(), (k - ks[v]).abs().max() / ks[v].abs().max());
        assert!((e - ext[v]).abs().max() < 1e-5, "view {v}: w2c\n{e}\nvs\n{}", ext[v]);
        assert!((k - ks[v]).abs().max() < 1e-5 * ks[v].abs().max(), "view {v}: K\n{k}\nvs\n{}", ks[v]);
    }
}

#[test]
fn world_points_match_reference_on_network_output() {
    let fx = anyview();
    let (h, w) = image_hw(&fx);
    let depth = fx.f32s("depth");
    let (ext, ks) = (fx.mat34s("extrinsics"), fx.mat3s("intrinsics"));
    let want = fx.f64s("world_points");
    assert_eq!(want.len(), ext.len() * h * w * 3);
    for v in 0..ext.len() {
        let got = depth_to_world_points(&depth[v * h * w..(v + 1) * h * w], &ext[v], &ks[v], h, w).unwrap();
        let want_v = &want[v * h * w * 3..(v + 1) * h * w * 3];
        let scale = want_v.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        let err = max_abs_diff(got.iter().flat_map(|p| p.map(|c| c as f64)), want_v.iter().copied());
        assert!(err < 2e-6 * scale, "view {v}: {err}");
    }
}

#[test]
fn camera_conditioning_pre_and_post_processing_match_reference() {
    let fx = anyview();
    let ext_in = fx.mat4s("cond.extrinsics_in");
    let norm = normalize_extrinsics(&ext_in).unwrap();
    for (g, w) in norm.iter().zip(fx.mat4s("cond.extrinsics_norm")) {
        assert!((g - w).abs().max() < 1e-5, "normalised extrinsics\n{g}\nvs\n{w}");
    }
    // The API's alignment of the prediction to the input poses (align_to_input_ext_scale).
    let pred = fx.mat34s("cond.extrinsics");
    let input: Vec<Matrix3x4<f64>> = ext_in.iter().map(top_3x4).collect();
    let out = align_to_input_extrinsics(&pred, &input, true).unwrap();
    let s = fx.f64s("cond.align_scale")[0];
    assert!((out.sim3.scale - s).abs() < 1e-6 * s, "scale {} vs {s}", out.sim3.scale);
    for (g, w) in out.extrinsics.iter().zip(fx.mat34s("cond.aligned_extrinsics")) {
        assert!((g - w).abs().max() < 1e-6);
    }
    let mut depth = fx.f32s("cond.depth");
    out.apply_to_depth(&mut depth);
    for (g, w) in depth.iter().zip(fx.f32s("cond.aligned_depth")) {
        assert!((g - w).abs() <= 1e-6 * w.abs(), "depth {g} vs {w}");
    }
}
