//! The projection against gsplat 1.5.3's pure-PyTorch reference (fixtures/gsplat/projection.json, float64;
//! made by scripts/make_gsplat_fixtures.py). The torch reference has a fixed 3.33-sigma extent, so the
//! comparison runs with `opacity_aware_extent: false`.
mod common;

use common::{arr, chunks, json_camera, json_gaussians};
use serde_json::Value;
use splat_wgpu::{cpu, RenderOptions, Renderer};

#[test]
fn projection_matches_gsplat_torch_reference() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/gsplat/projection.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).expect("fixtures/gsplat/projection.json")).unwrap();
    let o = RenderOptions { opacity_aware_extent: false, ..Default::default() };
    let mut checked = 0;
    let renderer = Renderer::new().unwrap();
    for (si, s) in doc["scenes"].as_array().unwrap().iter().enumerate() {
        let cam = json_camera(&s["camera"]);
        let g = json_gaussians(s);
        let gs = &s["gsplat"];
        let radii = chunks::<2>(&gs["radii"]);
        let means2d = chunks::<2>(&gs["means2d"]);
        let conics = chunks::<3>(&gs["conics"]);
        let depths = arr(&gs["depths"]);
        let colors = chunks::<3>(&gs["colors"]);
        let comps = arr(&gs["compensations"]);
        let proj = cpu::project_all(&g, &cam, &o).unwrap();
        let oa = RenderOptions { antialiased: true, ..o };
        let proj_aa = cpu::project_all(&g, &cam, &oa).unwrap();
        let (mut e_xy, mut e_con, mut e_col, mut e_comp) = (0f64, 0f64, 0f64, 0f64);
        for i in 0..g.len() {
            let visible = radii[i][0] > 0.0 && radii[i][1] > 0.0;
            assert_eq!(proj[i].valid, visible, "scene {si} Gaussian {i}: visibility differs (gsplat radii {:?})", radii[i]);
            if !visible {
                continue;
            }
            let p = &proj[i];
            assert_eq!(p.radius, radii[i], "scene {si} Gaussian {i}: radii");
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1.0);
            e_xy = e_xy.max(rel(p.xy[0], means2d[i][0])).max(rel(p.xy[1], means2d[i][1]));
            assert!((p.depth - depths[i]).abs() < 1e-12);
            let cs = conics[i].iter().fold(0f64, |m, v| m.max(v.abs()));
            for k in 0..3 {
                e_con = e_con.max((p.conic[k] - conics[i][k]).abs() / cs);
                e_col = e_col.max((p.color[k] - colors[i][k]).abs());
            }
            if proj_aa[i].valid { e_comp = e_comp.max((proj_aa[i].opacity / g.opacities[i] - comps[i]).abs()); }
            checked += 1;
        }
        // The WGSL projection (f32) against the same f64 reference.
        let gpu = renderer.project(&g.cast::<f32>(), &cam.cast::<f32>(), &o).unwrap();
        let cpu32 = cpu::project_all(&g.cast::<f32>(), &cam.cast::<f32>(), &o).unwrap();
        let mut ce_xy = 0f64;
        let (mut ge_xy, mut ge_con, mut ge_col) = (0f64, 0f64, 0f64);
        for i in 0..g.len() {
            let visible = radii[i][0] > 0.0 && radii[i][1] > 0.0;
            assert_eq!(gpu[i].valid, visible, "scene {si} Gaussian {i}: GPU visibility differs");
            if !visible {
                continue;
            }
            let p = &gpu[i];
            assert_eq!([p.radius[0] as f64, p.radius[1] as f64], radii[i], "scene {si} Gaussian {i}: GPU radii");
            let rel = |a: f32, b: f64| (a as f64 - b).abs() / b.abs().max(1.0);
            ge_xy = ge_xy.max(rel(p.xy[0], means2d[i][0])).max(rel(p.xy[1], means2d[i][1]));
            ce_xy = ce_xy.max(rel(cpu32[i].xy[0], means2d[i][0])).max(rel(cpu32[i].xy[1], means2d[i][1]));
            let cs = conics[i].iter().fold(0f64, |m, v| m.max(v.abs()));
            for k in 0..3 {
                ge_con = ge_con.max((p.conic[k] as f64 - conics[i][k]).abs() / cs);
                ge_col = ge_col.max((p.color[k] as f64 - colors[i][k]).abs());
            }
        }
        eprintln!("scene {si} WGSL: means2d rel {ge_xy:.1e} (CPU f32: {ce_xy:.1e}), conics rel {ge_con:.1e}, colours abs {ge_col:.1e}");
        // f32 rounding of the f64 inputs (world means, w2c) alone moves means2d by ~1e-5 relative.
        assert!(ge_xy < 5e-5 && ge_con < 1e-4 && ge_col < 1e-5);
        eprintln!("scene {si} (SH degree {}): means2d rel {e_xy:.1e}, conics rel {e_con:.1e}, colours abs {e_col:.1e}, compensation abs {e_comp:.1e}", g.sh_degree);
        // Conics and compensations see eps2d = 0.3 rounded to f32 (RenderOptions are f32): ~4e-8 relative.
        assert!(e_xy < 1e-10 && e_col < 1e-10 && e_con < 2e-7 && e_comp < 2e-7);
    }
    assert!(checked > 100, "only {checked} visible Gaussians in the fixture");
}
