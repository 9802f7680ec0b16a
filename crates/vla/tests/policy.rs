//! StrataPolicy: untrained adapters and α = 0 leave π0 exactly unchanged; bypass never calls the
//! geometry expert; the cache serves repeated frames; trained-looking adapters do change actions.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use strata_models::checkpoint::random_tensors;
use strata_models::pi0::{Pi0, Pi0Config, Pi0Inputs};
use strata_models::vggt::{Aggregator, AggregatorConfig};
use strata_vla::config::build_modules;
use strata_vla::depth::{DepthGeometry, DepthGeometryConfig, DepthView};
use strata_vla::{GeometryEncoder, GeometryExpert, Route, StrataConfig, StrataPolicy};

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(format!("{FIXTURES}/{name}.safetensors"), &Device::Cpu).unwrap()
}

#[path = "../../../tests/support/tiny.rs"]
mod tiny;

fn pi0_config() -> Pi0Config {
    tiny::pi0_tiny_config()
}

struct Setup {
    pi0: Pi0,
    inputs: Pi0Inputs,
    noise: Tensor,
}

impl Setup {
    /// Plain π0's actions for the setup's observation and noise.
    fn base_actions(&self) -> Tensor {
        self.pi0
            .sample_actions(&self.inputs, &self.noise, None)
            .unwrap()
            .actions
    }
}

fn setup() -> Setup {
    let all = load("pi0_tiny");
    let vb = VarBuilder::from_tensors(all.clone(), DType::F32, &Device::Cpu);
    let pi0 = Pi0::new(&pi0_config(), vb).unwrap();
    let first = |t: &Tensor| t.narrow(0, 0, 1).unwrap();
    let images = &all["input.images"];
    let masks = &all["input.img_masks"];
    let inputs = Pi0Inputs {
        images: (0..2).map(|i| first(&images.get(i).unwrap())).collect(),
        image_masks: (0..2).map(|i| first(&masks.get(i).unwrap())).collect(),
        lang_tokens: first(&all["input.lang_tokens"]),
        lang_masks: first(&all["input.lang_masks"]),
        state: first(&all["input.state"]),
    };
    Setup {
        pi0,
        inputs,
        noise: first(&all["input.sample_noise"]),
    }
}

fn vggt() -> GeometryEncoder {
    let vb = VarBuilder::from_tensors(load("vggt_tiny"), DType::F32, &Device::Cpu);
    GeometryEncoder::new(
        Aggregator::new(
            &AggregatorConfig::reduced(98, 64, 4, 2, 3),
            vb.pp("aggregator"),
        )
        .unwrap(),
    )
}

fn strata_config() -> StrataConfig {
    let mut cfg = StrataConfig::new(64, 2, 128);
    cfg.layers = vec![0, 1];
    cfg.adapter.interaction_dim = 32;
    cfg.adapter.num_heads = 4;
    cfg.router.router_hidden = 16;
    cfg
}

/// Random adapters and router at the paper's init: W_up = b_up = 0 unless `trained`, γ = 1,
/// w_text = w_vis = 1.5, b = 1.
fn policy(s: &Setup, trained: bool) -> StrataPolicy<GeometryEncoder> {
    policy_with(s, trained, strata_config())
}

fn policy_with(s: &Setup, trained: bool, cfg: StrataConfig) -> StrataPolicy<GeometryEncoder> {
    policy_with_expert(s, trained, cfg, vggt())
}

fn policy_with_expert<E: GeometryExpert>(
    s: &Setup,
    trained: bool,
    cfg: StrataConfig,
    expert: E,
) -> StrataPolicy<E> {
    let spec = cfg.param_spec().unwrap();
    let mut w = random_tensors(&spec, 0.2, 11, DType::F32, &Device::Cpu).unwrap();
    for (name, t) in w.iter_mut() {
        let set = |v: f32| Tensor::full(v, t.shape(), &Device::Cpu).unwrap();
        if name.ends_with("gamma") {
            *t = set(1.0);
        } else if name.ends_with("w_text") || name.ends_with("w_vis") {
            *t = set(1.5);
        } else if name.ends_with("router.b") {
            *t = set(1.0);
        } else if name.contains("up_proj") && !trained {
            *t = set(0.0);
        }
    }
    let (adapters, router) =
        build_modules(&cfg, VarBuilder::from_tensors(w, DType::F32, &Device::Cpu)).unwrap();
    StrataPolicy::new(s.pi0.clone(), adapters, router, expert, cfg).unwrap()
}

