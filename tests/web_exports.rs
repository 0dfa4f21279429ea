//! The web exports of `reconstruct` (scene.glb, gaussians.spz, gaussians.splat) and the SH bands of
//! gaussians.ply, read back from the files the bundled tiny model (a Gaussian head of SH degree 2) writes.
//! Third-party readers (gltf-validator, PlayCanvas splat-transform) check the same files in
//! scripts/check_web_exports.sh; these tests run everywhere.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use nodrift3r::export::{glb, gaussians::selected_indices, parse_formats, splat, spz};
use nodrift3r::pipeline::{ComputeDevice, Engine, ReconstructOptions};
use nodrift3r::prediction::Prediction;
use splat_wgpu::{Gaussians, SH_C0};

mod common;
use common::cli::{self, repo};

/// One reconstruction of two example views, every format exported; shared by the tests.
fn exported() -> &'static (Prediction, PathBuf) {
    static RUN: OnceLock<(Prediction, PathBuf)> = OnceLock::new();
    RUN.get_or_init(|| {
        let engine = Engine::load(repo("fixtures/da3/anyview").to_str().unwrap(), ComputeDevice::Cpu).unwrap();
        let views = [0, 1].map(|i| repo(&format!("fixtures/examples/view_{i}.jpg")));
        let opts = ReconstructOptions { process_res: 98, infer_gs: true, ..Default::default() };
        let run = engine.reconstruct_files(&views, None, &opts).unwrap();
        let dir = std::env::temp_dir().join(format!("nodrift3r-web-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let formats = parse_formats("points,gs_ply,glb,spz,splat").unwrap();
        let written = run.export(&dir, &formats, &nodrift3r::export::ExportOptions::default()).unwrap();
        assert_eq!(written.len(), 5, "{written:?}");
        (run.prediction, dir)
    })
}

fn host(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn ply_points(path: &Path) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let bytes = std::fs::read(path).unwrap();
    let body = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let rows = bytes[body..].chunks_exact(15);
    let f = |r: &[u8], i: usize| f32::from_le_bytes(r[4 * i..4 * i + 4].try_into().unwrap());
    rows.map(|r| ([f(r, 0), f(r, 1), f(r, 2)], [r[12], r[13], r[14]])).unzip()
}

#[test]
fn gaussian_ply_keeps_every_sh_band_in_channel_major_order() {
    let (pred, dir) = exported();
    let g = splat_wgpu::ply::read_ply(&dir.join("gaussians.ply")).unwrap();
    let head = pred.gaussians.as_ref().unwrap();
    let d_sh = head.harmonics.dim(candle_core::D::Minus1).unwrap();
    assert_eq!((d_sh, g.sh_degree), (9, 2), "the fixture's head predicts degree 2");
    let harmonics = host(&head.harmonics); // [1, N, 3, d_sh]
    let keep = selected_indices(&host(&pred.depth), 2, pred.height, pred.width, 0.9);
    assert_eq!(g.len(), keep.len());
    let mut rest_energy = 0.0;
    for (j, &i) in keep.iter().enumerate() {
        for k in 0..d_sh {
            for c in 0..3 {
                let want = harmonics[(i * 3 + c) * d_sh + k];
                assert_eq!(g.sh[j * d_sh + k][c], want, "Gaussian {j} coefficient {k} channel {c}");
                rest_energy += if k > 0 { (want as f64).powi(2) } else { 0.0 };
            }
        }
    }
    assert!(rest_energy > 0.0, "the rest bands are all zero, so the order check proves nothing");
    // the header names f_rest_0..23: 8 coefficients per channel, R's first
    let text = String::from_utf8_lossy(&std::fs::read(dir.join("gaussians.ply")).unwrap()[..4096]).into_owned();
    assert!(text.contains("property float f_rest_23\n") && !text.contains("f_rest_24"));
}

fn floats(b: &[u8]) -> Vec<[f32; 3]> {
    b.chunks_exact(12).map(|c| [0, 1, 2].map(|i| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().unwrap()))).collect()
}

