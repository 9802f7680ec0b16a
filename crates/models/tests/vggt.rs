//! VGGT aggregator: full-size parameter manifest, checkpoint loading (single, sharded, full VGGT
//! with heads, bare, bf16) and the errors for bad checkpoints and bad images.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use strata_models::checkpoint::{num_params, Checkpoint};
use strata_models::vggt::{Aggregator, AggregatorConfig};
use strata_models::Error;

#[path = "../../../tests/support/compare.rs"]
mod compare;
use compare::max_rel;

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");

/// The `vggt_tiny` fixture config (98², embed 64, DINO depth 2 / 4 heads, trunk depth 3 / 4 heads).
fn tiny_config() -> AggregatorConfig {
    AggregatorConfig::reduced(98, 64, 4, 2, 3)
}

/// All tensors of the tiny fixture: (weights under `aggregator.*`, inputs/outputs).
fn tiny_tensors() -> (HashMap<String, Tensor>, HashMap<String, Tensor>) {
    let all =
        candle_core::safetensors::load(format!("{FIXTURES}/vggt_tiny.safetensors"), &Device::Cpu)
            .unwrap();
    all.into_iter()
        .partition(|(k, _)| !k.starts_with("input.") && !k.starts_with("output."))
}

fn save(dir: &Path, file: &str, tensors: &HashMap<String, Tensor>) -> PathBuf {
    let p = dir.join(file);
    candle_core::safetensors::save(tensors, &p).unwrap();
    p
}

/// Loads `path` with the tiny config and checks its last layer against the fixture.
fn load_and_check(path: &Path, dtype: DType, tol: f32) {
    let (_, io) = tiny_tensors();
    let ckpt = Checkpoint::open(path).unwrap();
    let model = Aggregator::from_checkpoint(&tiny_config(), &ckpt, dtype, &Device::Cpu).unwrap();
    let images = io["input.images"].to_dtype(dtype).unwrap();
    let out = model.forward(&images).unwrap();
    let got = out.last().to_dtype(DType::F32).unwrap();
    let err = max_rel(&got, &io["output.output_list_last"]);
    assert!(err < tol, "{}: rel err {err}", path.display());
}

#[test]
fn full_config_matches_official_manifest() {
    let text =
        std::fs::read_to_string(format!("{FIXTURES}/manifests/vggt_1b_aggregator.json")).unwrap();
    let manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
    let want: std::collections::BTreeMap<String, Vec<usize>> =
        serde_json::from_value(manifest["keys"].clone()).unwrap();
    // Built through the real constructor against a shape recorder: no weight is allocated.
    let spec = Aggregator::param_spec(&AggregatorConfig::default()).unwrap();
    let got: std::collections::BTreeMap<String, Vec<usize>> = spec
        .iter()
        .map(|(k, v)| (format!("aggregator.{k}"), v.clone()))
        .collect();
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}, extra {extra:?}"
    );
    for (k, shape) in &want {
        assert_eq!(&got[k], shape, "shape of {k}");
    }
    assert_eq!(got.len(), 1210);
    assert_eq!(num_params(&spec), 909_112_320);
    assert_eq!(manifest["total_parameters"].as_u64(), Some(909_112_320));
}

#[test]
fn loads_full_vggt_checkpoint_with_heads_bare_and_sharded() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, _) = tiny_tensors();

    // A full VGGT state dict: aggregator.* plus heads, which are ignored.
    let mut full = weights.clone();
    for head in [
        "camera_head.trunk.0.weight",
        "depth_head.proj.weight",
        "point_head.x",
        "track_head.y",
    ] {
        full.insert(
            head.into(),
            Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
        );
    }
    load_and_check(
        &save(dir.path(), "full.safetensors", &full),
        DType::F32,
        1e-4,
    );

    // A bare aggregator state dict (no prefix).
    let bare: HashMap<String, Tensor> = weights
        .iter()
        .map(|(k, v)| {
            (
                k.strip_prefix("aggregator.").unwrap().to_string(),
                v.clone(),
            )
        })
        .collect();
    load_and_check(
        &save(dir.path(), "bare.safetensors", &bare),
        DType::F32,
        1e-4,
    );

    // Two shards and a Hugging Face index, opened by directory.
    let shard_dir = dir.path().join("sharded");
    std::fs::create_dir(&shard_dir).unwrap();
    let (a, b): (HashMap<_, _>, HashMap<_, _>) = weights
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .partition(|(k, _)| k.contains("frame_blocks"));
    save(&shard_dir, "model-00001-of-00002.safetensors", &a);
    save(&shard_dir, "model-00002-of-00002.safetensors", &b);
    let mut map = serde_json::Map::new();
    for k in a.keys() {
        map.insert(k.clone(), "model-00001-of-00002.safetensors".into());
    }
    for k in b.keys() {
        map.insert(k.clone(), "model-00002-of-00002.safetensors".into());
    }
    let index = serde_json::json!({"metadata": {}, "weight_map": map});
    std::fs::write(
        shard_dir.join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    load_and_check(&shard_dir, DType::F32, 1e-4);
    assert_eq!(Checkpoint::open(&shard_dir).unwrap().files().len(), 2);

    // bf16 weights load and run (upcast to the requested dtype).
    let bf16: HashMap<String, Tensor> = weights
        .iter()
        .map(|(k, v)| (k.clone(), v.to_dtype(DType::BF16).unwrap()))
        .collect();
    load_and_check(
        &save(dir.path(), "bf16.safetensors", &bf16),
        DType::F32,
        3e-2,
    );
}

