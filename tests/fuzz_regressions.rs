//! Every file reader against hostile input (issue 10). The fuzz campaign's seed corpora (`fuzz/corpus/<target>/`)
//! and every input that once crashed, hung or over-allocated a reader (`fixtures/fuzz/<target>/`) go through
//! `nodrift3r::readers::read`: each returns Ok or Err (a panic fails the test, a hang never finishes it). Headers
//! that claim 10^9 records are errors before anything of that size is allocated: a counting allocator checks
//! the largest single allocation request made while reading them.

use nodrift3r::readers::{read, COLMAP_SEPARATOR, TARGETS};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::{Path, PathBuf};

/// The system allocator, recording the largest request of the current thread.
struct Tracking;

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = LARGEST.try_with(|m| m.set(m.get().max(layout.size())));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = LARGEST.try_with(|m| m.set(m.get().max(new_size)));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Tracking = Tracking;

/// Reads `data` with `target`, returning the error text and the largest allocation made meanwhile.
fn read_tracked(target: &str, data: &[u8]) -> (Result<(), String>, usize) {
    LARGEST.with(|m| m.set(0));
    let r = read(target, data).map_err(|e| format!("{e:#}"));
    (r, LARGEST.with(Cell::get))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `(target, file)` for every file under `dir/<target>/`; a folder that is not a target fails.
fn recorded_inputs(dir: &Path) -> Vec<(String, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut out = Vec::new();
    for sub in entries.map(|e| e.unwrap().path()) {
        let target = sub.file_name().unwrap().to_string_lossy().into_owned();
        assert!(TARGETS.contains(&target.as_str()), "{}: `{target}` is not a fuzz target", dir.display());
        for file in std::fs::read_dir(&sub).unwrap().map(|e| e.unwrap().path()) {
            out.push((target.clone(), file));
        }
    }
    out.sort();
    out
}

#[test]
fn every_seed_and_every_regression_file_returns() {
    let seeds = recorded_inputs(&root().join("fuzz/corpus"));
    let regressions = recorded_inputs(&root().join("fixtures/fuzz"));
    let mut accepted = std::collections::BTreeSet::new();
    for (target, file) in seeds.iter().chain(&regressions) {
        let data = std::fs::read(file).unwrap();
        let (r, largest) = read_tracked(target, &data);
        // nothing may allocate beyond what the file's size justifies (f16 tensors double, decoded values
        // take a few times their text; 64 MiB is far above both for these small files)
        assert!(largest < (64 << 20).max(16 * data.len()), "{}: a {largest}-byte allocation", file.display());
        if r.is_ok() {
            accepted.insert(target.clone());
        }
    }
    // the seeds reach each reader's end: every target has a seed it accepts
    let all: std::collections::BTreeSet<String> = TARGETS.iter().map(|t| t.to_string()).collect();
    assert_eq!(accepted, all, "targets without an accepted seed");
}

/// The error of `target` on `data`, with the check that nothing near the claimed size was allocated.
fn refused(target: &str, data: &[u8]) -> String {
    let (r, largest) = read_tracked(target, data);
    assert!(largest < 1 << 20, "{target}: a {largest}-byte allocation for a {}-byte file", data.len());
    r.expect_err("a header claiming more records than the file holds was accepted")
}

#[test]
fn ply_claiming_a_billion_vertices_is_an_error() {
    let props: String = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2"]
        .iter()
        .chain(&["rot_0", "rot_1", "rot_2", "rot_3"])
        .map(|p| format!("property float {p}\n"))
        .collect();
    for format in ["binary_little_endian", "ascii"] {
        let ply = format!("ply\nformat {format} 1.0\nelement vertex 1000000000\n{props}end_header\n0 0 0 0");
        let e = refused("ply", ply.as_bytes());
        assert!(e.contains("claims 1000000000 rows"), "{e}");
    }
    // an element before the vertices claiming 10^9 list rows
    let ply = format!("ply\nformat binary_little_endian 1.0\nelement face 1000000000\nproperty list uchar int idx\nelement vertex 1\n{props}end_header\n");
    assert!(refused("ply", ply.as_bytes()).contains("element `face` claims"));
}

/// Rows of an element without properties hold no bytes: 10^18 of them are skipped at once, not looped over.
#[test]
fn ply_property_less_rows_cost_nothing() {
    let props: String = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2"]
        .iter()
        .chain(&["rot_0", "rot_1", "rot_2", "rot_3"])
        .map(|p| format!("property float {p}\n"))
        .collect();
    let ply = format!("ply\nformat ascii 1.0\nelement empty 1000000000000000000\nelement vertex 1\n{props}end_header\n{}", "1 ".repeat(14));
    let g = splat_wgpu::ply::parse_ply(ply.as_bytes(), "empty.ply").unwrap();
    assert_eq!(g.len(), 1);
}

fn colmap_bin(cameras: &[u8], images: &[u8]) -> Vec<u8> {
    [cameras, COLMAP_SEPARATOR, images].concat()
}

#[test]
fn colmap_bin_claiming_a_billion_records_is_an_error() {
    let billion = 1_000_000_000u64.to_le_bytes();
    let e = refused("colmap_bin", &colmap_bin(&[&billion[..], &[0; 40]].concat(), &[]));
    assert!(e.contains("claims 1000000000 cameras"), "{e}");
    // one valid PINHOLE camera, then images claiming 10^9 entries
    let mut cam = 1u64.to_le_bytes().to_vec();
    cam.extend(7u32.to_le_bytes().iter().chain(&1u32.to_le_bytes()).chain(&64u64.to_le_bytes()).chain(&48u64.to_le_bytes()));
    cam.extend([50f64, 50.0, 32.0, 24.0].iter().flat_map(|v| v.to_le_bytes()));
    let e = refused("colmap_bin", &colmap_bin(&cam, &[&billion[..], &[0; 100]].concat()));
    assert!(e.contains("claims 1000000000 images"), "{e}");
    // one image claiming 10^9 2D points
    let mut img = 1u64.to_le_bytes().to_vec();
    img.extend(1u32.to_le_bytes());
    img.extend([1f64, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0].iter().flat_map(|v| v.to_le_bytes()));
    img.extend(7u32.to_le_bytes().iter().chain(b"a.png\0").chain(&billion));
    img.extend([0; 48]);
    let e = refused("colmap_bin", &colmap_bin(&cam, &img));
    assert!(e.contains("claims 1000000000 2D points"), "{e}");
}

fn safetensors_file(header: &str, data: &[u8]) -> Vec<u8> {
    [&(header.len() as u64).to_le_bytes()[..], header.as_bytes(), data].concat()
}

#[test]
fn safetensors_claiming_a_billion_elements_is_an_error() {
    // a header length of 10^9 in a small file
    refused("safetensors", &[&1_000_000_000u64.to_le_bytes()[..], b"{}"].concat());
    // a tensor of 10^9 elements backed by 4 bytes, and one whose shape product overflows
    for shape in ["[1000000000]", "[4294967296,4294967296,4294967296]"] {
        let header = format!(r#"{{"t":{{"dtype":"F32","shape":{shape},"data_offsets":[0,4]}}}}"#);
        refused("safetensors", &safetensors_file(&header, &[0; 4]));
    }
}