#[test]
fn glb_holds_the_points_and_frusta_in_gltf_axes() {
    let (pred, dir) = exported();
    let bytes = std::fs::read(dir.join("scene.glb")).unwrap();
    let (doc, bin) = common::read_glb(&bytes);
    let (xyz_cv, rgb) = ply_points(&dir.join("points.ply"));
    let a: Vec<Vec<f64>> = serde_json::from_value(doc["scenes"][0]["extras"]["world_to_gltf"].clone()).unwrap();
    let a = nalgebra::Matrix4::from_fn(|r, c| a[r][c]);
    let apply = |m: &nalgebra::Matrix4<f64>, p: [f64; 3]| (m * nalgebra::Vector4::new(p[0], p[1], p[2], 1.0)).xyz();
    // the rotation part is diag(1, -1, -1) · R of the first view (its w2c)
    let r0 = pred.extrinsics.as_ref().unwrap()[0].fixed_view::<3, 3>(0, 0).into_owned();
    let flip = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1.0, -1.0));
    assert!((a.fixed_view::<3, 3>(0, 0) - flip * r0).abs().max() < 1e-12);

    let meshes = doc["meshes"].as_array().unwrap();
    assert_eq!(meshes.len(), 2);
    let prim = |m: usize| &meshes[m]["primitives"][0];
    assert_eq!((prim(0)["mode"].as_u64(), prim(1)["mode"].as_u64()), (Some(0), Some(1)), "POINTS and LINES");
    let (pos, n) = common::glb_accessor(&doc, bin, prim(0)["attributes"]["POSITION"].as_u64().unwrap() as usize);
    let (col, n_col) = common::glb_accessor(&doc, bin, prim(0)["attributes"]["COLOR_0"].as_u64().unwrap() as usize);
    assert_eq!((n, n_col), (xyz_cv.len(), xyz_cv.len()), "every point of points.ply");
    assert!(n > 100);
    let xyz = floats(pos);
    for (i, (p, q)) in xyz.iter().zip(&xyz_cv).enumerate() {
        let want = apply(&a, q.map(|v| v as f64));
        assert!((0..3).all(|k| (p[k] as f64 - want[k]).abs() < 1e-5 * (1.0 + want[k].abs())), "point {i}: {p:?} vs {want:?}");
        assert_eq!(&col[4 * i..4 * i + 4], &[rgb[i][0], rgb[i][1], rgb[i][2], 255]);
    }
    // centred on the median; accessor bounds are the data's
    let acc = &doc["accessors"][prim(0)["attributes"]["POSITION"].as_u64().unwrap() as usize];
    for k in 0..3 {
        let mut axis: Vec<f32> = xyz.iter().map(|p| p[k]).collect();
        axis.sort_by(f32::total_cmp);
        assert!(axis[n / 2].abs() < 1e-3 * (axis[n - 1] - axis[0]), "axis {k} median {}", axis[n / 2]);
        // compared as the f32 they are: serde_json (no float_roundtrip) may read the JSON decimal one f64 ulp off
        assert_eq!((acc["min"][k].as_f64().unwrap() as f32, acc["max"][k].as_f64().unwrap() as f32), (axis[0], axis[n - 1]));
    }
    // 8 segments per camera from its centre; the first camera looks down -Z
    let (lines, m) = common::glb_accessor(&doc, bin, prim(1)["attributes"]["POSITION"].as_u64().unwrap() as usize);
    assert_eq!(m, 16 * 2);
    let lines = floats(lines);
    for (v, e) in pred.extrinsics.as_ref().unwrap().iter().enumerate() {
        let r = e.fixed_view::<3, 3>(0, 0);
        let centre = -(r.transpose() * e.fixed_view::<3, 1>(0, 3));
        let want = apply(&a, [centre.x, centre.y, centre.z]);
        let got = lines[16 * v];
        assert!((0..3).all(|k| (got[k] as f64 - want[k]).abs() < 1e-5), "camera {v} centre {got:?} vs {want:?}");
    }
    let look: Vec<f32> = (0..3).map(|k| (0..4).map(|j| lines[4 * j + 1][k] - lines[0][k]).sum::<f32>()).collect();
    assert!(look[2] < 0.0 && look[2].abs() > 3.0 * look[0].abs().max(look[1].abs()), "first camera looks along {look:?}");
}

