//! The engine's expected tensor names and shapes for every official preset equal the reference's
//! module state dicts (fixtures/da3_keys, copied from the design notes), so a real checkpoint loads.

use nodrift3r::config::{preset, PRESETS};
use nodrift3r::model::net::Da3Model;
use nodrift3r::weights::{stored_name, KeyRecorder};
use std::collections::BTreeMap;

fn reference_keys(preset: &str) -> BTreeMap<String, Vec<usize>> {
    let path = format!("{}/fixtures/da3_keys/keys_{preset}.txt", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let mut keys = BTreeMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let mut cols = line.split('\t');
        let name = cols.next().unwrap().to_string();
        let shape: Vec<usize> = cols
            .next()
            .unwrap()
            .trim_matches(['[', ']'])
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().parse().unwrap())
            .collect();
        // The release stores the shared LayerNorm once; its aliases are not separate tensors.
        keys.insert(stored_name(&name).into_owned(), shape);
    }
    keys
}

#[test]
fn every_preset_requests_exactly_the_reference_keys() {
    for name in PRESETS {
        let cfg = preset(name).unwrap();
        let recorder = KeyRecorder::default();
        Da3Model::new(recorder.var_builder(), &cfg).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let ours = recorder.recorded();
        let theirs = reference_keys(name);
        let missing: Vec<_> = theirs.keys().filter(|k| !ours.contains_key(*k)).collect();
        let extra: Vec<_> = ours.keys().filter(|k| !theirs.contains_key(*k)).collect();
        assert!(missing.is_empty(), "{name}: the engine never reads {} reference keys, e.g. {:?}", missing.len(), &missing[..missing.len().min(5)]);
        assert!(extra.is_empty(), "{name}: the engine reads {} keys the reference lacks, e.g. {:?}", extra.len(), &extra[..extra.len().min(5)]);
        for (k, shape) in &theirs {
            assert_eq!(&ours[k], shape, "{name}: shape of {k}");
        }
        // 6 alias keys (3 weights + 3 biases) per DualDPT are folded into output_conv2_aux.0.2
        let dual_dpts = if name.contains("metric") || name.contains("mono") { 0 } else { 1 };
        let listed = std::fs::read_to_string(format!("{}/fixtures/da3_keys/keys_{name}.txt", env!("CARGO_MANIFEST_DIR")))
            .unwrap()
            .lines()
            .filter(|l| !l.trim().is_empty())
            .count();
        assert_eq!(ours.len(), listed - 6 * dual_dpts, "{name}: stored key count");
    }
}
