//! π0: full-size parameter manifest, checkpoint layouts, mask invariances and input errors.
//! Numerics against the official code are checked by the golden harness (`pi0_tiny`).

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, IndexOp, Tensor};
use strata_models::checkpoint::{num_params, Checkpoint};
use strata_models::pi0::{canonical_name, Pi0, Pi0Config, Pi0Inputs, LEGACY_RENAMES};
use strata_models::Error;

#[path = "../../../tests/support/compare.rs"]
mod compare;
use compare::{max_abs, max_rel};

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");

#[path = "../../../tests/support/tiny.rs"]
mod tiny;

fn tiny_config() -> Pi0Config {
    tiny::pi0_tiny_config()
}

struct Tiny {
    weights: HashMap<String, Tensor>,
    io: HashMap<String, Tensor>,
}

fn tiny() -> Tiny {
    let all =
        candle_core::safetensors::load(format!("{FIXTURES}/pi0_tiny.safetensors"), &Device::Cpu)
            .unwrap();
    let (weights, io) = all
        .into_iter()
        .partition(|(k, _)| !k.starts_with("input.") && !k.starts_with("output."));
    Tiny { weights, io }
}

impl Tiny {
    fn inputs(&self) -> Pi0Inputs {
        let images = &self.io["input.images"];
        let masks = &self.io["input.img_masks"];
        Pi0Inputs {
            images: (0..2).map(|i| images.get(i).unwrap()).collect(),
            image_masks: (0..2).map(|i| masks.get(i).unwrap()).collect(),
            lang_tokens: self.io["input.lang_tokens"].clone(),
            lang_masks: self.io["input.lang_masks"].clone(),
            state: self.io["input.state"].clone(),
        }
    }

    fn model(&self) -> Pi0 {
        let vb =
            candle_nn::VarBuilder::from_tensors(self.weights.clone(), DType::F32, &Device::Cpu);
        Pi0::new(&tiny_config(), vb).unwrap()
    }
}

#[test]
fn full_config_matches_official_manifest() {
    let text = std::fs::read_to_string(format!("{FIXTURES}/manifests/pi0_lerobot.json")).unwrap();
    let manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
    let want: BTreeMap<String, Vec<usize>> =
        serde_json::from_value(manifest["keys"].clone()).unwrap();
    let got = Pi0::param_spec(&Pi0Config::default()).unwrap();
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}\nextra {extra:?}"
    );
    assert_eq!(got, want);
    assert_eq!(got.len(), 778);
    assert_eq!(num_params(&got), 4_028_019_472);

    // The legacy lerobot layout (with `model.` prefix) maps back onto exactly the same names.
    for key in want.keys() {
        let mut legacy = key.clone();
        for (old, new) in LEGACY_RENAMES {
            if let Some(rest) = key.strip_prefix(new) {
                legacy = format!("{old}{rest}");
                break;
            }
        }
        assert_eq!(canonical_name(&format!("model.{legacy}")), *key, "{legacy}");
    }
}

fn save(dir: &std::path::Path, tensors: &HashMap<String, Tensor>) -> std::path::PathBuf {
    let p = dir.join("model.safetensors");
    candle_core::safetensors::save(tensors, &p).unwrap();
    p
}

#[test]
fn loads_current_legacy_tied_and_bf16_layouts() {
    let t = tiny();
    let inputs = t.inputs();
    let noise = &t.io["input.sample_noise"];
    let want = &t.io["output.sample_actions"];
    let check = |tensors: &HashMap<String, Tensor>, tol: f32| {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = Checkpoint::open(save(dir.path(), tensors)).unwrap();
        let model = Pi0::from_checkpoint(&tiny_config(), &ckpt, DType::F32, &Device::Cpu).unwrap();
        let got = model
            .sample_actions(&inputs, noise, Some(10))
            .unwrap()
            .actions;
        let err = max_rel(&got, want);
        assert!(err < tol, "rel err {err}");
    };
    check(&t.weights, 2e-4);

    // lerobot PI0Policy layout of transformers < 4.52, openpi time_mlp names, and no
    // embed_tokens: the tied lm_head serves.
    let mut legacy = HashMap::new();
    for (k, v) in &t.weights {
        if k.ends_with("language_model.embed_tokens.weight") {
            continue;
        }
        let mut name = k.clone();
        for (old, new) in LEGACY_RENAMES {
            if let Some(rest) = k.strip_prefix(new) {
                name = format!("{old}{rest}");
                break;
            }
        }
        let v = if k == "paligemma_with_expert.paligemma.lm_head.weight" {
            t.weights["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"]
                .clone()
        } else {
            v.clone()
        };
        legacy.insert(format!("model.{name}"), v);
    }
    assert!(legacy.contains_key("model.time_mlp_in.weight"));
    assert!(legacy.contains_key(
        "model.paligemma_with_expert.paligemma.language_model.model.layers.0.mlp.up_proj.weight"
    ));
    check(&legacy, 2e-4);

    let bf16 = t
        .weights
        .iter()
        .map(|(k, v)| (k.clone(), v.to_dtype(DType::BF16).unwrap()))
        .collect();
    check(&bf16, 5e-2);
}