/// Largest |a - b| over the pairs, asserted below `bound`.
fn assert_within(what: &str, pairs: impl Iterator<Item = (f32, f32)>, bound: f32) {
    let worst = pairs.map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= bound, "{what}: error {worst} over the bound {bound}");
}

/// Checks decoded Gaussians against the written ones within the format's stated quantisation.
fn assert_quantised(name: &str, got: &Gaussians, want: &Gaussians, pos: f32, colour_dc: f32, rest: [f32; 2]) {
    assert_eq!((got.len(), got.sh_degree), (want.len(), want.sh_degree.min(if rest[0] > 0.0 { 3 } else { 0 })), "{name}");
    let flat = |v: &Vec<[f32; 3]>| v.iter().flatten().copied().collect::<Vec<_>>();
    assert_within(&format!("{name} positions"), flat(&got.means).into_iter().zip(flat(&want.means)), pos);
    assert_within(&format!("{name} opacities"), got.opacities.iter().copied().zip(want.opacities.iter().copied()), 0.5 / 255.0 + 1e-6);
    // ln scale within 1/32 (spz; .splat is exact), inside the representable range
    let ln = |v: &Vec<[f32; 3]>| v.iter().flatten().map(|s| s.ln()).collect::<Vec<_>>();
    assert_within(&format!("{name} ln scales"), ln(&got.scales).into_iter().zip(ln(&want.scales)), 1.0 / 32.0 + 1e-4);
    // rotations: the same up to sign
    for (i, (q, p)) in got.quats_wxyz.iter().zip(&want.quats_wxyz).enumerate() {
        let n = p.iter().map(|v| v * v).sum::<f32>().sqrt();
        let dot: f32 = q.iter().zip(p).map(|(a, b)| a * b / n).sum();
        assert!(dot.abs() > 0.9995, "{name} rotation {i}: {q:?} vs {p:?}");
    }
    let (kg, kw) = (got.num_sh(), want.num_sh());
    for i in 0..want.len() {
        // colour: compared as the rgb a viewer shows (clamped to [0, 1])
        let rgb = |dc: f32| (0.5 + SH_C0 as f32 * dc).clamp(0.0, 1.0);
        assert_within(&format!("{name} colour of {i}"), (0..3).map(|c| (rgb(got.sh[i * kg][c]), rgb(want.sh[i * kw][c]))), colour_dc);
        for k in 1..kg {
            let bound = if k < 4 { rest[0] } else { rest[1] };
            assert_within(&format!("{name} SH {k} of {i}"), (0..3).map(|c| (got.sh[i * kg + k][c], want.sh[i * kw + k][c])), bound);
        }
    }
}

const SPZ_DC: f32 = SH_C0 as f32 * 0.5 / (0.15 * 255.0) + 1e-6;
// rounding to 1/128, then to a bucket centre of 8 (band 1) or 16 (bands 2-3) steps
const SPZ_REST: [f32; 2] = [4.5 / 128.0 + 1e-6, 8.5 / 128.0 + 1e-6];

