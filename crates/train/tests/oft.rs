//! Training StrataVLA on OpenVLA-OFT with its L1 objective: Stage I leaves the base
//! bit-identical, every trainable tensor gets a gradient, autograd agrees with finite
//! differences, and the loss falls.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use strata_models::oft::{Oft, OftConfig, OftInputs};
use strata_train::config::StageConfig;
use strata_train::forward::Gate;
use strata_train::oft::{loss, paper_stages, update, OftBatch, OftParamStore, OftStageModel};
use strata_train::optim::{AdamW, AdamWConfig};
use strata_train::params::{Group, Stage};
use strata_vla::config::build_modules;
use strata_vla::random::init_strata_tensors;
use strata_vla::StrataConfig;

#[path = "../../../tests/support/oft_folder.rs"]
mod oft_folder;
use oft_folder::fixture;

/// The memory width of the tiny VGGT (`2 · embed_dim`), so a saved folder can be served.
fn geometry_dim() -> usize {
    2 * strata_models::vggt::AggregatorConfig::tiny().embed_dim
}

fn strata_cfg() -> StrataConfig {
    let d = OftConfig::tiny().text_config.hidden_size;
    let mut c = StrataConfig::openvla_oft(d, 2, geometry_dim());
    c.layers = vec![0, 1];
    c.adapter.interaction_dim = 16;
    c.adapter.num_heads = 2;
    c.router.router_hidden = 8;
    c
}

/// The fixture's OFT tensors that OFT reads, plus adapters and router (`zero_up`: the paper's
/// init).
fn tensors(weights: &HashMap<String, Tensor>, zero_up: bool) -> HashMap<String, Tensor> {
    let used = Oft::used_params(&OftConfig::tiny()).unwrap();
    let mut t: HashMap<String, Tensor> = weights
        .iter()
        .filter(|(k, _)| used.contains_key(*k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    t.extend(init_strata_tensors(&strata_cfg(), 3, zero_up).unwrap());
    t
}

fn batch(io: &HashMap<String, Tensor>, dtype: DType) -> OftBatch {
    let f = |k: &str| io[k].to_dtype(dtype).unwrap();
    let memory = Tensor::randn(0f32, 1.0, (1, 12, geometry_dim()), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap();
    OftBatch {
        inputs: OftInputs {
            pixel_values: f("input.pixel_values"),
            input_ids: io["input.input_ids"].clone(),
            attention_mask: io["input.attention_mask"].clone(),
            proprio: Some(f("input.proprio")),
        },
        labels: io["input.labels"].clone(),
        actions: f("input.actions"),
        memory,
        quality: Tensor::new(&[0.8f32], &Device::Cpu).unwrap(),
        gate_label: Tensor::new(&[1f32], &Device::Cpu).unwrap(),
        gate_labelled: Tensor::new(&[1f32], &Device::Cpu).unwrap(),
    }
}

fn lrs(sc: &StageConfig) -> BTreeMap<Group, f64> {
    sc.lr.scaled(1.0)
}

#[test]
fn paper_row_is_the_oft_row() {
    let (one, two) = paper_stages();
    assert_eq!((one.steps, one.warmup), (8_000, 500));
    assert_eq!((one.lr.adapter, one.lr.router), (1.0e-4, 3.0e-4));
    assert_eq!((one.lr.backbone, one.lr.action_expert), (0.0, 0.0));
    assert_eq!((two.steps, two.warmup), (72_000, 1_000));
    assert_eq!(
        (
            two.lr.backbone,
            two.lr.action_expert,
            two.lr.adapter,
            two.lr.router
        ),
        (1.0e-5, 3.0e-5, 5.0e-5, 1.0e-4)
    );
    assert_eq!(
        Group::of("vision_backbone.featurizer.pos_embed"),
        Group::Backbone
    );
    assert_eq!(
        Group::of("language_model.model.norm.weight"),
        Group::Backbone
    );
    assert_eq!(Group::of("projector.fc1.weight"), Group::Backbone);
    assert_eq!(
        Group::of("action_head.model.fc1.weight"),
        Group::ActionExpert
    );
    assert_eq!(
        Group::of("proprio_projector.fc1.weight"),
        Group::ActionExpert
    );
}

/// The fixture's tiny OFT with its adapters and router (`zero_up`: the paper's zero
/// up-projections).
fn fixture_store(w: &HashMap<String, Tensor>, zero_up: bool) -> OftParamStore {
    OftParamStore::new(
        tensors(w, zero_up),
        OftConfig::tiny(),
        strata_cfg(),
        &Device::Cpu,
    )
    .unwrap()
}

/// AdamW over Stage II's tensors, every group at 1e-3.
fn stage_two_optimizer(store: &OftParamStore) -> (AdamW, BTreeMap<Group, f64>) {
    let opt = AdamW::new(store.trainable(Stage::Two), AdamWConfig::default()).unwrap();
    (opt, Group::ALL.iter().map(|&g| (g, 1e-3)).collect())
}

#[test]
fn stage_one_trains_adapters_and_router_only() {
    let (w, io) = fixture();
    let store = fixture_store(&w, true);
    let before: HashMap<String, Vec<f32>> = store
        .vars()
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            )
        })
        .collect();
    let trainable = store.trainable(Stage::One);
    assert!(trainable
        .iter()
        .all(|(k, _)| matches!(Group::of(k), Group::Adapter | Group::Router)));
    // Every Stage I tensor gets a gradient (zero W_up gives the others zeros, but a gradient).
    let model = store.model(Stage::One).unwrap();
    let b = batch(&io, DType::F32);
    let out = loss(&model, &b, Gate::Forced(1.0), 0.05, None).unwrap();
    let grads = out.total.backward().unwrap();
    for (k, v) in &trainable {
        assert!(grads.get(v.as_tensor()).is_some(), "no gradient for {k}");
    }
    let mut opt = AdamW::new(trainable, AdamWConfig::default()).unwrap();
    let (one, _) = paper_stages();
    update(
        &store,
        &mut opt,
        Stage::One,
        &b,
        Gate::Forced(1.0),
        0.05,
        &lrs(&one),
    )
    .unwrap();
    let mut changed = 0;
    for (k, v) in store.vars() {
        let now: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let moved = now != before[k];
        match Group::of(k) {
            Group::Adapter | Group::Router => changed += usize::from(moved),
            _ => assert!(!moved, "{k} changed in Stage I"),
        }
    }
    assert!(changed > 0);
}

