//! OpenVLA-OFT: the full-size parameter manifest, the HF config, the image processor, batching
//! with padding, and input errors. Numerics against the official code are checked by the golden
//! harness (`oft_tiny`).

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor};
use strata_models::checkpoint::num_params;
use strata_models::oft::{pixel_values, tokens, Oft, OftConfig, OpenVlaConfig};

#[path = "../../../tests/support/compare.rs"]
mod compare;
use compare::max_abs;

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");

fn manifest() -> serde_json::Value {
    let text =
        std::fs::read_to_string(format!("{FIXTURES}/manifests/openvla_oft_7b.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn full_config_matches_official_manifest() {
    let m = manifest();
    let want: BTreeMap<String, Vec<usize>> = serde_json::from_value(m["keys"].clone()).unwrap();
    let cfg = OftConfig::openvla_7b_libero();
    let got = Oft::param_spec(&cfg).unwrap();
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}\nextra {extra:?}"
    );
    assert_eq!(got, want);
    assert_eq!(got.len(), 1002);
    assert_eq!(num_params(&got), 7_709_173_191);
    // What cannot change the outputs is exactly what the manifest says.
    assert_eq!(
        num_params(&Oft::unused_params(&cfg).unwrap()) as u64,
        m["numel_not_affecting_oft_l1_outputs"].as_u64().unwrap()
    );
    let heads: usize = got
        .iter()
        .filter(|(k, _)| k.starts_with("action_head."))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(heads, 151_117_831);
}