/// Gaussians that span the formats' ranges: SH rest inside [-1, 1), scales inside spz's [e^-10, e^5.9].
fn synthetic(n: usize, reach: f32) -> Gaussians {
    let w = |i: usize, s: f32| ((i as f32 * s).sin() * 43758.547).fract();
    let mut g = Gaussians { sh_degree: 3, ..Default::default() };
    for i in 0..n {
        g.means.push([w(i, 1.1) * reach, w(i, 2.3) * reach, -w(i, 3.7) * reach]);
        g.scales.push([w(i, 4.1), w(i, 5.3), w(i, 6.7)].map(|v| (v * 6.0 - 3.0).exp()));
        g.opacities.push(w(i, 7.9).abs());
        // every largest-component index, both signs
        let q = [w(i, 8.3), w(i, 9.7), w(i, 10.1), w(i, 11.3)];
        g.quats_wxyz.push(if i < 8 { let mut e = [0.05; 4]; e[i % 4] = if i < 4 { 2.0 } else { -2.0 }; e } else { q });
        g.sh.push([w(i, 12.7) * 1.7, w(i, 13.1) * 1.7, w(i, 14.3) * 1.7]);
        for k in 1..16 {
            g.sh.push([0.0, 1.0, 2.0].map(|c| w(i * 16 + k, 15.1 + c) * 0.99));
        }
    }
    g
}

#[test]
fn spz_round_trips_within_its_quantisation_and_stores_rub() {
    let g = synthetic(500, 40.0);
    let bytes = spz::to_spz_bytes(&g).unwrap();
    let back = spz::parse_spz(&bytes, "synthetic.spz").unwrap();
    assert_quantised("spz", &back, &g, 0.5 / 4096.0 + 1e-5, SPZ_DC, SPZ_REST);
    // the raw stream, read without our decoder: version 3, 12 fractional bits, y and z flipped (RUB)
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&bytes[..]), &mut raw).unwrap();
    assert_eq!((&raw[..4], raw[4], raw[8..12].to_vec(), raw[12], raw[13]), (&b"NGSP"[..], 3, 500u32.to_le_bytes().to_vec(), 3, 12));
    let fixed = |o: usize| i32::from_le_bytes([raw[o], raw[o + 1], raw[o + 2], if raw[o + 2] & 0x80 != 0 { 255 } else { 0 }]);
    for i in 0..5 {
        let p = g.means[i].map(|v| (v * 4096.0).round() as i32);
        assert_eq!([fixed(16 + 9 * i), fixed(19 + 9 * i), fixed(22 + 9 * i)], [p[0], -p[1], -p[2]], "Gaussian {i}");
    }
    // a scene past ±2048 keeps fewer fractional bits, and its positions stay within 2^-fb/2
    let far = synthetic(50, 9000.0);
    let back = spz::parse_spz(&spz::to_spz_bytes(&far).unwrap(), "far.spz").unwrap();
    assert_quantised("far spz", &back, &far, 0.5 / 512.0 + 1e-3, SPZ_DC, SPZ_REST);
}

#[test]
fn splat_round_trips_within_its_quantisation() {
    let g = synthetic(500, 40.0);
    let bytes = splat::to_splat_bytes(&g).unwrap();
    assert_eq!(bytes.len(), 32 * 500);
    let back = splat::parse_splat(&bytes, "synthetic.splat").unwrap();
    // positions and scales are f32; rgb and alpha 0.5/255; no SH rest
    assert_quantised("splat", &back, &g, 0.0, 0.5 / 255.0 + 1e-6, [0.0; 2]);
    assert_eq!(back.means, g.means);
}

