//! StrataVLA on OpenVLA-OFT: the added parameters at full size, zero-initialised adapters give
//! the base OFT's actions bit for bit, trained-looking adapters change them, τ_route bypasses.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use strata_models::oft::{Oft, OftConfig};
use strata_models::vggt::{Aggregator, AggregatorConfig};
use strata_vla::config::build_modules;
use strata_vla::oft_policy::{OftObservation, StrataOft};
use strata_vla::random::init_strata_tensors;
use strata_vla::{GeometryEncoder, Route, StrataConfig};

#[path = "../../../tests/support/oft_folder.rs"]
mod oft_folder;

#[test]
fn full_size_adds_about_22m_parameters() {
    // OpenVLA-OFT: Llama-2 7B (4096 wide, 32 layers), VGGT-1B memory (2 × 1024).
    let cfg = StrataConfig::openvla_oft(4096, 32, 2048);
    assert_eq!(cfg.layers, vec![4, 15, 24]);
    let n = cfg.num_params();
    let pi0 = StrataConfig::new(2048, 18, 2048).num_params();
    println!("StrataVLA adds {n} parameters to OpenVLA-OFT (paper: ~22M), {pi0} to π0 (~15M)");
    assert_eq!(
        n,
        cfg.param_spec()
            .unwrap()
            .values()
            .map(|s| s.iter().product::<usize>())
            .sum::<usize>()
    );
    assert!((19_000_000..25_000_000).contains(&n), "{n}");
}

struct Setup {
    oft_weights: HashMap<String, Tensor>,
    io: HashMap<String, Tensor>,
}

fn setup() -> Setup {
    let (oft_weights, io) = oft_folder::fixture();
    Setup { oft_weights, io }
}

/// The tiny fixture OFT with adapters after both of its Llama layers, a random tiny VGGT as
/// the expert, and a router that always routes (τ_q = τ_route = 0) unless `tau_route` says.
fn strata(s: &Setup, zero_up: bool, tau_route: f64) -> StrataOft<GeometryEncoder> {
    let oft_cfg = OftConfig::tiny();
    let vggt_cfg = AggregatorConfig::tiny();
    let d = oft_cfg.text_config.hidden_size;
    let mut cfg = StrataConfig::openvla_oft(d, 2, 2 * vggt_cfg.embed_dim);
    cfg.layers = vec![0, 1];
    cfg.adapter.interaction_dim = 32;
    cfg.adapter.num_heads = 4;
    cfg.router.router_hidden = 16;
    cfg.router.tau_q = 0.0;
    cfg.router.tau_route = tau_route;
    let mut w = init_strata_tensors(&cfg, 11, zero_up).unwrap();
    if !zero_up {
        // A trained-looking up-projection: large enough to move the actions.
        for (k, t) in w.iter_mut() {
            if k.contains(".up_proj.") {
                *t = (t.clone() * 50.0).unwrap();
            }
        }
    }
    let (adapters, router) =
        build_modules(&cfg, VarBuilder::from_tensors(w, DType::F32, &Device::Cpu)).unwrap();
    let oft = Oft::new(
        &oft_cfg,
        VarBuilder::from_tensors(s.oft_weights.clone(), DType::F32, &Device::Cpu),
    )
    .unwrap();
    let spec = strata_models::vggt::Aggregator::param_spec(&vggt_cfg).unwrap();
    let vw = strata_models::checkpoint::random_tensors(&spec, 0.02, 5, DType::F32, &Device::Cpu)
        .unwrap();
    let vggt = Aggregator::new(
        &vggt_cfg,
        VarBuilder::from_tensors(vw, DType::F32, &Device::Cpu),
    )
    .unwrap();
    StrataOft::new(oft, adapters, router, GeometryEncoder::new(vggt), cfg).unwrap()
}

fn prompt(s: &Setup) -> Vec<u32> {
    let ids = s.io["input.predict_input_ids"].to_vec2::<i64>().unwrap();
    let n = s.io["input.predict_prompt_len"].to_vec1::<i64>().unwrap()[0] as usize;
    ids[0][..n].iter().map(|&t| t as u32).collect()
}

fn views(s: &Setup) -> Vec<Tensor> {
    let images = s.io["input.images"].get(0).unwrap();
    (0..2).map(|i| images.get(i).unwrap()).collect()
}

#[test]
fn zero_initialised_adapters_leave_oft_unchanged_bit_for_bit() {
    let s = setup();
    let p = prompt(&s);
    let views = views(&s);
    let (px, proprio) = (&s.io["input.pixel_values"], &s.io["input.proprio"]);
    let obs = OftObservation {
        prompt: &p,
        pixel_values: px,
        proprio: Some(proprio),
        views: &views,
        depth: &[],
    };
    let mut zero = strata(&s, true, 0.0);
    let out = zero.step(&obs).unwrap();
    assert_eq!(out.telemetry.route, Route::Miss);
    assert_eq!(out.telemetry.injection_ratios.len(), 2);
    assert!(out
        .telemetry
        .injection_ratios
        .iter()
        .all(|(_, r)| *r == 0.0));
    let base = zero
        .oft()
        .predict_action(std::slice::from_ref(&p), px, Some(proprio), None)
        .unwrap()
        .normalized_actions;
    assert_eq!(
        out.actions.to_vec3::<f32>().unwrap(),
        base.to_vec3::<f32>().unwrap(),
        "bit for bit"
    );
    // The same frames again: a cache hit, no second expert call.
    let again = zero.step(&obs).unwrap();
    assert_eq!(again.telemetry.route, Route::Hit);
    assert_eq!(zero.expert_calls(), 1);

    // Non-zero up-projections do reach the actions.
    let mut trained = strata(&s, false, 0.0);
    let moved = trained.step(&obs).unwrap();
    assert!(moved
        .telemetry
        .injection_ratios
        .iter()
        .all(|(_, r)| *r > 0.0));
    let diff = (moved.actions - &base)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() > 1e-4);

    // Above τ_route = 1 nothing routes: the step is plain OFT, the expert never runs.
    let mut off = strata(&s, false, 1.01);
    let bypass = off.step(&obs).unwrap();
    assert_eq!(bypass.telemetry.route, Route::Bypass);
    assert_eq!(off.expert_calls(), 0);
    assert_eq!(
        bypass.actions.to_vec3::<f32>().unwrap(),
        base.to_vec3::<f32>().unwrap()
    );
}
