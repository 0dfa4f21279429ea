//! GPU paths that random scenes do not reach: empty scenes, band splitting, chunked uploads (bit-deterministic
//! across bands), bad input and adapter selection.
mod common;
use common::{assert_same_bits, camera, out_grads, scene, Rng};
use splat_wgpu::{cpu, AdapterChoice, Gaussians, RenderOptions, Renderer, RendererConfig};

fn max_diff(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn empty_and_invisible_scenes_render_the_background() {
    let r = Renderer::new().unwrap();
    let mut rng = Rng::new(5);
    let cam = camera(&mut rng, 37, 21);
    let o = RenderOptions { background: [0.25, 0.5, 1.0], ..Default::default() };
    let empty = Gaussians { sh_degree: 2, ..Default::default() };
    let out = r.render(&empty, &cam, &o).unwrap();
    assert!(out.rgb.iter().all(|p| *p == o.background) && out.alpha.iter().all(|&a| a == 0.0));
    // Everything behind the camera: the full pipeline runs with zero intersections.
    let mut g = scene(&mut rng, 50, 1, 0.9, false);
    for m in &mut g.means {
        m[2] = -m[2].abs() - 1.0;
    }
    let out = r.render(&g, &cam, &o).unwrap();
    assert!(out.rgb.iter().all(|p| *p == o.background), "behind-camera Gaussians must not draw");
    let go = out_grads::<f32>(&mut rng, (37 * 21) as usize);
    let (_, grads) = r.render_backward(&g, &cam, &o, &go).unwrap();
    assert!(grads.means.iter().flatten().all(|&v| v == 0.0));
}

#[test]
fn band_splitting_chunking_and_cas_atomics_give_the_same_result() {
    let mut rng = Rng::new(77);
    let cam = camera(&mut rng, 48, 40);
    let g = scene(&mut rng, 300, 3, 1.0, true);
    let go = out_grads::<f32>(&mut rng, (48 * 40) as usize);
    let o = RenderOptions { background: [0.3, 0.3, 0.3], ..Default::default() };
    let reference = cpu::render(&g, &cam, &o).unwrap();
    let plain = Renderer::new().unwrap();
    let (out_a, gr_a) = plain.render_backward(&g, &cam, &o, &go).unwrap();
    // A 32 KiB binding limit: 2 upload chunks of SH, and bands of tile rows; plus a tiny per-pass cap.
    let small = Renderer::with_config(&RendererConfig { disable_float_atomics: true, max_binding_bytes: Some(32 * 1024), ..Default::default() }).unwrap();
    assert!(!small.native_float_atomics());
    let o_split = RenderOptions { max_intersections_per_pass: Some(400), ..o };
    let (out_b, gr_b) = small.render_backward(&g, &cam, &o_split, &go).unwrap();
    let (passes, chunks, isect) = small.last_stats();
    eprintln!("split run: {passes} band passes, {chunks} upload chunks, {isect} intersections");
    assert!(passes > 1 && chunks > 1 && isect > 400, "the small limits did not force splitting");
    let e_ref = max_diff(&out_a.rgb, &reference.rgb);
    let e_split = max_diff(&out_b.rgb, &out_a.rgb);
    eprintln!("plain vs CPU {e_ref:.2e}; split+chunked+CAS vs plain {e_split:.2e}");
    assert!(e_ref <= 1e-5 && e_split <= 1e-6);
    let ga: Vec<f32> = gr_a.sh.iter().flatten().chain(gr_a.means.iter().flatten()).copied().collect();
    let gb: Vec<f32> = gr_b.sh.iter().flatten().chain(gr_b.means.iter().flatten()).copied().collect();
    let scale = ga.iter().fold(0f32, |m, v| m.max(v.abs()));
    let eg = ga.iter().zip(&gb).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max) / scale;
    eprintln!("gradient difference (relative to max) {eg:.2e}");
    assert!(scale > 0.0 && eg <= 1e-5);
    // Several bands add into the same Gaussians in a fixed band order: repeating either run repeats its bits.
    let (_, gr_b2) = small.render_backward(&g, &cam, &o_split, &go).unwrap();
    assert_same_bits(&gr_b, &gr_b2, "split run repeated");
    let (_, gr_a2) = plain.render_backward(&g, &cam, &o, &go).unwrap();
    assert_same_bits(&gr_a, &gr_a2, "plain run repeated");
    // A pass cap below one tile row's intersections is an error, not a hang or a panic.
    let err = small.render(&g, &cam, &RenderOptions { max_intersections_per_pass: Some(1), ..o }).unwrap_err();
    assert!(err.to_string().contains("intersections"), "{err}");
}

#[test]
fn bad_input_and_unknown_adapter_are_errors() {
    let r = Renderer::new().unwrap();
    let mut rng = Rng::new(9);
    let cam = camera(&mut rng, 16, 16);
    let mut g = scene(&mut rng, 4, 1, 0.5, false);
    g.sh.pop();
    let err = r.render(&g, &cam, &RenderOptions::default()).unwrap_err();
    assert!(err.to_string().contains("sh"), "{err}");
    let ok = scene(&mut rng, 4, 1, 0.5, false);
    let err = r.render(&ok, &cam, &RenderOptions { near: -1.0, ..Default::default() }).unwrap_err();
    assert!(err.to_string().contains("near"), "{err}");
    for bad in ["no-such-adapter-xyz", "#999", "pci:0000:ff:1f.7"] {
        let e = Renderer::with_config(&RendererConfig { adapter: Some(AdapterChoice::parse(bad)), ..Default::default() }).err().unwrap();
        assert!(e.to_string().contains("matches no adapter") && e.to_string().contains("#0 "), "{bad}: {e}");
    }
}

/// An adapter picked by its index is the adapter listed under that index; a PCI bus id is matched whatever its
/// spelling (CUDA prints 8-digit domains, Vulkan 4), and the choice strings parse as documented.
#[test]
fn adapters_are_picked_by_index_and_pci_bus_id() {
    assert_eq!(AdapterChoice::parse("#2"), AdapterChoice::Index(2));
    assert_eq!(AdapterChoice::parse("1"), AdapterChoice::Index(1));
    assert_eq!(AdapterChoice::parse("pci:00000000:3B:00.0"), AdapterChoice::PciBusId("0000:3b:00.0".into()));
    assert_eq!(AdapterChoice::parse("pci:3b:00.0"), AdapterChoice::PciBusId("0000:3b:00.0".into()));
    assert_eq!(AdapterChoice::parse("llvmpipe"), AdapterChoice::Name("llvmpipe".into()));
    let listed = splat_wgpu::list_adapters();
    assert!(!listed.is_empty(), "no adapter listed (lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)");
    for (i, line) in listed.iter().enumerate() {
        let r = Renderer::with_config(&RendererConfig { adapter: Some(AdapterChoice::Index(i)), ..Default::default() }).unwrap();
        assert!(line.starts_with(&format!("#{i} {}", r.adapter_name().split(" (").next().unwrap())), "{line} vs {}", r.adapter_name());
        let pci = r.pci_bus_id();
        if !pci.is_empty() {
            let by_pci = Renderer::with_config(&RendererConfig { adapter: Some(AdapterChoice::parse(&format!("pci:{pci}"))), ..Default::default() }).unwrap();
            assert_eq!(by_pci.pci_bus_id(), pci);
        }
    }
}