#[test]
fn bad_checkpoints_name_each_tensor() {
    let t = tiny();
    let err = |tensors: &HashMap<String, Tensor>| -> String {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = Checkpoint::open(save(dir.path(), tensors)).unwrap();
        match Pi0::from_checkpoint(&tiny_config(), &ckpt, DType::F32, &Device::Cpu) {
            Err(e @ Error::Checkpoint(_)) => e.to_string(),
            Err(e) => panic!("expected a checkpoint error, got {e}"),
            Ok(_) => panic!("a bad checkpoint loaded"),
        }
    };
    let mut w = t.weights.clone();
    w.remove("action_out_proj.bias");
    w.insert(
        "state_proj.weight".into(),
        Tensor::zeros((32, 8), DType::F32, &Device::Cpu).unwrap(),
    );
    w.insert(
        "extra.weight".into(),
        Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap(),
    );
    let msg = err(&w);
    assert!(msg.contains("action_out_proj.bias [6]"), "{msg}");
    assert!(
        msg.contains("state_proj.weight: expected [32, 6], found [32, 8]"),
        "{msg}"
    );
    assert!(
        msg.contains("unexpected tensors (1)") && msg.contains("extra.weight"),
        "{msg}"
    );

    // Neither embed_tokens nor lm_head: embed_tokens is missing.
    let mut w = t.weights.clone();
    w.remove("paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight");
    w.remove("paligemma_with_expert.paligemma.lm_head.weight");
    assert!(err(&w).contains("embed_tokens.weight [300, 64]"));
}

#[test]
fn masked_camera_and_padded_tokens_do_not_matter() {
    let t = tiny();
    let model = t.model();
    let inputs = t.inputs();
    let (actions, noise, time) = (
        &t.io["input.actions"],
        &t.io["input.noise"],
        &t.io["input.time"],
    );
    let sample_noise = &t.io["input.sample_noise"];
    let loss = model
        .forward_train(&inputs, actions, noise, time)
        .unwrap()
        .loss;
    let sampled = model
        .sample_actions(&inputs, sample_noise, None)
        .unwrap()
        .actions;

    // Camera 1 is masked for batch element 1: replace its pixels.
    let mut changed = inputs.clone();
    let cam1 = &inputs.images[1];
    let noise_img = Tensor::rand(-1f32, 1f32, (1, 3, 42, 42), &Device::Cpu).unwrap();
    changed.images[1] = Tensor::cat(&[cam1.i(0..1).unwrap(), noise_img], 0).unwrap();
    // Element 1 has 3 valid tokens: change the padded ones.
    let toks = inputs.lang_tokens.to_vec2::<i64>().unwrap();
    let mut toks2 = toks.clone();
    toks2[1][3] = 17;
    toks2[1][4] = 250;
    changed.lang_tokens = Tensor::new(toks2, &Device::Cpu).unwrap();

    let loss2 = model
        .forward_train(&changed, actions, noise, time)
        .unwrap()
        .loss;
    let sampled2 = model
        .sample_actions(&changed, sample_noise, None)
        .unwrap()
        .actions;
    assert!(max_abs(&loss, &loss2) < 1e-6);
    assert!(max_abs(&sampled, &sampled2) < 1e-6);

    // A real (unmasked) change does move the output: the test can fail.
    let mut real = inputs.clone();
    real.images[0] = (&inputs.images[0] * 0.5).unwrap();
    let sampled3 = model
        .sample_actions(&real, sample_noise, None)
        .unwrap()
        .actions;
    assert!(max_abs(&sampled, &sampled3) > 1e-4);
}

#[test]
fn bad_inputs_get_clear_errors() {
    let t = tiny();
    let model = t.model();
    let noise = &t.io["input.sample_noise"];
    let err = |inp: &Pi0Inputs| -> String {
        match model.sample_actions(inp, noise, None) {
            Err(e @ Error::Input(_)) => e.to_string(),
            Err(e) => panic!("expected an input error, got {e}"),
            Ok(_) => panic!("bad input accepted"),
        }
    };
    let mut inp = t.inputs();
    inp.images[0] = Tensor::zeros((2, 3, 224, 224), DType::F32, &Device::Cpu).unwrap();
    assert!(err(&inp).contains("camera 0: image shape [2, 3, 224, 224], expected [2, 3, 42, 42]"));

    let mut inp = t.inputs();
    inp.images[1] = Tensor::zeros((2, 3, 42, 42), DType::U8, &Device::Cpu).unwrap();
    assert!(err(&inp).contains("camera 1: images must be float"));

    let mut inp = t.inputs();
    inp.state = Tensor::zeros((2, 9), DType::F32, &Device::Cpu).unwrap();
    assert!(err(&inp).contains("state has 9 dims, more than the model's maximum 6"));

    // A shorter state is zero-padded: same result as padding by hand.
    let mut short = t.inputs();
    short.state = t.io["input.state"].narrow(1, 0, 4).unwrap();
    let mut padded = t.inputs();
    let zeros = Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
    padded.state = Tensor::cat(&[&short.state, &zeros], 1).unwrap();
    let a = model
        .sample_actions(&short, noise, Some(2))
        .unwrap()
        .actions;
    let b = model
        .sample_actions(&padded, noise, Some(2))
        .unwrap()
        .actions;
    assert_eq!(max_abs(&a, &b), 0.0);

    let mut inp = t.inputs();
    inp.image_masks.pop();
    assert!(err(&inp).contains("one mask per camera"));
}