/// A `config.json` with the fields `convert_openvla_weights_to_hf.py` writes (values from the
/// manifest's `config`; `text_config` lists only what differs from `LlamaConfig`'s defaults,
/// as transformers serializes it) gives the released model's config.
#[test]
fn released_config_json_gives_the_libero_model() {
    let text = r#"{
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig"},
        "model_type": "openvla",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": true,
        "image_resize_strategy": "resize-naive",
        "text_config": {"model_type": "llama", "vocab_size": 32064, "pad_token_id": 32000,
                        "torch_dtype": "bfloat16"},
        "llm_max_length": 2048,
        "pad_token_id": 32000,
        "pad_to_multiple_of": 64,
        "output_projector_states": false,
        "n_action_bins": 256,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [null, null],
        "image_sizes": [224, 224],
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1"
    }"#;
    let cfg = OpenVlaConfig::from_json(text)
        .unwrap()
        .oft_config()
        .unwrap();
    assert_eq!(cfg, OftConfig::openvla_7b_libero());
    let m = manifest();
    assert_eq!(
        cfg.vision_dim(),
        m["config"]["vision_embed_dim"].as_u64().unwrap() as usize
    );
    assert_eq!(cfg.patches_per_image(), 256);

    for (field, value, needle) in [
        ("vision_backbone_id", r#""siglip-vit-so400m""#, "dinosiglip"),
        ("arch_specifier", r#""linear""#, "fused-gelu-mlp"),
        ("llm_backbone_id", r#""mistral-v0.1-7b-pure""#, "llama2"),
        (
            "timm_override_act_layers",
            r#"["quick_gelu", null]"#,
            "quick_gelu",
        ),
        (
            "timm_model_ids",
            r#"["vit_base_patch16_224", "vit_so400m_patch14_siglip_224"]"#,
            "vit_base_patch16_224",
        ),
    ] {
        let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
        v[field] = serde_json::from_str(value).unwrap();
        let err = OpenVlaConfig::from_json(&v.to_string())
            .unwrap()
            .oft_config()
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(field) || err.contains("timm model id"),
            "{field}: {err}"
        );
        assert!(err.contains(needle), "{field}: {err}");
    }
}

struct Tiny {
    weights: HashMap<String, Tensor>,
    io: HashMap<String, Tensor>,
}

fn tiny() -> Tiny {
    let (weights, io) = oft_folder::fixture();
    Tiny { weights, io }
}

/// The tiny fixture's config (`OftConfig::tiny`), checked against what the golden runner reads
/// from the fixture json.
fn tiny_config() -> OftConfig {
    OftConfig::tiny()
}

impl Tiny {
    fn model(&self) -> Oft {
        let vb =
            candle_nn::VarBuilder::from_tensors(self.weights.clone(), DType::F32, &Device::Cpu);
        Oft::new(&tiny_config(), vb).unwrap()
    }

    fn prompt(&self) -> Vec<u32> {
        let ids = self.io["input.predict_input_ids"].to_vec2::<i64>().unwrap();
        let n = self.io["input.predict_prompt_len"]
            .to_vec1::<i64>()
            .unwrap()[0] as usize;
        ids[0][..n].iter().map(|&t| t as u32).collect()
    }
}

#[test]
fn image_processor_gives_the_official_pixel_values() {
    let t = tiny();
    let got = pixel_values(&t.io["input.images"]).unwrap();
    let err = max_abs(&got, &t.io["input.pixel_values"]);
    assert!(err < 1e-6, "max abs {err}");
}

/// Two prompts of different lengths in one right-padded batch give, row by row, what each gives
/// alone: pad keys are masked, positions do not depend on padding, and each row's action slots
/// are found after its own prompt.
#[test]
fn padded_batch_rows_equal_single_prompts() {
    let t = tiny();
    let model = t.model();
    let px = &t.io["input.pixel_values"];
    let proprio = &t.io["input.proprio"];
    let long = t.prompt();
    let mut short = long.clone();
    short.remove(3);
    short.remove(3);
    let single = |p: &Vec<u32>| {
        model
            .predict_action(std::slice::from_ref(p), px, Some(proprio), None)
            .unwrap()
            .normalized_actions
    };
    let (a, b) = (single(&long), single(&short));
    assert!(max_abs(&a, &b) > 1e-3, "the prompts must differ in effect");
    let px2 = Tensor::cat(&[px, px], 0).unwrap();
    let pr2 = Tensor::cat(&[proprio, proprio], 0).unwrap();
    let both = model
        .predict_action(&[short.clone(), long.clone()], &px2, Some(&pr2), None)
        .unwrap()
        .normalized_actions;
    assert!(max_abs(&both.get(0).unwrap(), &b.get(0).unwrap()) < 1e-5);
    assert!(max_abs(&both.get(1).unwrap(), &a.get(0).unwrap()) < 1e-5);
    // The 29871 token is appended when the prompt lacks it, and not twice.
    let mut with_empty = long.clone();
    with_empty.push(tokens::EMPTY);
    assert_eq!(
        single(&with_empty).to_vec3::<f32>().unwrap(),
        a.to_vec3::<f32>().unwrap()
    );
}

#[test]
fn bad_inputs_get_named_errors() {
    let t = tiny();
    let model = t.model();
    let px = &t.io["input.pixel_values"];
    let proprio = &t.io["input.proprio"];
    let p = t.prompt();
    let err = |r: strata_models::Result<strata_models::oft::OftForward>| r.unwrap_err().to_string();
    let one_image = px.narrow(1, 0, 6).unwrap();
    assert!(
        err(model.predict_action(std::slice::from_ref(&p), &one_image, Some(proprio), None))
            .contains("12")
    );
    assert!(
        err(model.predict_action(std::slice::from_ref(&p), px, None, None)).contains("proprio")
    );
    let bad = proprio.narrow(1, 0, 7).unwrap();
    assert!(
        err(model.predict_action(std::slice::from_ref(&p), px, Some(&bad), None))
            .contains("proprio")
    );
    assert!(
        err(model.predict_action(&[vec![1, 40_000]], px, Some(proprio), None)).contains("40000")
    );
    assert!(err(model.predict_action(&[vec![]], px, Some(proprio), None)).contains("empty"));
    // Training labels that mark too few action slots.
    let inputs = strata_models::oft::OftInputs {
        pixel_values: px.clone(),
        input_ids: t.io["input.input_ids"].clone(),
        attention_mask: t.io["input.attention_mask"].clone(),
        proprio: Some(proprio.clone()),
    };
    let mut labels = t.io["input.labels"].to_vec2::<i64>().unwrap();
    let first = labels[0].iter().position(|&l| l > 31_743).unwrap();
    labels[0][first] = -100;
    let labels = Tensor::new(labels, &Device::Cpu).unwrap();
    let e = err(model.forward(&inputs, &labels, None));
    assert!(e.contains("55 action slots") && e.contains("56"), "{e}");
}

#[path = "../../../tests/support/oft_folder.rs"]
mod oft_folder;

fn released_folder(t: &Tiny) -> tempfile::TempDir {
    oft_folder::released_folder(&t.weights)
}

#[test]
fn loads_the_released_folder_layout() {
    let t = tiny();
    let dir = released_folder(&t);
    let (model, stats) = Oft::from_pretrained(dir.path(), None, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(stats.unnorm_key, "tiny_libero_synthetic");
    // The same model with the action head rounded to bfloat16, as the .pt stores it.
    let mut rounded = t.weights.clone();
    for (k, v) in rounded.iter_mut() {
        if k.starts_with("action_head.") {
            *v = v
                .to_dtype(DType::BF16)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
        }
    }
    let vb = candle_nn::VarBuilder::from_tensors(rounded, DType::F32, &Device::Cpu);
    let want_model = Oft::new(&tiny_config(), vb).unwrap();
    let px = &t.io["input.pixel_values"];
    let proprio = &t.io["input.proprio"];
    let run = |m: &Oft| {
        m.predict_action(&[t.prompt()], px, Some(proprio), None)
            .unwrap()
            .normalized_actions
    };
    let (got, want) = (run(&model), run(&want_model));
    assert_eq!(
        got.to_vec3::<f32>().unwrap(),
        want.to_vec3::<f32>().unwrap()
    );
    // bfloat16 head weights move the actions, but only a little.
    let err = max_abs(&got, &t.io["output.predict_normalized_actions"]);
    assert!(err > 0.0 && err < 0.05, "max abs {err}");
}

#[test]
fn folder_problems_get_named_errors() {
    let t = tiny();
    let open = |dir: &std::path::Path, key: Option<&str>| {
        Oft::from_pretrained(dir, key, DType::F32, &Device::Cpu)
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    // No action head anywhere.
    let dir = released_folder(&t);
    std::fs::remove_file(dir.path().join("action_head--150000_checkpoint.pt")).unwrap();
    let e = open(dir.path(), None);
    assert!(e.contains("action_head--<step>_checkpoint.pt"), "{e}");
    // Two steps of the same head.
    let dir = released_folder(&t);
    std::fs::copy(
        dir.path().join("action_head--150000_checkpoint.pt"),
        dir.path().join("action_head--50000_checkpoint.pt"),
    )
    .unwrap();
    let e = open(dir.path(), None);
    assert!(e.contains("several") && e.contains("--50000"), "{e}");
    // A head file that is not a torch.save archive.
    let dir = released_folder(&t);
    std::fs::write(
        dir.path().join("proprio_projector--150000_checkpoint.pt"),
        b"not a zip",
    )
    .unwrap();
    let e = open(dir.path(), None);
    assert!(e.contains("proprio_projector--150000_checkpoint.pt"), "{e}");
    // A VLA tensor missing, another mis-shaped: both named.
    let dir = released_folder(&t);
    let mut vla =
        candle_core::safetensors::load(dir.path().join("model.safetensors"), &Device::Cpu).unwrap();
    vla.remove("projector.fc3.bias");
    vla.insert(
        "language_model.model.norm.weight".into(),
        Tensor::zeros(63, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&vla, dir.path().join("model.safetensors")).unwrap();
    let e = open(dir.path(), None);
    assert!(
        e.contains("projector.fc3.bias") && e.contains("language_model.model.norm.weight"),
        "{e}"
    );
    // Statistics: several datasets and no key, or a key that is not there.
    let dir = released_folder(&t);
    let path = dir.path().join("dataset_statistics.json");
    let mut stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    stats["libero_10_no_noops"] = stats["tiny_libero_synthetic"].clone();
    std::fs::write(&path, stats.to_string()).unwrap();
    let e = open(dir.path(), None);
    assert!(
        e.contains("unnorm_key") && e.contains("libero_10_no_noops"),
        "{e}"
    );
    let e = open(dir.path(), Some("libero_spatial_no_noops"));
    assert!(
        e.contains("libero_spatial_no_noops") && e.contains("tiny_libero_synthetic"),
        "{e}"
    );
    assert!(Oft::from_pretrained(
        dir.path(),
        Some("libero_10_no_noops"),
        DType::F32,
        &Device::Cpu
    )
    .is_ok());
    // No statistics at all, no config.
    std::fs::remove_file(&path).unwrap();
    assert!(open(dir.path(), None).contains("dataset_statistics.json"));
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    assert!(open(dir.path(), None).contains("config.json"));
}

/// The fixture's training ids and labels are finetune.py's layout of its prompt and actions.
#[test]
fn training_tokens_are_finetunes_layout() {
    let t = tiny();
    let ids = t.io["input.input_ids"].to_vec2::<i64>().unwrap()[0].clone();
    let labels = t.io["input.labels"].to_vec2::<i64>().unwrap()[0].clone();
    let actions = t.io["input.actions"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let prompt = t.prompt();
    let (got_ids, got_labels) = strata_models::oft::training_tokens(&prompt, &actions);
    let n = got_ids.len();
    let want_ids: Vec<u32> = ids[..n].iter().map(|&i| i as u32).collect();
    assert_eq!(got_ids, want_ids);
    assert_eq!(got_labels, labels[..n].to_vec());
    // The rest is padding.
    assert!(ids[n..].iter().all(|&i| i == 32_000));
}