fn frames(seed: u64) -> Vec<Tensor> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..2)
        .map(|_| {
            let data: Vec<u8> = (0..64 * 80 * 3)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 56) as u8
                })
                .collect();
            Tensor::from_vec(data, (64, 80, 3), &Device::Cpu).unwrap()
        })
        .collect()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn untrained_adapters_leave_pi0_bit_identical_and_the_cache_serves_repeats() {
    let s = setup();
    let base = s.base_actions();
    let mut p = policy(&s, false);
    let views = frames(1);
    let out = p.step(&s.inputs, &views, &s.noise).unwrap();
    assert_eq!(out.telemetry.route, Route::Miss);
    assert!(out.telemetry.alpha > 0.1, "alpha {}", out.telemetry.alpha);
    assert_eq!(
        bits(&out.actions),
        bits(&base),
        "zero-initialised adapters must be exact no-ops"
    );
    assert_eq!(
        out.telemetry
            .injection_ratios
            .iter()
            .map(|r| r.0)
            .collect::<Vec<_>>(),
        [0, 1]
    );
    assert!(out.telemetry.injection_ratios.iter().all(|r| r.1 == 0.0));

    let again = p.step(&s.inputs, &views, &s.noise).unwrap();
    assert_eq!(again.telemetry.route, Route::Hit);
    assert_eq!(p.expert_calls(), 1);
    let other = p.step(&s.inputs, &frames(2), &s.noise).unwrap();
    assert_eq!(other.telemetry.route, Route::Miss);
    assert_eq!(p.expert_calls(), 2);
    let st = p.cache_stats();
    assert_eq!(
        (st.steps, st.hits, st.writes, st.router_skips),
        (3, 1, 2, 0)
    );

    p.reset();
    assert_eq!(p.cache_stats().steps, 0);
    assert_eq!(
        p.step(&s.inputs, &views, &s.noise).unwrap().telemetry.route,
        Route::Miss
    );
}

#[test]
fn alpha_zero_is_plain_pi0_and_never_calls_the_geometry_expert() {
    let s = setup();
    let base = s.base_actions();
    // Trained-looking adapters, but black frames: quality 0 < τ_q, so α = 0.
    let mut p = policy(&s, true);
    let black: Vec<Tensor> = (0..2)
        .map(|_| Tensor::zeros((64, 80, 3), DType::U8, &Device::Cpu).unwrap())
        .collect();
    for _ in 0..3 {
        let out = p.step(&s.inputs, &black, &s.noise).unwrap();
        assert_eq!(out.telemetry.route, Route::Bypass);
        assert_eq!(out.telemetry.alpha, 0.0);
        assert_eq!(bits(&out.actions), bits(&base));
    }
    assert_eq!(p.expert_calls(), 0);
    assert_eq!(p.cache_stats().router_skips, 3);
    assert_eq!(p.cache_stats().skip_rate(), 1.0);
}

#[test]
fn trained_adapters_change_the_actions() {
    let s = setup();
    let base = s.base_actions();
    let mut p = policy(&s, true);
    let out = p.step(&s.inputs, &frames(3), &s.noise).unwrap();
    assert_eq!(out.telemetry.route, Route::Miss);
    let diff = (out.actions - base)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() > 1e-4);
    assert!(out.telemetry.injection_ratios.iter().all(|r| r.1 > 0.0));
}

#[test]
fn mismatched_configs_are_refused() {
    let s = setup();
    let mut cfg = strata_config();
    cfg.layers = vec![5];
    let spec = cfg.param_spec().unwrap();
    let w = random_tensors(&spec, 0.2, 1, DType::F32, &Device::Cpu).unwrap();
    let (a, r) =
        build_modules(&cfg, VarBuilder::from_tensors(w, DType::F32, &Device::Cpu)).unwrap();
    let err = StrataPolicy::new(s.pi0.clone(), a, r, vggt(), cfg)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("adapter layer 5 does not exist"), "{err}");
}