#[test]
fn exported_spz_and_splat_match_gaussians_ply() {
    let (_, dir) = exported();
    let ply = splat_wgpu::ply::read_ply(&dir.join("gaussians.ply")).unwrap();
    let spz = spz::parse_spz(&std::fs::read(dir.join("gaussians.spz")).unwrap(), "gaussians.spz").unwrap();
    // the tiny model's rest bands and scales may leave the formats' ranges: compare what they can hold
    let inside = |g: &Gaussians| {
        let k = g.num_sh();
        (0..g.len())
            .filter(|&i| g.sh[i * k + 1..(i + 1) * k].iter().flatten().all(|v| v.abs() < 0.99))
            .filter(|&i| g.scales[i].iter().all(|s| (-10.0..5.9).contains(&s.ln())))
            .collect::<Vec<usize>>()
    };
    let keep = inside(&ply);
    assert!(keep.len() * 2 > ply.len(), "{} of {} Gaussians inside spz's ranges", keep.len(), ply.len());
    let pick = |g: &Gaussians| {
        let k = g.num_sh();
        Gaussians {
            means: keep.iter().map(|&i| g.means[i]).collect(),
            quats_wxyz: keep.iter().map(|&i| g.quats_wxyz[i]).collect(),
            scales: keep.iter().map(|&i| g.scales[i]).collect(),
            opacities: keep.iter().map(|&i| g.opacities[i]).collect(),
            sh: keep.iter().flat_map(|&i| g.sh[i * k..(i + 1) * k].to_vec()).collect(),
            sh_degree: g.sh_degree,
        }
    };
    assert_quantised("gaussians.spz", &pick(&spz), &pick(&ply), 0.5 / 4096.0 + 1e-5, SPZ_DC, SPZ_REST);
    let splat = splat::parse_splat(&std::fs::read(dir.join("gaussians.splat")).unwrap(), "gaussians.splat").unwrap();
    assert_eq!(splat.means, ply.means, "same Gaussians in the same order");
    let dc_only = |g: &Gaussians| Gaussians { sh: (0..g.len()).map(|i| g.sh[i * g.num_sh()]).collect(), sh_degree: 0, ..g.clone() };
    assert_quantised("gaussians.splat", &splat, &dc_only(&ply), 0.0, 0.5 / 255.0 + 1e-6, [0.0; 2]);
}

#[test]
fn bad_files_are_named_and_refused() {
    let g = synthetic(10, 1.0);
    let bytes = spz::to_spz_bytes(&g).unwrap();
    let err = spz::parse_spz(&bytes[..bytes.len() / 2], "cut.spz").unwrap_err();
    assert!(format!("{err:#}").contains("cut.spz"), "{err:#}");
    let err = spz::parse_spz(b"not gzip at all", "plain.spz").unwrap_err();
    assert!(format!("{err:#}").contains("plain.spz"), "{err:#}");
    let err = splat::parse_splat(&[0u8; 33], "odd.splat").unwrap_err();
    assert!(format!("{err:#}").contains("odd.splat") && format!("{err:#}").contains("32-byte"), "{err:#}");
    let mut nan = g.clone();
    nan.means[3][1] = f32::NAN;
    assert!(spz::to_spz_bytes(&nan).is_err());
    let scene = glb::GlbScene { points: glb::Vertices { xyz: vec![[f32::NAN; 3]], rgba: vec![[0; 4]] }, lines: Default::default(), world_to_gltf: nalgebra::Matrix4::identity() };
    assert!(glb::to_glb_bytes(&scene).is_err());
}

#[test]
fn export_help_and_errors_list_the_web_formats() {
    let out = cli::bin().args(["reconstruct", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    for f in ["glb: scene.glb", "spz: gaussians.spz", "splat: gaussians.splat", "gs_ply"] {
        assert!(help.contains(f), "--help lacks `{f}`: {help}");
    }
    let err = parse_formats("npz,webp").unwrap_err().to_string();
    assert!(err.contains("webp") && err.contains("glb | spz | splat"), "{err}");
    // a model without a Gaussian head fails before anything is written
    let out = cli::temp_dir("web-nogs").join("out");
    let o = cli::reconstruct(&[&repo("fixtures/examples/view_0.jpg")], &repo("fixtures/da3/swiglu"), &out, &["--export", "points,glb,spz"]);
    cli::assert_clean_failure(&o, &out, &["no Gaussian head"]);
}
