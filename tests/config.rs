//! config.json in both forms: `{"model_name": <preset>}` and the reference YAML mirrored under `config`
//! (the real presets as the reference's own loader resolves them, fixtures/da3/presets/).

use nodrift3r::config::{preset, ModelConfig, PRESETS};
use serde_json::json;

fn preset_file(name: &str) -> serde_json::Value {
    let p = format!("{}/fixtures/da3/presets/{name}.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap()
}

#[test]
fn yaml_mirrors_of_every_preset_parse_to_the_preset() {
    for name in PRESETS {
        let full = preset_file(name);
        assert!(full.get("config").is_some(), "{name}: fixture carries a config object");
        assert_eq!(ModelConfig::from_json(&full).unwrap(), preset(name).unwrap(), "{name}");
        assert_eq!(ModelConfig::from_json(&json!({ "model_name": name })).unwrap(), preset(name).unwrap());
    }
}

#[test]
fn explicit_sizes_override_the_vit_table() {
    let mut cfg = preset_file("da3-large");
    let net = &mut cfg["config"]["net"];
    net["embed_dim"] = json!(64);
    net["depth"] = json!(4);
    net["num_heads"] = json!(1);
    net["ffn_layer"] = json!("swiglufused");
    net["out_layers"] = json!([0, 1, 2, 3]);
    net["alt_start"] = json!(2);
    cfg["config"]["head"]["dim_in"] = json!(128);
    cfg["config"]["cam_dec"]["dim_in"] = json!(128);
    let ModelConfig::Single(n) = ModelConfig::from_json(&cfg).unwrap() else { panic!("single net") };
    assert_eq!((n.backbone.embed_dim, n.backbone.depth, n.backbone.num_heads), (64, 4, 1));
    assert_eq!(n.backbone.ffn, nodrift3r::config::FfnKind::SwiGlu);
    assert_eq!(n.backbone.ffn_hidden(), 176, "SwiGLU hidden (int(256*2/3)+7)//8*8");
}

#[test]
fn inconsistent_configs_are_rejected_with_a_reason() {
    let cases: Vec<(serde_json::Value, &str)> = vec![
        (json!({}), "model_name"),
        (json!({ "model_name": "da3-huge" }), "unknown DA3 preset"),
        ({
            let mut c = preset_file("da3-small");
            c["config"]["head"]["dim_in"] = json!(100);
            c
        }, "does not match the backbone"),
        ({
            let mut c = preset_file("da3-small");
            c["config"]["net"]["out_layers"] = json!([1, 2, 30, 40]);
            c
        }, "out_layers"),
        ({
            let mut c = preset_file("da3-small");
            c["config"]["net"]["ffn_layer"] = json!("moe");
            c
        }, "ffn_layer"),
    ];
    for (cfg, needle) in cases {
        let err = format!("{:#}", ModelConfig::from_json(&cfg).unwrap_err());
        assert!(err.contains(needle), "`{err}` lacks `{needle}`");
    }
}