fn checkpoint_error(tensors: &HashMap<String, Tensor>) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = save(dir.path(), "bad.safetensors", tensors);
    let ckpt = Checkpoint::open(&path).unwrap();
    match Aggregator::from_checkpoint(&tiny_config(), &ckpt, DType::F32, &Device::Cpu) {
        Err(Error::Checkpoint(e)) => e.to_string(),
        Err(e) => panic!("expected a checkpoint error, got {e}"),
        Ok(_) => panic!("a bad checkpoint loaded"),
    }
}

#[test]
fn bad_checkpoints_name_each_tensor() {
    let (weights, _) = tiny_tensors();
    let dev = Device::Cpu;

    let mut missing = weights.clone();
    missing.remove("aggregator.frame_blocks.1.attn.qkv.weight");
    missing.remove("aggregator.patch_embed.norm.bias");
    let msg = checkpoint_error(&missing);
    assert!(msg.contains("missing tensors (2)"), "{msg}");
    assert!(
        msg.contains("aggregator.frame_blocks.1.attn.qkv.weight [192, 64]"),
        "{msg}"
    );
    assert!(
        msg.contains("aggregator.patch_embed.norm.bias [64]"),
        "{msg}"
    );

    let mut wrong = weights.clone();
    wrong.insert(
        "aggregator.camera_token".into(),
        Tensor::zeros((1, 2, 1, 32), DType::F32, &dev).unwrap(),
    );
    let msg = checkpoint_error(&wrong);
    assert!(
        msg.contains("aggregator.camera_token: expected [1, 2, 1, 64], found [1, 2, 1, 32]"),
        "{msg}"
    );

    let mut extra = weights.clone();
    extra.insert(
        "aggregator.frame_blocks.3.norm1.weight".into(),
        Tensor::zeros(64, DType::F32, &dev).unwrap(),
    );
    extra.insert(
        "text_encoder.weight".into(),
        Tensor::zeros(2, DType::F32, &dev).unwrap(),
    );
    let msg = checkpoint_error(&extra);
    assert!(msg.contains("unexpected tensors (2)"), "{msg}");
    assert!(
        msg.contains("aggregator.frame_blocks.3.norm1.weight"),
        "{msg}"
    );
    assert!(msg.contains("text_encoder.weight"), "{msg}");

    let mut ints = weights.clone();
    ints.insert(
        "aggregator.camera_token".into(),
        Tensor::zeros((1, 2, 1, 64), DType::I64, &dev).unwrap(),
    );
    assert!(checkpoint_error(&ints).contains("aggregator.camera_token: I64"));
}

#[test]
fn broken_shard_index_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let (weights, _) = tiny_tensors();
    save(dir.path(), "model-1.safetensors", &weights);
    let mut map = serde_json::Map::new();
    for k in weights.keys() {
        map.insert(k.clone(), "model-1.safetensors".into());
    }
    map.insert("aggregator.extra".into(), "model-2.safetensors".into());
    map.insert("aggregator.ghost".into(), "model-1.safetensors".into());
    let index = serde_json::json!({"weight_map": map});
    std::fs::write(
        dir.path().join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    let ckpt = Checkpoint::open(dir.path()).unwrap();
    let err =
        Aggregator::from_checkpoint(&tiny_config(), &ckpt, DType::F32, &Device::Cpu).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("model-2.safetensors named in the index does not exist"),
        "{msg}"
    );
    assert!(
        msg.contains("index puts aggregator.ghost in model-1.safetensors"),
        "{msg}"
    );

    let empty = tempfile::tempdir().unwrap();
    let msg = Checkpoint::open(empty.path()).unwrap_err().to_string();
    assert!(
        msg.contains("neither model.safetensors.index.json nor model.safetensors"),
        "{msg}"
    );
}

