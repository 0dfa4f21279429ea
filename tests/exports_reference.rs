//! The `points` and `gs_ply` exports against what the DA3 reference exporters wrote for the same prediction
//! (fixtures/exports/, made by scripts/make_export_fixtures.py: 2 views of 36x48 with ties at the confidence
//! threshold and at the depth quantile, and pixels with depth <= 0).
//!
//! - `points` vs `export_to_glb`'s scene.glb: the same adaptive threshold, the same kept pixels in the same order
//!   (ours moved by the exporter's recorded alignment equal the GLB vertices), the same colours. The reference
//!   subsamples at random only above 1M points, which this prediction stays under.
//! - `gs_ply` vs `export_to_gs_ply`'s ply: the same kept Gaussians (border trim and the per-view 0.9 depth
//!   quantile, `<=`), the same properties in the same order, the same values.

mod common;

use candle_core::{DType, Tensor};
use common::{host, Trace};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector4};
use nodrift3r::export::gaussians::{selected_indices, to_splats};
use nodrift3r::export::points::{colored_points, conf_threshold, PointsOptions};
use nodrift3r::prediction::{Gaussians, Prediction};

fn fixtures() -> (Trace, Trace) {
    (Trace::load("exports/prediction.safetensors").unwrap(), Trace::load("exports/reference.safetensors").unwrap())
}

fn prediction(p: &Trace) -> Prediction {
    let depth = p.get("depth").unwrap();
    let (n, h, w) = depth.dims3().unwrap();
    let pixels = p.get("image").unwrap().flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let images = pixels.chunks(h * w * 3).map(|c| image::RgbImage::from_raw(w as u32, h as u32, c.to_vec()).unwrap()).collect();
    let ext = host(&p.get("extrinsics").unwrap());
    let intr = host(&p.get("intrinsics").unwrap());
    let extrinsics = (0..n).map(|v| Matrix3x4::from_fn(|r, c| ext[v * 16 + r * 4 + c] as f64)).collect();
    let intrinsics = (0..n).map(|v| Matrix3::from_fn(|r, c| intr[v * 9 + r * 3 + c] as f64)).collect();
    let g = |k: &str| p.get(&format!("gs_{k}")).unwrap();
    Prediction {
        names: (0..n).map(|v| format!("view_{v}")).collect(),
        height: h,
        width: w,
        images,
        depth,
        conf: p.get("conf").unwrap(),
        ray: None,
        ray_conf: None,
        sky: None,
        extrinsics: Some(extrinsics),
        intrinsics: Some(intrinsics),
        gaussians: Some(Gaussians {
            means: g("means"),
            scales: g("scales"),
            rotations: g("rotations"),
            harmonics: g("harmonics"),
            opacities: g("opacities"),
        }),
        reference_view: 0,
        is_metric: false,
    }
}

fn values_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

#[test]
fn points_match_the_reference_glb() {
    let (p, r) = fixtures();
    let pred = prediction(&p);
    let opts = PointsOptions::default();
    let thr = conf_threshold(&host(&pred.conf), &opts);
    let ref_thr = values_f64(&r.get("points_conf_threshold").unwrap())[0];
    assert!((thr - ref_thr).abs() <= 1e-6, "threshold {thr} vs the reference's {ref_thr}");
    let ours = colored_points(&pred, &opts).unwrap();
    let ref_xyz = host(&r.get("points_glb_xyz").unwrap());
    let ref_rgb = r.get("points_glb_rgb").unwrap().flatten_all().unwrap().to_vec1::<u8>().unwrap();
    assert_eq!(ours.xyz.len(), ref_xyz.len() / 3, "kept points: ours {} vs the reference's {}", ours.xyz.len(), ref_xyz.len() / 3);
    assert!(ours.xyz.len() > 1000 && ours.xyz.len() < 3456, "the filter should drop some pixels, not all");
    let a = values_f64(&r.get("points_alignment").unwrap());
    let align = Matrix4::from_fn(|i, j| a[i * 4 + j]);
    let mut worst = 0f64;
    for (j, (xyz, rgb)) in ours.xyz.iter().zip(&ours.rgb).enumerate() {
        let moved = align * Vector4::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64, 1.0);
        for k in 0..3 {
            worst = worst.max((moved[k] - ref_xyz[3 * j + k] as f64).abs());
        }
        assert_eq!(rgb[..], ref_rgb[3 * j..3 * j + 3], "colour of point {j}");
    }
    eprintln!("points: {} kept, threshold {thr}, max |xyz - glb| {worst:.2e}", ours.xyz.len());
    // the reference inverts K and w2c in float32; the scene spans ~5 units
    assert!(worst <= 2e-5, "points differ from the GLB by {worst:.3e}");
}

#[test]
fn gaussians_match_the_reference_gs_ply() {
    let (p, r) = fixtures();
    let pred = prediction(&p);
    let (n, h, w) = (pred.names.len(), pred.height, pred.width);
    let depth = host(&pred.depth);
    let ref_quant = host(&r.get("gs_depth_quantile").unwrap());
    for (v, q) in ref_quant.iter().enumerate() {
        let ours = nodrift3r::geometry::quantile::quantile(&depth[v * h * w..(v + 1) * h * w], 0.9).unwrap();
        // measured: view 1 differs by one f32 ulp (3.3080068 vs torch 3.3080065): the lerp is rounded differently
        assert!((ours - q).abs() <= 2.0 * f32::EPSILON * q.abs(), "view {v}: 0.9 depth quantile {ours} vs {q}");
    }
    let kept: Vec<usize> = r.get("gs_kept").unwrap().to_vec1::<i64>().unwrap().into_iter().map(|i| i as usize).collect();
    assert_eq!(selected_indices(&depth, n, h, w, 0.9), kept, "kept Gaussians");
    assert!(kept.len() < n * (h - 2) * (w - 2), "the depth quantile should prune some interior pixels");

    let bytes = splat_wgpu::ply::to_ply_bytes(&to_splats(&pred).unwrap()).unwrap();
    let end = bytes.windows(11).position(|x| x == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8_lossy(&bytes[..end]);
    let ours_props: Vec<&str> = header.lines().filter_map(|l| l.strip_prefix("property float ")).collect();
    // ours keeps every SH band the head predicts (f_rest_*), the reference only DC: compare the shared columns
    let props: Vec<&str> = ours_props.iter().copied().filter(|p| !p.starts_with("f_rest_")).collect();
    assert_eq!(props, ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]);
    let table = r.get("gs_ply_table").unwrap();
    assert_eq!(table.dims(), [kept.len(), props.len()], "the reference's table");
    let reference = host(&table);
    let row: Vec<f32> = bytes[end..].chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
    assert_eq!(row.len(), kept.len() * ours_props.len());
    let shared: Vec<usize> = props.iter().map(|p| ours_props.iter().position(|q| q == p).unwrap()).collect();
    let ours: Vec<f32> = row.chunks_exact(ours_props.len()).flat_map(|r| shared.iter().map(|&c| r[c])).collect();
    assert_eq!(ours.len(), reference.len());
    for (col, name) in props.iter().enumerate() {
        // positions and SH are copies; opacity is a logit (ours in f64), scales logs, rotations renormalised
        let tol = match *name {
            "opacity" => 2e-5,
            _ if name.starts_with("scale") || name.starts_with("rot") => 1e-6,
            _ => 0.0,
        };
        let worst = (0..kept.len()).map(|i| (ours[i * props.len() + col] - reference[i * props.len() + col]).abs()).fold(0f32, f32::max);
        assert!(worst <= tol, "{name}: max difference {worst:.3e} > {tol:.0e}");
    }
}
