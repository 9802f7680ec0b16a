//! A tiny OpenVLA-OFT checkpoint folder in the released layout, from the `oft_tiny` golden
//! fixture's weights: the VLA safetensors, the two `torch.save` heads written by
//! `tools/oft/make_head_checkpoints.py` (real torch; action head in bfloat16 as finetune.py
//! trains it, `module.` keys), `dataset_statistics.json` and a `config.json`.
#![allow(dead_code)]

use std::collections::HashMap;

use candle_core::Tensor;
use strata_models::oft::OftConfig;

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures");

/// The fixture's tensors: (weights, `input.*` / `output.*`).
pub fn fixture() -> (HashMap<String, Tensor>, HashMap<String, Tensor>) {
    let all = candle_core::safetensors::load(
        format!("{FIXTURES}/golden/oft_tiny.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    all.into_iter()
        .partition(|(k, _)| !k.starts_with("input.") && !k.starts_with("output."))
}

/// The released layout in a fresh temporary folder.
pub fn released_folder(weights: &HashMap<String, Tensor>) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let vla: HashMap<String, Tensor> = weights
        .iter()
        .filter(|(k, _)| !k.starts_with("action_head.") && !k.starts_with("proprio_projector."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    candle_core::safetensors::save(&vla, dir.path().join("model.safetensors")).unwrap();
    for f in [
        "action_head--150000_checkpoint.pt",
        "proprio_projector--150000_checkpoint.pt",
    ] {
        std::fs::copy(format!("{FIXTURES}/oft_heads/{f}"), dir.path().join(f)).unwrap();
    }
    let cfg = OftConfig::tiny();
    let config = serde_json::json!({
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "text_config": cfg.text_config,
        "pad_token_id": 32000,
        "strata_vision": [cfg.featurizer, cfg.fused_featurizer],
    });
    std::fs::write(dir.path().join("config.json"), config.to_string()).unwrap();
    let fixture: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{FIXTURES}/golden/oft_tiny.json")).unwrap(),
    )
    .unwrap();
    let stats = &fixture["config"]["normalization"]["dataset_statistics"];
    std::fs::write(
        dir.path().join("dataset_statistics.json"),
        stats.to_string(),
    )
    .unwrap();
    dir
}