#[test]
fn bad_images_get_clear_errors() {
    let (weights, _) = tiny_tensors();
    let vb = candle_nn::VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
    let model = Aggregator::new(&tiny_config(), vb.pp("aggregator")).unwrap();
    let err = |shape: &[usize]| -> String {
        let x = Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap();
        match model.forward(&x) {
            Err(e @ Error::Input(_)) => e.to_string(),
            Err(e) => panic!("expected an input error for {shape:?}, got {e}"),
            Ok(_) => panic!("{shape:?} was accepted"),
        }
    };
    assert!(err(&[1, 2, 4, 98, 98]).contains("3 (RGB) channels, got 4"));
    assert!(err(&[1, 2, 3, 100, 98]).contains("100x98 is not a multiple of the patch size 14"));
    let msg = err(&[1, 2, 3, 112, 112]);
    assert!(
        msg.contains("8x8 patch grid") && msg.contains("covers 7x7 (98x98 px)"),
        "{msg}"
    );
    assert!(err(&[2, 3, 98, 98]).contains("[B, S, 3, H, W]"));
    assert!(model
        .forward_layers(
            &Tensor::zeros((1, 1, 3, 98, 98), DType::F32, &Device::Cpu).unwrap(),
            &[3]
        )
        .is_err());
}

#[test]
fn intermediate_layers_on_request() {
    let (weights, io) = tiny_tensors();
    let vb = candle_nn::VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
    let model = Aggregator::new(&tiny_config(), vb.pp("aggregator")).unwrap();
    let out = model.forward_layers(&io["input.images"], &[0, 2]).unwrap();
    assert_eq!(out.layers.keys().copied().collect::<Vec<_>>(), vec![0, 2]);
    assert!(max_rel(&out.layers[&0], &io["output.output_list_0"]) < 1e-4);
    // The default pass keeps only the last layer.
    assert_eq!(model.forward(&io["input.images"]).unwrap().layers.len(), 1);
}

#[test]
fn invalid_configs_are_rejected() {
    let bad = |f: fn(&mut AggregatorConfig)| {
        let mut c = AggregatorConfig::default();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    };
    assert!(bad(|c| c.img_size = 520).contains("not a multiple of patch_size"));
    assert!(bad(|c| c.num_heads = 7).contains("not divisible by num_heads"));
    assert!(bad(|c| c.aa_order = vec!["frame".into()]).contains("aa_order"));
    assert!(bad(|c| c.patch_embed = "dinov2_vitg2_reg".into()).contains("not supported"));
    assert!(bad(|c| c.aa_block_size = 5).contains("multiple of aa_block_size"));
    // Official config fields parse; unknown ones are refused.
    let parsed: AggregatorConfig =
        serde_json::from_str(r#"{"img_size": 518, "patch_size": 14, "embed_dim": 1024}"#).unwrap();
    assert_eq!(parsed, AggregatorConfig::default());
    assert!(serde_json::from_str::<AggregatorConfig>(r#"{"embed_dims": 1024}"#).is_err());
}

#[test]
fn pretrained_folder_reads_the_vggt_config() {
    use strata_models::vggt::VggtConfig;
    let dir = tempfile::tempdir().unwrap();
    let (weights, _) = tiny_tensors();
    save(dir.path(), "model.safetensors", &weights);
    // VGGT's own config.json fields; the tiny weights do not fit VGGT-1B, and the error says so.
    std::fs::write(
        dir.path().join("config.json"),
        r#"{"img_size": 518, "patch_size": 14, "embed_dim": 1024, "enable_track": false}"#,
    )
    .unwrap();
    let err = Aggregator::from_pretrained(dir.path(), DType::F32, &Device::Cpu).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("missing tensors (1064)"), "{msg}");
    assert!(
        msg.contains("aggregator.frame_blocks.10.attn.k_norm.bias [64]"),
        "{msg}"
    );
    assert!(msg.contains("... and 1024 more"), "{msg}");
    assert!(msg.contains("wrong shape"), "{msg}");
    assert_eq!(
        VggtConfig::default().aggregator(),
        AggregatorConfig::default()
    );

    std::fs::write(dir.path().join("config.json"), r#"{"img_sz": 518}"#).unwrap();
    let msg = Aggregator::from_pretrained(dir.path(), DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("unknown field `img_sz`"), "{msg}");
}