/// Stage II with non-zero up-projections: every trainable tensor of OFT, the adapters and the
/// router gets a non-zero gradient (the L1 head loss reaches all of them; the unused checkpoint
/// tensors are not in the store). The adapter after the last Llama layer is not trainable (no
/// action row reads what it changes) and indeed gets zeros; of the two visual router heads
/// only the larger (`s_vis = max(p_occ, p_crowd)`) gets a gradient on one sample.
#[test]
fn stage_two_every_parameter_gets_a_gradient() {
    let (w, io) = fixture();
    let store = fixture_store(&w, false);
    let model = store.model(Stage::Two).unwrap();
    let out = loss(&model, &batch(&io, DType::F32), Gate::Router, 0.05, None).unwrap();
    let grads = out.total.backward().unwrap();
    let mut zero = Vec::new();
    let trainable = store.trainable(Stage::Two);
    for (k, v) in store.vars() {
        if !trainable.iter().any(|(n, _)| n == k) {
            assert!(k.starts_with("geometry_adapters.1."), "{k} is not trained");
            let g = grads.get(v.as_tensor()).unwrap();
            assert_eq!(
                g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap(),
                0.0
            );
        }
    }
    for (k, v) in trainable.clone() {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {k}"));
        let n = g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(n.is_finite(), "{k}");
        if n == 0.0 {
            zero.push(k);
        }
    }
    let heads = |z: &[String], head: &str| z.iter().filter(|k| k.contains(head)).count();
    let (occ, crowd) = (heads(&zero, ".occ_out."), heads(&zero, ".crowd_out."));
    assert!(occ + crowd == 2 && (occ == 0 || crowd == 0), "{zero:?}");
    assert_eq!(zero.len(), 2, "all-zero gradients: {zero:?}");
}