#[test]
fn loads_a_strata_checkpoint_folder_with_vggt_beside() {
    let s = setup();
    let dir = tempfile::tempdir().unwrap();
    let cfg = strata_config();
    // One file: π0 tensors + geometry_adapters.* + geometry_router.*.
    let mut all: HashMap<String, Tensor> = load("pi0_tiny")
        .into_iter()
        .filter(|(k, _)| !k.starts_with("input.") && !k.starts_with("output."))
        .collect();
    let strata_w =
        random_tensors(&cfg.param_spec().unwrap(), 0.2, 3, DType::F32, &Device::Cpu).unwrap();
    all.extend(strata_w.clone());
    candle_core::safetensors::save(&all, dir.path().join("model.safetensors")).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_string(&pi0_config()).unwrap(),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("strata_config.json"),
        serde_json::to_string(&cfg).unwrap(),
    )
    .unwrap();
    let vggt_dir = dir.path().join("vggt");
    std::fs::create_dir(&vggt_dir).unwrap();
    let vggt_w: HashMap<_, _> = load("vggt_tiny")
        .into_iter()
        .filter(|(k, _)| k.starts_with("aggregator."))
        .collect();
    candle_core::safetensors::save(&vggt_w, vggt_dir.join("model.safetensors")).unwrap();
    std::fs::write(
        vggt_dir.join("aggregator_config.json"),
        serde_json::to_string(&AggregatorConfig::reduced(98, 64, 4, 2, 3)).unwrap(),
    )
    .unwrap();

    let mut loaded =
        StrataPolicy::from_pretrained(dir.path(), &vggt_dir, DType::F32, &Device::Cpu).unwrap();
    let (a, r) = build_modules(
        &cfg,
        VarBuilder::from_tensors(strata_w, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let mut direct = StrataPolicy::new(s.pi0.clone(), a, r, vggt(), cfg.clone()).unwrap();
    let views = frames(4);
    let x = loaded.step(&s.inputs, &views, &s.noise).unwrap();
    let y = direct.step(&s.inputs, &views, &s.noise).unwrap();
    assert_eq!(x.telemetry.route, Route::Miss);
    assert_eq!(bits(&x.actions), bits(&y.actions));

    // A missing adapter tensor is named.
    all.remove("geometry_adapters.1.q_proj.weight");
    candle_core::safetensors::save(&all, dir.path().join("model.safetensors")).unwrap();
    let err = StrataPolicy::from_pretrained(dir.path(), &vggt_dir, DType::F32, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("geometry_adapters.1.q_proj.weight [32, 64]"),
        "{err}"
    );
}

/// The full-size benchmark draws its weights on the device in the target dtype
/// (`WeightSource::Device`, never built on the host first). The same path on the CPU, at the
/// tiny sizes, in f32 and f16: the policy builds, its tensors have the requested dtype, norm
/// scales are 1, and a step runs the geometry expert and returns finite actions.
#[test]
fn device_drawn_random_weights_build_a_working_policy() {
    use strata_vla::random::{RandomStrata, WeightSource};
    let s = setup();
    let spec = RandomStrata {
        pi0: pi0_config(),
        vggt: AggregatorConfig::reduced(98, 64, 4, 2, 3),
        strata: strata_config(),
        seed: 5,
    };
    for dtype in [DType::F32, DType::F16] {
        let (main, vggt_w) = spec
            .tensors_in(false, WeightSource::Device, dtype, &Device::Cpu)
            .unwrap();
        assert!(main
            .values()
            .chain(vggt_w.values())
            .all(|t| t.dtype() == dtype));
        let norm = main
            .iter()
            .find(|(n, t)| n.ends_with("input_layernorm.weight") && t.rank() == 1)
            .map(|(_, t)| t.to_dtype(DType::F32).unwrap())
            .expect("a Gemma norm weight");
        // Rank-1 `…weight` tensors (norm scales) are drawn as ones.
        assert_eq!(norm.min(0).unwrap().to_scalar::<f32>().unwrap(), 1.0);
        let mut p =
            StrataPolicy::random_on(&spec, WeightSource::Device, dtype, &Device::Cpu).unwrap();
        let out = p.step(&s.inputs, &frames(3), &s.noise).unwrap();
        assert_eq!(out.telemetry.route, Route::Miss, "{dtype:?}");
        let a: Vec<f32> = out
            .actions
            .to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            a.iter().all(|v| v.is_finite()),
            "{dtype:?}: non-finite actions"
        );
    }
}

