//! Gradients, stages, weight-decay groups and the schedule on a tiny StrataVLA (π0 tiny + one
//! adapter + router), with synthetic batches.

mod support;

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor};
use strata_models::pi0::Pi0Inputs;
use strata_models::rng::SplitMix64;
use strata_train::forward::{loss, Batch, Gate, GATE_LOSS_WEIGHT};
use strata_train::optim::{AdamW, AdamWConfig, Schedule};
use strata_train::params::{decays, reaches_loss, Group, ParamStore, Stage};
use support::bits;

/// π0 tiny + adapter + router; `zero_up` as the paper initialises the adapter.
fn store(zero_up: bool, seed: u64) -> ParamStore {
    support::store(
        support::pi0_cfg(6),
        support::strata_cfg(16),
        0.2,
        zero_up,
        seed,
    )
}

fn randn(rng: &mut SplitMix64, shape: &[usize], std: f64) -> Tensor {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| (rng.normal() * std) as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn batch(seed: u64) -> Batch {
    let mut rng = SplitMix64::new(seed);
    let b = 2;
    let dev = Device::Cpu;
    let images = (0..3)
        .map(|_| {
            randn(&mut rng, &[b, 3, 42, 42], 0.5)
                .clamp(-1f32, 1f32)
                .unwrap()
        })
        .collect();
    let image_masks = vec![
        Tensor::new(&[1u8, 1], &dev).unwrap(),
        Tensor::new(&[1u8, 0], &dev).unwrap(),
        Tensor::new(&[0u8, 0], &dev).unwrap(),
    ];
    let tokens: Vec<u32> = (0..b * 5).map(|_| (rng.next_u64() % 300) as u32).collect();
    let inputs = Pi0Inputs {
        images,
        image_masks,
        lang_tokens: Tensor::from_vec(tokens, (b, 5), &dev).unwrap(),
        lang_masks: Tensor::new(&[[1u8, 1, 1, 1, 0], [1, 1, 1, 0, 0]], &dev).unwrap(),
        state: randn(&mut rng, &[b, 6], 1.0),
    };
    Batch {
        inputs,
        actions: randn(&mut rng, &[b, 4, 3], 1.0),
        action_pad: Tensor::new(&[[0f32, 0., 0., 1.], [0., 0., 0., 0.]], &dev).unwrap(),
        memory: randn(&mut rng, &[b, 5, 16], 1.0),
        quality: Tensor::new(&[0.8f32, 0.7], &dev).unwrap(),
        gate_label: Tensor::new(&[1f32, 0.], &dev).unwrap(),
        gate_labelled: Tensor::new(&[1f32, 1.], &dev).unwrap(),
    }
}

fn noise_time(seed: u64) -> (Tensor, Tensor) {
    let mut rng = SplitMix64::new(seed);
    (
        randn(&mut rng, &[2, 4, 3], 1.0),
        Tensor::new(&[0.3f32, 0.8], &Device::Cpu).unwrap(),
    )
}

fn lrs(lr: f64) -> BTreeMap<Group, f64> {
    Group::ALL.iter().map(|&g| (g, lr)).collect()
}

#[test]
fn every_trainable_tensor_gets_a_gradient_in_each_stage() {
    let (noise, time) = noise_time(5);
    let b = batch(1);
    for stage in [Stage::One, Stage::Two] {
        for zero_up in [false, true] {
            let s = store(zero_up, 3);
            let model = s.build(stage).unwrap();
            for gate in [Gate::Forced(1.0), Gate::Router] {
                let out = loss(&model, &b, gate, &noise, &time, GATE_LOSS_WEIGHT, None).unwrap();
                let grads = out.total.backward().unwrap();
                let trainable = s.trainable(stage);
                assert!(!trainable.is_empty());
                for (name, var) in &trainable {
                    let g = grads
                        .get(var.as_tensor())
                        .unwrap_or_else(|| panic!("{stage:?} {gate:?}: {name} has no gradient"));
                    let norm = g
                        .sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    assert!(norm.is_finite(), "{name}: gradient {norm}");
                    // With W_up = b_up = 0 the adapter's other tensors (γ included) get exactly zero
                    // gradient (Δ = γ·(Z·W_up + b_up)); every other tensor must see a real signal.
                    let inner_of_zero_adapter = zero_up
                        && name.starts_with("geometry_adapters.")
                        && !name.contains(".up_proj.");
                    // s_vis = max(p_occ, p_crowd): per sample only the larger head is on the
                    // gradient path (checked below: at least one of the two is).
                    let vis_head = name.contains(".occ_out.") || name.contains(".crowd_out.");
                    if !inner_of_zero_adapter && !vis_head {
                        assert!(
                            norm > 0.0,
                            "{stage:?} {gate:?} zero_up={zero_up}: {name} gradient is zero"
                        );
                    }
                }
                let head_norm = |head: &str| {
                    let (_, v) = trainable
                        .iter()
                        .find(|(n, _)| n == &format!("geometry_router.{head}.weight"))
                        .unwrap();
                    grads
                        .get(v.as_tensor())
                        .unwrap()
                        .abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                };
                assert!(
                    head_norm("occ_out") + head_norm("crowd_out") > 0.0,
                    "no visual head on the gradient path"
                );
                // Nothing outside the stage is tracked.
                for (name, var) in s.vars() {
                    if !s.is_trained(stage, name) {
                        assert!(
                            grads.get(var.as_tensor()).is_none(),
                            "{stage:?}: frozen {name} got a gradient"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn unreachable_tensors_are_exactly_the_last_prefix_layer_outputs() {
    let s = store(false, 3);
    let out: Vec<&str> = s
        .vars()
        .keys()
        .filter(|k| !reaches_loss(k, 2))
        .map(String::as_str)
        .collect();
    let lm = "paligemma_with_expert.paligemma.model.language_model";
    let want = [
        format!("{lm}.layers.1.mlp.down_proj.weight"),
        format!("{lm}.layers.1.mlp.gate_proj.weight"),
        format!("{lm}.layers.1.mlp.up_proj.weight"),
        format!("{lm}.layers.1.post_attention_layernorm.weight"),
        format!("{lm}.layers.1.self_attn.o_proj.weight"),
        format!("{lm}.layers.1.self_attn.q_proj.weight"),
        format!("{lm}.norm.weight"),
    ];
    assert_eq!(out, want.iter().map(String::as_str).collect::<Vec<_>>());
}

/// Directional finite differences of the full loss (flow + gate BCE, router-gated) along a
/// random direction per tensor, against backward, in f32 with central differences.
#[test]
fn finite_differences_match_backward_with_adapter_and_router() {
    // λ = 1 instead of 0.05 so that the router's derivatives stand above the f32 noise floor.
    const LAMBDA: f64 = 1.0;
    let s = store(false, 11);
    let model = s.build(Stage::Two).unwrap();
    let b = batch(2);
    let (noise, time) = noise_time(6);
    let eval = || -> f64 {
        loss(&model, &b, Gate::Router, &noise, &time, LAMBDA, None)
            .unwrap()
            .total
            .to_scalar::<f32>()
            .unwrap() as f64
    };
    let out = loss(&model, &b, Gate::Router, &noise, &time, LAMBDA, None).unwrap();
    assert!(out.gate.is_some(), "the batch has labelled samples");
    let grads = out.total.backward().unwrap();
    let mut rng = SplitMix64::new(99);
    let (mut checked, mut strong) = (0, Vec::new());
    // Every adapter and router tensor, plus a spread of π0 tensors.
    let names: Vec<String> = s
        .trainable(Stage::Two)
        .into_iter()
        .map(|(n, _)| n)
        .filter(|n| {
            n.starts_with("geometry_")
                || n.contains("layers.0.self_attn.q_proj")
                || n.contains("gemma_expert.model.layers.1.mlp.down_proj")
                || n.contains("embeddings.patch_embedding.weight")
                || n.starts_with("action_out_proj")
                || n.starts_with("state_proj.weight")
        })
        .collect();
    for name in &names {
        let var = &s.vars()[name];
        let g = grads.get(var.as_tensor()).unwrap();
        let orig = var.as_tensor().copy().unwrap();
        let d = randn(&mut rng, orig.dims(), 1.0);
        let analytic = (g * &d)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let scale = orig
            .abs()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        // f32 rounding of the loss (~1e-7 relative) favours a large step, curvature a small one
        // (the tiny model's attention is sharp): try steps over three decades, Richardson-
        // extrapolated central differences, and take the one closest to backward.
        let at = |step: f64| {
            var.set(&(&orig + (&d * step).unwrap()).unwrap()).unwrap();
            let l = eval();
            var.set(&orig).unwrap();
            l
        };
        let central = |h: f64| (at(h) - at(-h)) / (2.0 * h);
        let base = scale.max(0.05);
        let fd = [1.0, 0.3, 0.1, 3e-2, 1e-2, 3e-3, 1e-3, 3e-4]
            .iter()
            .map(|f| {
                let h = f * base;
                (4.0 * central(h / 2.0) - central(h)) / 3.0
            })
            .min_by(|a, b| (a - analytic).abs().total_cmp(&(b - analytic).abs()))
            .unwrap();
        let tol = 0.02 * analytic.abs().max(fd.abs()) + 3e-4;
        if analytic.abs() > 10.0 * 3e-4 {
            strong.push(name.clone());
        }
        assert!(
            (fd - analytic).abs() <= tol,
            "{name}: backward {analytic:.6e} vs finite difference {fd:.6e}"
        );
        checked += 1;
    }
    assert!(checked >= 20, "checked {checked} tensors");
    // Enough of the derivatives, adapter and router ones among them, stand well above the f32
    // noise floor for a wrong gradient to show.
    for part in [
        "geometry_adapters.",
        "geometry_router.",
        "paligemma_with_expert.",
    ] {
        assert!(
            strong.iter().any(|n| n.starts_with(part)),
            "no {part} derivative above the noise: {strong:?}"
        );
    }
    assert!(strong.len() >= 10, "{strong:?}");
}

#[test]
fn stage_one_leaves_every_base_tensor_bit_identical() {
    let s = store(true, 7);
    let before: HashMap<String, Vec<u32>> = s
        .vars()
        .iter()
        .map(|(k, v)| (k.clone(), bits(v.as_tensor())))
        .collect();
    let model = s.build(Stage::One).unwrap();
    let mut opt = AdamW::new(s.trainable(Stage::One), AdamWConfig::default()).unwrap();
    for i in 0..3 {
        let (noise, time) = noise_time(20 + i);
        let out = loss(
            &model,
            &batch(i),
            Gate::Forced(1.0),
            &noise,
            &time,
            GATE_LOSS_WEIGHT,
            None,
        )
        .unwrap();
        let grads = out.total.backward().unwrap();
        opt.step(&grads, &lrs(1e-2)).unwrap();
    }
    let mut changed = 0;
    for (k, v) in s.vars() {
        let same = bits(v.as_tensor()) == before[k];
        match Group::of(k) {
            Group::Backbone | Group::ActionExpert => {
                assert!(same, "Stage I changed base tensor {k}")
            }
            _ => changed += (!same) as usize,
        }
    }
    assert!(changed > 0, "Stage I changed no adapter/router tensor");
    assert!(
        s.vars().keys().any(|k| k.contains(".up_proj.")),
        "adapter present"
    );
}

#[test]
fn excluded_groups_get_no_weight_decay() {
    // Two identical models and gradients, one optimizer with decay λ and one without: after one
    // step their difference is exactly lr·λ·p for decayed tensors and zero for excluded ones.
    let (lr, wd) = (0.1, 0.5);
    let step = |wd: f64| -> (ParamStore, HashMap<String, Tensor>) {
        let s = store(false, 3);
        let before = s
            .tensors()
            .into_iter()
            .map(|(k, t)| (k, t.copy().unwrap()))
            .collect();
        let model = s.build(Stage::Two).unwrap();
        let (noise, time) = noise_time(1);
        let out = loss(
            &model,
            &batch(3),
            Gate::Router,
            &noise,
            &time,
            GATE_LOSS_WEIGHT,
            None,
        )
        .unwrap();
        let grads = out.total.backward().unwrap();
        let cfg = AdamWConfig {
            weight_decay: wd,
            ..AdamWConfig::default()
        };
        AdamW::new(s.trainable(Stage::Two), cfg)
            .unwrap()
            .step(&grads, &lrs(lr))
            .unwrap();
        (s, before)
    };
    let (with, before) = step(wd);
    let (without, _) = step(0.0);
    let mut no_decay = Vec::new();
    for (name, _) in with.trainable(Stage::Two) {
        let diff = (without.vars()[&name].as_tensor() - with.vars()[&name].as_tensor()).unwrap();
        let want = (&before[&name] * (lr * wd)).unwrap();
        let kept = diff
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            == 0.0;
        if kept {
            no_decay.push(name.clone());
        } else {
            let err = (diff - &want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(err < 1e-6, "{name}: decay off by {err}");
        }
        assert_eq!(kept, !decays(&name), "{name}");
        // The excluded set is exactly the 1-D tensors: biases, norm weights, scalar gates.
        let rank = with.vars()[&name].as_tensor().rank();
        assert_eq!(kept, rank == 1, "{name} rank {rank}");
    }
    for n in [
        "geometry_router.b",
        "geometry_router.w_text",
        "geometry_router.w_vis",
        "geometry_adapters.0.gamma",
        "geometry_adapters.0.norm_3d.weight",
        "geometry_adapters.0.up_proj.bias",
        "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.weight",
        "action_out_proj.bias",
    ] {
        assert!(no_decay.iter().any(|k| k == n), "{n} decayed");
    }
}

#[test]
fn schedule_matches_the_formula() {
    let s = Schedule {
        warmup: 100,
        total: 1100,
        min_ratio: 0.1,
    };
    let cos = |p: f64| 0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
    for (step, want) in [
        (0u64, 0.01),
        (49, 0.5),
        (99, 1.0),
        (100, 1.0),
        (350, cos(0.25)),
        (600, 0.55),
        (1099, cos(0.999)),
        (1100, 0.1),
        (5000, 0.1),
    ] {
        let got = s.factor(step);
        assert!((got - want).abs() < 1e-12, "step {step}: {got} vs {want}");
    }
}

#[test]
fn clipping_bounds_the_update_norm() {
    let s = store(false, 4);
    let model = s.build(Stage::One).unwrap();
    let (noise, time) = noise_time(1);
    let out = loss(
        &model,
        &batch(3),
        Gate::Forced(1.0),
        &noise,
        &time,
        GATE_LOSS_WEIGHT,
        None,
    )
    .unwrap();
    // Scale the loss so that the raw gradient norm is far above 1.
    let grads = (out.total * 1e4).unwrap().backward().unwrap();
    let mut opt = AdamW::new(s.trainable(Stage::One), AdamWConfig::default()).unwrap();
    let norm = opt.grad_norm(&grads).unwrap();
    assert!(norm > 10.0, "raw norm {norm}");
    let st = opt.step(&grads, &lrs(1e-3)).unwrap();
    assert!(st.clipped && (st.grad_norm - norm).abs() < 1e-6 * norm);
}

/// Gradient checkpointing (the joint layers recomputed in the backward pass) gives plain
/// backward's loss and gradients, tensor by tensor, in both stages and every gate mode, with
/// adapters after both layers (the last one's output feeds nothing).
#[test]
fn checkpointed_gradients_equal_plain_backward() {
    use strata_train::checkpointing::loss_and_grads;
    let (noise, time) = noise_time(5);
    let b = batch(1);
    let mut strata = support::strata_cfg(16);
    strata.layers = vec![0, 1];
    let s = support::store(support::pi0_cfg(6), strata, 0.2, false, 3);
    let dropout = strata_vla::router::HeadDropout { p: 0.1, seed: 9 };
    for stage in [Stage::One, Stage::Two] {
        let model = s.build(stage).unwrap();
        for gate in [Gate::Forced(1.0), Gate::Router, Gate::Off] {
            let run = |ckpt| {
                let weight = GATE_LOSS_WEIGHT;
                loss_and_grads(&model, &b, gate, &noise, &time, weight, Some(dropout), ckpt)
                    .unwrap()
            };
            let (plain, plain_grads) = run(false);
            let (ckpt, ckpt_grads) = run(true);
            let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap();
            let (lp, lc) = (scalar(&plain.total), scalar(&ckpt.total));
            assert!(
                (lp - lc).abs() <= 1e-6 * lp.abs(),
                "{stage:?} {gate:?} loss {lp} vs {lc}"
            );
            let mut compared = 0;
            // Gradients that are zero in exact arithmetic (a key bias under softmax) come out as
            // float noise, so the tolerance also has a floor relative to the largest gradient.
            let global = s
                .trainable(stage)
                .iter()
                .filter_map(|(_, v)| plain_grads.get(v))
                .map(|g| scalar(&g.abs().unwrap().max_all().unwrap()))
                .fold(0f32, f32::max);
            for (name, var) in s.trainable(stage) {
                let (p, c) = (plain_grads.get(&var), ckpt_grads.get(&var));
                assert_eq!(
                    p.is_some(),
                    c.is_some(),
                    "{stage:?} {gate:?}: {name} has a gradient in one mode only"
                );
                let (Some(p), Some(c)) = (p, c) else { continue };
                let scale = p.abs().unwrap().max_all().unwrap();
                let diff = (p - c).unwrap().abs().unwrap().max_all().unwrap();
                let (scale, diff) = (scalar(&scale), scalar(&diff));
                assert!(
                    diff <= 1e-4 * (scale + 1e-2 * global),
                    "{stage:?} {gate:?}: {name} differs by {diff:e} (scale {scale:e})"
                );
                compared += 1;
            }
            assert!(
                compared > 10,
                "{stage:?} {gate:?}: only {compared} gradients"
            );
        }
    }
}

#[test]
fn cpu_adamw_step_gives_the_bits_of_the_composed_tensor_ops() {
    // The optimizer's CPU step runs in one fused pass; the reference here is the update written
    // with candle tensor ops (`torch.optim.AdamW` after `clip_grad_norm_`), as the optimizer
    // computes it on other devices. Clipping on (‖g‖ ≫ 1), one decayed and one excluded tensor.
    let cfg = AdamWConfig::default();
    let mut rng = SplitMix64::new(11);
    let names = [
        "paligemma_with_expert.gemma_expert.model.layers.0.mlp.up_proj.weight",
        "action_in_proj.bias",
    ];
    let init: Vec<Tensor> = vec![randn(&mut rng, &[37, 53], 0.5), randn(&mut rng, &[53], 0.5)];
    let vars: Vec<candle_core::Var> = init
        .iter()
        .map(|t| candle_core::Var::from_tensor(t).unwrap())
        .collect();
    let mut opt = AdamW::new(
        names
            .iter()
            .map(|n| n.to_string())
            .zip(vars.iter().cloned())
            .collect(),
        cfg.clone(),
    )
    .unwrap();
    let lr = 3e-3;
    let mut p_ref = init.clone();
    let mut m_ref: Vec<Tensor> = init.iter().map(|t| t.zeros_like().unwrap()).collect();
    let mut v_ref = m_ref.clone();
    for step in 1..=3 {
        let w: Vec<Tensor> = init
            .iter()
            .map(|t| randn(&mut rng, t.dims(), 4.0))
            .collect();
        let loss = vars
            .iter()
            .zip(&w)
            .map(|(v, w)| (v.as_tensor() * w).unwrap().sum_all().unwrap())
            .reduce(|a, b| (a + b).unwrap())
            .unwrap();
        let grads = loss.backward().unwrap();
        let stats = opt.step(&grads, &lrs(lr)).unwrap();
        assert!(stats.clipped, "the test needs the clipped path");
        // Reference: the gradient of Σ p·w is w.
        let norm = w
            .iter()
            .map(|g| {
                g.to_dtype(DType::F64)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            })
            .sum::<f64>()
            .sqrt();
        assert_eq!(norm, stats.grad_norm);
        let coef = cfg.max_grad_norm / (norm + 1e-6);
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        let (bc1, bc2) = (1.0 - b1.powi(step), 1.0 - b2.powi(step));
        for i in 0..2 {
            let g = (&w[i] * coef).unwrap();
            m_ref[i] = ((&m_ref[i] * b1).unwrap() + (&g * (1.0 - b1)).unwrap()).unwrap();
            v_ref[i] =
                ((&v_ref[i] * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
            let p = if decays(names[i]) {
                (&p_ref[i] * (1.0 - lr * cfg.weight_decay)).unwrap()
            } else {
                p_ref[i].clone()
            };
            let denom = ((&v_ref[i] / bc2).unwrap().sqrt().unwrap() + cfg.eps).unwrap();
            let update = ((&m_ref[i] / denom).unwrap() * (lr / bc1)).unwrap();
            p_ref[i] = (p - update).unwrap();
        }
        for i in 0..2 {
            assert_eq!(
                bits(vars[i].as_tensor()),
                bits(&p_ref[i]),
                "{} after step {step}",
                names[i]
            );
        }
    }
    assert!(decays(names[0]) && !decays(names[1]));
    let state = opt.state_tensors().unwrap();
    for i in 0..2 {
        assert_eq!(
            bits(&state[&format!("adam.m.{}", names[i])]),
            bits(&m_ref[i])
        );
        assert_eq!(
            bits(&state[&format!("adam.v.{}", names[i])]),
            bits(&v_ref[i])
        );
    }
}