/// Autograd against central differences in f64 on scalars from every part of the model.
#[test]
fn gradients_match_finite_differences() {
    let (w, io) = fixture();
    let vars: BTreeMap<String, Var> = tensors(&w, false)
        .into_iter()
        .map(|(k, t)| {
            (
                k,
                Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap(),
            )
        })
        .collect();
    let b = batch(&io, DType::F64);
    let build = |vars: &BTreeMap<String, Var>| -> OftStageModel {
        let t: HashMap<String, Tensor> = vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let vb = VarBuilder::from_tensors(t, DType::F64, &Device::Cpu);
        let oft = Oft::new(&OftConfig::tiny(), vb.clone()).unwrap();
        let (adapters, router) = build_modules(&strata_cfg(), vb).unwrap();
        OftStageModel {
            oft,
            adapters,
            router,
        }
    };
    let total = |vars: &BTreeMap<String, Var>| {
        let m = build(vars);
        loss(&m, &b, Gate::Router, 0.05, None).unwrap().total
    };
    let grads = total(&vars).backward().unwrap();
    let probes = [
        ("action_head.model.fc2.bias", 0),
        ("action_head.model.fc1.weight", 1),
        ("proprio_projector.fc1.weight", 5),
        ("language_model.model.layers.1.self_attn.q_proj.weight", 70),
        ("language_model.model.layers.0.mlp.down_proj.weight", 9),
        ("language_model.model.norm.weight", 3),
        ("projector.fc1.weight", 17),
        ("vision_backbone.featurizer.blocks.0.attn.qkv.weight", 33),
        ("vision_backbone.featurizer.reg_token", 2),
        ("vision_backbone.fused_featurizer.blocks.1.mlp.fc1.bias", 4),
        ("geometry_adapters.0.up_proj.weight", 11),
        ("geometry_adapters.1.q_proj.weight", 7),
        ("geometry_router.w_text", 0),
        ("geometry_router.text_proj.weight", 6),
    ];
    let eps = 1e-5;
    for (name, i) in probes {
        let var = vars.get(name).unwrap_or_else(|| panic!("no {name}"));
        let g = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap();
        let analytic: f64 = g.get(i).unwrap().to_scalar().unwrap();
        let orig = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let at = |delta: f64| {
            let mut v = orig.clone();
            v[i] += delta;
            var.set(&Tensor::from_vec(v, var.as_tensor().shape(), &Device::Cpu).unwrap())
                .unwrap();
            total(&vars).to_scalar::<f64>().unwrap()
        };
        let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
        at(0.0);
        let scale = analytic.abs().max(numeric.abs()).max(1e-6);
        assert!(
            (analytic - numeric).abs() / scale < 1e-3,
            "{name}[{i}]: autograd {analytic:e}, finite differences {numeric:e}"
        );
    }
}

#[test]
fn stage_two_lowers_the_l1_loss() {
    let (w, io) = fixture();
    let store = fixture_store(&w, true);
    let b = batch(&io, DType::F32);
    let (mut opt, lr) = stage_two_optimizer(&store);
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..30 {
        let (out, _) = update(&store, &mut opt, Stage::Two, &b, Gate::Router, 0.05, &lr).unwrap();
        last = out.action.to_scalar::<f32>().unwrap();
        first.get_or_insert(last);
    }
    let first = first.unwrap();
    println!("L1: {first:.4} -> {last:.4} in 30 updates");
    assert!(last < 0.5 * first, "L1 {first} -> {last}");
}