/// `cache_key.views = [0]`: the fixed camera alone keys the cache, so a step whose wrist view
/// changed reuses the memory; a key position that does not exist is refused when stepping.
#[test]
fn a_fixed_camera_key_reuses_the_memory_while_the_wrist_view_moves() {
    let s = setup();
    let mut cfg = strata_config();
    cfg.cache_key.views = Some(vec![0]);
    let mut p = policy_with(&s, false, cfg);
    let (a, b) = (frames(1), frames(2));
    let moved_wrist = vec![a[0].clone(), b[1].clone()];
    assert_eq!(
        p.step(&s.inputs, &a, &s.noise).unwrap().telemetry.route,
        Route::Miss
    );
    assert_eq!(
        p.step(&s.inputs, &moved_wrist, &s.noise)
            .unwrap()
            .telemetry
            .route,
        Route::Hit
    );
    assert_eq!(p.expert_calls(), 1);
    // The default key (both views) misses on the same step.
    let mut all = policy(&s, false);
    all.step(&s.inputs, &a, &s.noise).unwrap();
    assert_eq!(
        all.step(&s.inputs, &moved_wrist, &s.noise)
            .unwrap()
            .telemetry
            .route,
        Route::Miss
    );

    let mut bad = strata_config();
    bad.cache_key.views = Some(vec![2]);
    let err = policy_with(&s, false, bad)
        .step(&s.inputs, &a, &s.noise)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cache_key.views: position 2 does not exist"),
        "{err}"
    );
}

/// A 16×16 view of a fronto-parallel plane at `z` metres.
fn plane(z: f32) -> DepthView {
    DepthView {
        depth: vec![z; 16 * 16],
        height: 16,
        width: 16,
        intrinsics: [[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]],
    }
}

#[test]
fn the_depth_expert_builds_the_memory_from_depth_and_names_what_is_missing() {
    let s = setup();
    let mut dcfg = DepthGeometryConfig::new(128);
    dcfg.grid = 4;
    let p = policy_with_expert(&s, true, strata_config(), DepthGeometry::new(dcfg).unwrap());
    assert!(p.expert().reads_depth());
    let views = frames(3);
    let act = |depth: &[Option<DepthView>]| {
        let mut cache = p.new_cache();
        p.step_with_depth(&mut cache, &s.inputs, &views, depth, &s.noise)
    };
    let near = act(&[Some(plane(0.5)), Some(plane(0.3))]).unwrap();
    assert_eq!(near.telemetry.route, Route::Miss);
    assert_eq!(p.expert_calls(), 1);
    // Same frames, other geometry: the memory and so the (trained) adapters' output differ.
    let far = act(&[Some(plane(2.0)), Some(plane(0.3))]).unwrap();
    assert_ne!(bits(&near.actions), bits(&far.actions));
    // A geometry camera without depth, or a request without any, is a named error.
    let err = act(&[Some(plane(0.5)), None]).unwrap_err().to_string();
    assert!(err.contains("metric depth of camera 1"), "{err}");
    let mut cache = p.new_cache();
    let err = p
        .step_with(&mut cache, &s.inputs, &views, &s.noise)
        .unwrap_err()
        .to_string();
    assert!(err.contains("metric depth of camera 0"), "{err}");
}

#[test]
fn the_strata_config_records_the_depth_expert_and_reads_old_files_as_vggt() {
    let mut cfg = strata_config();
    let text = serde_json::to_string(&cfg).unwrap();
    assert!(!text.contains("geometry_expert"), "{text}");
    let back: StrataConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(back.geometry_expert, strata_vla::expert::ExpertConfig::Vggt);
    cfg.geometry_expert = strata_vla::expert::ExpertConfig::Depth(DepthGeometryConfig::new(128));
    let text = serde_json::to_string(&cfg).unwrap();
    assert!(
        text.contains(r#""geometry_expert":{"kind":"depth","grid":19,"dim":128"#),
        "{text}"
    );
    assert_eq!(serde_json::from_str::<StrataConfig>(&text).unwrap(), cfg);
    let bad = text.replace(r#""grid":19"#, r#""grids":19"#);
    let err = serde_json::from_str::<StrataConfig>(&bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("grids"), "{err}");
}