#[test]
fn configs_beside_the_weights() {
    // openpi PyTorch conversion.
    let openpi = r#"{"action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m", "precision": "bfloat16"}"#;
    assert_eq!(
        Pi0Config::from_config_json(openpi).unwrap(),
        Pi0Config::default()
    );
    let short = r#"{"action_dim": 16, "action_horizon": 10, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m"}"#;
    let c = Pi0Config::from_config_json(short).unwrap();
    assert_eq!(
        (c.chunk_size, c.max_state_dim, c.max_action_dim),
        (10, 16, 16)
    );

    // lerobot PI0Config, with fields strata does not need.
    let lerobot = r#"{"type": "pi0", "n_obs_steps": 1, "chunk_size": 50, "n_action_steps": 50,
        "max_state_dim": 32, "max_action_dim": 32, "num_inference_steps": 10,
        "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "dtype": "bfloat16",
        "image_resolution": [224, 224], "tokenizer_max_length": 48, "min_period": 0.004, "max_period": 4.0,
        "input_features": {}, "optimizer_lr": 2.5e-05}"#;
    assert_eq!(
        Pi0Config::from_config_json(lerobot).unwrap(),
        Pi0Config::default()
    );

    let err = |t: &str| Pi0Config::from_config_json(t).unwrap_err().to_string();
    assert!(err(r#"{"type": "pi05", "chunk_size": 50}"#).contains("π0.5"));
    assert!(
        err(r#"{"action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_7b"}"#)
            .contains("gemma_7b")
    );
    assert!(err(r#"{"foo": 1}"#).contains("neither an openpi"));
    assert!(err(r#"{"type": "pi0", "image_resolution": [224, 256]}"#).contains("square"));
    assert!(err("not json").contains("config.json"));
}

#[test]
fn pretrained_folder_needs_its_config() {
    let dir = tempfile::tempdir().unwrap();
    save(dir.path(), &tiny().weights);
    let msg = Pi0::from_pretrained(dir.path(), DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("config.json"), "{msg}");
    // A full-size config against tiny weights: missing layers and mis-shaped tensors.
    std::fs::write(dir.path().join("config.json"), r#"{"type": "pi0"}"#).unwrap();
    let msg = Pi0::from_pretrained(dir.path(), DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("missing tensors (688)") && msg.contains("wrong shape (88)"),
        "{msg}"
    );
    assert!(
        msg.contains("action_in_proj.weight: expected [1024, 32], found [32, 6]"),
        "{msg}"
    );
}

#[test]
fn flow_matching_samplers() {
    use strata_models::pi0::FlowMatchingSampler;
    let mut s = FlowMatchingSampler::new(7);
    let t: Vec<f32> = s.time(20_000, &Device::Cpu).unwrap().to_vec1().unwrap();
    assert!(t.iter().all(|&x| (0.001..=1.0).contains(&x)));
    // Beta(1.5, 1): mean 0.6, P(X < 0.5) = 0.5^1.5; after ·0.999 + 0.001.
    let mean = t.iter().map(|&x| x as f64).sum::<f64>() / t.len() as f64;
    assert!((mean - (0.6 * 0.999 + 0.001)).abs() < 0.01, "mean {mean}");
    let below = t.iter().filter(|&&x| x < 0.5 * 0.999 + 0.001).count() as f64 / t.len() as f64;
    assert!(
        (below - 0.5f64.powf(1.5)).abs() < 0.01,
        "P(t < mid) = {below}"
    );

    let n: Vec<f32> = s
        .noise(&[4, 50, 100], &Device::Cpu)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let m = n.iter().map(|&x| x as f64).sum::<f64>() / n.len() as f64;
    let var = n.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n.len() as f64;
    assert!(
        m.abs() < 0.02 && (var - 1.0).abs() < 0.03,
        "mean {m} var {var}"
    );

    // Same seed, same draws.
    let a = FlowMatchingSampler::new(3)
        .time(4, &Device::Cpu)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let b = FlowMatchingSampler::new(3)
        .time(4, &Device::Cpu)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(a, b);
}