/// A trained tiny StrataVLA-on-OFT saved as a folder loads by name (the weights exactly the
/// store's) and is served: the reply's actions are what training changed.
#[test]
fn a_trained_model_is_saved_and_served() {
    use strata_serve::msgpack::{NdArray, Value};
    use strata_serve::server::{CheckpointOptions, EpisodeKey, RobotProfile, Runner};
    let (w, io) = fixture();
    let store = fixture_store(&w, true);
    let b = batch(&io, DType::F32);
    let (mut opt, lr) = stage_two_optimizer(&store);
    // The folder: released-layout statistics and config, strata's weights file, a tokenizer
    // and a tiny VGGT for the expert.
    let dir = oft_folder::released_folder(&w);
    for f in [
        "action_head--150000_checkpoint.pt",
        "proprio_projector--150000_checkpoint.pt",
    ] {
        std::fs::remove_file(dir.path().join(f)).unwrap();
    }
    let tok = strata_vla::random::word_level_tokenizer_json("pick up the bowl", 32_064).unwrap();
    std::fs::write(dir.path().join("tokenizer.json"), tok).unwrap();
    let vggt_cfg = strata_models::vggt::AggregatorConfig::tiny();
    let spec = strata_models::vggt::Aggregator::param_spec(&vggt_cfg).unwrap();
    let vggt: HashMap<String, Tensor> =
        strata_models::checkpoint::random_tensors(&spec, 0.02, 1, DType::F32, &Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(k, v)| (format!("aggregator.{k}"), v))
            .collect();
    std::fs::create_dir(dir.path().join("vggt")).unwrap();
    candle_core::safetensors::save(&vggt, dir.path().join("vggt/model.safetensors")).unwrap();
    std::fs::write(
        dir.path()
            .join("vggt")
            .join(strata_models::vggt::AGGREGATOR_CONFIG_FILE),
        serde_json::to_string(&vggt_cfg).unwrap(),
    )
    .unwrap();
    std::fs::write(
        dir.path().join(strata_vla::config::STRATA_CONFIG_FILE),
        serde_json::to_string(store.strata_config()).unwrap(),
    )
    .unwrap();
    let weights = dir.path().join("model.safetensors");
    let obs = Value::Map(vec![
        (
            "observation/image".into(),
            Value::NdArray(NdArray::from_u8(&[42, 42, 3], &vec![90; 42 * 42 * 3]).unwrap()),
        ),
        (
            "observation/wrist_image".into(),
            Value::NdArray(NdArray::from_u8(&[42, 42, 3], &vec![160; 42 * 42 * 3]).unwrap()),
        ),
        (
            "observation/state".into(),
            Value::NdArray(NdArray::from_f32(&[8], &[0.1; 8]).unwrap()),
        ),
        ("prompt".into(), Value::String("pick up the bowl".into())),
    ]);
    let served = |label: &str| -> Vec<f32> {
        store.save_weights(&weights, true).unwrap();
        let mut r = Runner::open(
            dir.path(),
            RobotProfile::libero(),
            &CheckpointOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{label}: {e:#}"));
        assert_eq!(
            r.metadata().get("policy").and_then(Value::as_str),
            Some("strata-oft")
        );
        let mut episode = r.new_episode(EpisodeKey::Unnamed(0));
        let reply = r.infer(&mut episode, &obs).unwrap();
        assert!(reply.get("strata").is_some(), "StrataVLA telemetry");
        reply
            .get("actions")
            .and_then(Value::as_ndarray)
            .unwrap()
            .to_f32_vec()
    };
    let before = served("untrained");
    for _ in 0..10 {
        update(&store, &mut opt, Stage::Two, &b, Gate::Router, 0.05, &lr).unwrap();
    }
    let after = served("trained");
    assert_ne!(before, after, "the served actions are the trained model's");
    // The saved weights are the store's: the loaded model predicts what the store's does, up to
    // the training ops' float reassociation (the store's variables are tracked, so its forward
    // takes the differentiable kernels).
    let (loaded, _) = Oft::from_pretrained_sharing(
        dir.path(),
        None,
        DType::F32,
        &Device::Cpu,
        &["geometry_adapters.", "geometry_router."],
    )
    .unwrap();
    let model = store.model(Stage::Two).unwrap();
    let prompt = {
        let ids = io["input.predict_input_ids"].to_vec2::<i64>().unwrap();
        let n = io["input.predict_prompt_len"].to_vec1::<i64>().unwrap()[0] as usize;
        ids[0][..n].iter().map(|&t| t as u32).collect::<Vec<_>>()
    };
    let run = |m: &Oft| {
        m.predict_action(
            std::slice::from_ref(&prompt),
            &b.inputs.pixel_values,
            b.inputs.proprio.as_ref(),
            None,
        )
        .unwrap()
        .normalized_actions
        .to_vec3::<f32>()
        .unwrap()
    };
    let (a, b) = (run(&loaded), run(&model.oft));
    let diff = a
        .iter()
        .flatten()
        .flatten()
        .zip(b.iter().flatten().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(diff < 1e-5, "max abs difference {diff}");
}

const AV1_FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../tests/fixtures/lerobot_av1_v3"
);

/// OFT tiny with the AV1 fixture's 2-D actions and state.
fn av1_oft_config() -> OftConfig {
    let mut cfg = OftConfig::tiny();
    cfg.action.action_dim = 2;
    cfg.action.proprio_dim = 2;
    cfg
}

/// A random-weight tiny OFT for the AV1 fixture, with fresh adapters and router.
fn av1_store(seed: u64) -> OftParamStore {
    let cfg = av1_oft_config();
    let mut t = strata_models::checkpoint::random_tensors(
        &Oft::used_params(&cfg).unwrap(),
        0.05,
        seed,
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    t.extend(init_strata_tensors(&strata_cfg(), 3, true).unwrap());
    OftParamStore::new(t, cfg, strata_cfg(), &Device::Cpu).unwrap()
}

/// The AV1 fixture as OFT batches (both cameras, the signed gripper), no geometry expert.
fn av1_data<'a>(
    store: &OftParamStore,
    data_cfg: &strata_train::data::DataConfig,
    tokenizer: &std::path::Path,
    expert: &'a strata_train::data::NoGeometry,
) -> strata_train::oft_data::OftData<'a> {
    use strata_train::oft_data::{GripperConvention, OftData};
    OftData::new(
        std::path::Path::new(AV1_FIXTURE),
        data_cfg,
        store.oft_config(),
        store.strata_config(),
        tokenizer,
        expert,
        strata_train::labels::WeakLabeler::new(None),
        GripperConvention::Signed,
    )
    .unwrap()
}

fn write_tokenizer(dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("tokenizer.json");
    let tok = strata_vla::random::word_level_tokenizer_json("pick up the block", 32_064).unwrap();
    std::fs::write(&path, tok).unwrap();
    path
}

/// Batches from a LeRobot v3.0 dataset (the AV1 fixture, decoded in Rust) in finetune.py's
/// layout, and a tiny OFT whose L1 loss falls on them.
#[test]
fn lerobot_batches_train_a_tiny_oft() {
    use strata_models::oft::OftNormStats;
    let store = av1_store(9);
    let dir = tempfile::tempdir().unwrap();
    let tok_path = write_tokenizer(dir.path());
    let data_cfg = strata_train::data::DataConfig {
        cameras: Some(vec![
            "observation.images.image".into(),
            "observation.images.wrist_image".into(),
        ]),
        ..Default::default()
    };
    let expert = strata_train::data::NoGeometry {
        dim: geometry_dim(),
    };
    let data = av1_data(&store, &data_cfg, &tok_path, &expert);
    // The statistics round-trip through dataset_statistics.json, under the dataset's name.
    let json = data.stats().to_json();
    assert!(json.get("lerobot_av1_v3").is_some(), "{json}");
    let back = OftNormStats::from_json(&json.to_string(), None, 2, Some(2)).unwrap();
    assert_eq!(&back, data.stats());

    let items = [(0, 0), (1, 2), (2, 3)];
    let b = data.batch(&items).unwrap();
    assert_eq!(b.inputs.pixel_values.dims(), [3, 12, 42, 42]);
    assert_eq!(b.actions.dims(), [3, 8, 2]);
    let labels = b.labels.to_vec2::<i64>().unwrap();
    for row in &labels {
        assert_eq!(row.iter().filter(|&&l| l > 31_743).count(), 16, "{row:?}");
    }
    let acts = b.actions.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(acts.iter().all(|a| (-1.0..=1.0).contains(a)));
    // The geometry views are the frames themselves (paper line 284), not the policy's crops:
    // their quality score is the recorded frames'.
    let ds = data.episodes().dataset();
    let frames: Vec<Tensor> = ["observation.images.image", "observation.images.wrist_image"]
        .iter()
        .map(|k| {
            let im = ds.image(1, k, 2).unwrap();
            Tensor::from_vec(im.data, (im.height, im.width, 3), &Device::Cpu).unwrap()
        })
        .collect();
    let q = strata_vla::policy::views_quality(&frames)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(b.quality.to_vec1::<f32>().unwrap()[1], q[0]);
    let proprio = b
        .inputs
        .proprio
        .as_ref()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(proprio.iter().all(|p| (-1.0..=1.0).contains(p)));

    let (mut opt, lr) = stage_two_optimizer(&store);
    let mut losses = Vec::new();
    for _ in 0..20 {
        let (out, _) = update(&store, &mut opt, Stage::Two, &b, Gate::Off, 0.0, &lr).unwrap();
        losses.push(out.action.to_scalar::<f32>().unwrap());
    }
    println!(
        "L1 on the LeRobot batch: {:.4} -> {:.4}",
        losses[0], losses[19]
    );
    assert!(losses[19] < 0.5 * losses[0], "{losses:?}");

    // π0-only data settings are refused by name.
    for (bad, word) in [
        (
            strata_train::data::DataConfig {
                delta_action_dims: 6,
                ..data_cfg.clone()
            },
            "delta_action_dims",
        ),
        (
            strata_train::data::DataConfig {
                cameras: Some(vec!["observation.images.image".into()]),
                ..data_cfg.clone()
            },
            "takes 2 images",
        ),
    ] {
        use strata_train::oft_data::{GripperConvention, OftData};
        let err = OftData::new(
            std::path::Path::new(AV1_FIXTURE),
            &bad,
            store.oft_config(),
            store.strata_config(),
            &tok_path,
            &expert,
            strata_train::labels::WeakLabeler::new(None),
            GripperConvention::Signed,
        )
        .err()
        .expect("refused")
        .to_string();
        assert!(err.contains(word), "{err}");
    }
}

/// The shared two-stage loop on OFT (`train_with` + `OftLearner`): L1 lines in metrics.jsonl,
/// a run stopped inside Stage I and inside Stage II resumes to the uninterrupted run's losses
/// bit for bit, and every checkpoint is an OFT folder that `Oft::from_pretrained_sharing` and
/// `StrataOft`'s config read, holding the store's weights.
#[test]
fn the_training_loop_runs_oft_and_resumes_exactly() {
    use strata_train::config::TrainConfig;
    use strata_train::learner::CheckpointFiles;
    use strata_train::oft::OftLearner;
    use strata_train::trainer::{train_with, Record, RunOptions};
    let dir = tempfile::tempdir().unwrap();
    let tok_path = write_tokenizer(dir.path());
    let mut cfg = TrainConfig::oft_preset("tiny").unwrap();
    cfg.data.sampler =
        strata_data::sampler::SamplerConfig::Uniform(strata_data::sampler::UniformConfig {
            dev_fraction: 0.34,
            split_seed: 1,
        });
    cfg.data.dev_stride = 2;
    cfg.save_every = 1;
    let expert = strata_train::data::NoGeometry {
        dim: geometry_dim(),
    };
    let cfg_json = serde_json::json!({
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "text_config": av1_oft_config().text_config,
        "pad_token_id": 32000,
        "strata_vision": [av1_oft_config().featurizer, av1_oft_config().fused_featurizer],
        "strata_action": av1_oft_config().action,
    })
    .to_string();
    let files = CheckpointFiles {
        config_json: cfg_json,
        tokenizer: tok_path.clone(),
        vggt: None,
    };
    let run = |name: &str, resume: bool, stop_after: Option<u64>, seed: u64| {
        let store = av1_store(seed);
        let data = av1_data(&store, &cfg.data, &tok_path, &expert);
        let learner = OftLearner {
            store: &store,
            data: &data,
            files: Some(&files),
        };
        let opts = RunOptions {
            out: dir.path().join(name),
            resume,
            progress: false,
            stop_after,
            keep_last: 2,
        };
        train_with(&cfg, &learner, &opts).unwrap()
    };
    let records = |name: &str| -> Vec<Record> {
        std::fs::read_to_string(dir.path().join(name).join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let losses = |name: &str| -> Vec<(u64, u64, u64)> {
        records(name)
            .iter()
            .filter_map(|r| match r {
                Record::Train {
                    step, loss, action, ..
                } => Some((*step, loss.to_bits(), action.value().to_bits())),
                _ => None,
            })
            .collect()
    };
    let summary = run("full", false, None, 9);
    assert_eq!(
        summary.objective,
        strata_train::learner::Objective::L1,
        "{summary:?}"
    );
    let full = losses("full");
    assert_eq!(full.len() as u64, cfg.total_steps());
    let text = std::fs::read_to_string(dir.path().join("full/metrics.jsonl")).unwrap();
    assert!(
        text.contains("\"l1\":") && !text.contains("\"flow\":"),
        "{text}"
    );
    assert!(
        records("full")
            .iter()
            .any(|r| matches!(r, Record::Dev { .. })),
        "dev L1 evaluated"
    );
    let svg = std::fs::read_to_string(dir.path().join("full/loss.svg")).unwrap();
    assert!(svg.contains("L1 action loss"), "loss.svg's axis");
    // Stage II's model is built once and sees every update in place: a module that copied a
    // variable at build (the ViT's prefix tokens once did) makes a resume inside Stage II
    // differ from the uninterrupted run.
    for stop in [3u64, 8] {
        let name = format!("stopped_{stop}");
        run(&name, false, Some(stop), 9);
        assert_eq!(losses(&name).len() as u64, stop);
        // A fresh process: other random weights, restored from the checkpoint.
        run(&name, true, None, 999);
        assert_eq!(losses(&name), full, "stop at {stop}: resumed losses differ");
    }

    // The final checkpoint is an OFT folder holding the store's trained weights.
    let latest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("full/latest.json")).unwrap(),
    )
    .unwrap();
    let ckpt = dir
        .path()
        .join("full")
        .join(latest["path"].as_str().unwrap());
    for f in [
        "model.safetensors",
        "config.json",
        "dataset_statistics.json",
        "tokenizer.json",
        "strata_config.json",
        "trainer_state.json",
    ] {
        assert!(ckpt.join(f).is_file(), "{f} missing in {}", ckpt.display());
    }
    let (loaded, stats) = Oft::from_pretrained_sharing(
        &ckpt,
        None,
        DType::F32,
        &Device::Cpu,
        &["geometry_adapters.", "geometry_router."],
    )
    .unwrap();
    assert_eq!(loaded.config().action.action_dim, 2);
    let store = av1_store(999);
    let data = av1_data(&store, &cfg.data, &tok_path, &expert);
    assert_eq!(&stats, data.stats(), "dataset_statistics.json");
    let weights = strata_train::io::load_safetensors(&ckpt.join("model.safetensors")).unwrap();
    store.assign(&weights, true).unwrap();
    let b = data.batch(&[(0, 1)]).unwrap();
    let ids = b.inputs.input_ids.to_vec2::<u32>().unwrap();
    let labels = b.labels.to_vec2::<i64>().unwrap();
    let n = labels[0].iter().position(|&l| l != -100).unwrap();
    let prompt: Vec<u32> = ids[0][..n].to_vec();
    let predict = |m: &Oft| {
        m.predict_action(
            std::slice::from_ref(&prompt),
            &b.inputs.pixel_values,
            b.inputs.proprio.as_ref(),
            None,
        )
        .unwrap()
        .normalized_actions
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
    };
    let frozen = store.model_frozen().unwrap();
    assert_eq!(predict(&loaded), predict(&frozen.oft), "the saved weights");
}
