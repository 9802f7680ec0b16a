//! `strata demo`: a small random-weight StrataVLA plays a short built-in episode, so the whole
//! pipeline (router, cache, VGGT, adapters, π0) can be watched on any machine in seconds.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use clap::Args;
use serde_json::json;
use strata_models::pi0::{FlowMatchingSampler, Pi0Config, Pi0Inputs};
use strata_models::processing::{preprocess_cameras, CameraFrames};
use strata_vla::policy::StepTelemetry;
use strata_vla::random::{RandomStrata, WeightSource};
use strata_vla::{GeometryEncoder, Route, StrataConfig, StrataPolicy};

#[derive(Args)]
pub struct DemoArgs {
    /// Seed of the random weights and noise.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Also write every step's telemetry and the summary as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

/// One built-in frame: a gradient table with a coloured block (the "bowl") at `pos`, seen by a
/// fixed camera and a wrist camera; `exposed` saturates it (an over-exposed frame).
pub fn scene(pos: (usize, usize), exposed: bool) -> [Tensor; 2] {
    let make = |size: usize, shift: usize| {
        let mut v = Vec::with_capacity(size * size * 3);
        for y in 0..size {
            for x in 0..size {
                let inside = (y + shift).abs_diff(pos.0) < 14 && (x + shift).abs_diff(pos.1) < 14;
                let px = if exposed {
                    [252, 253, 255]
                } else if inside {
                    [200, 40, 30]
                } else {
                    [(40 + x) as u8, (60 + y / 2) as u8, 90]
                };
                v.extend(px);
            }
        }
        Tensor::from_vec(v, (size, size, 3), &Device::Cpu).unwrap()
    };
    [make(160, 0), make(128, 10)]
}

/// The episode: (frame index → scene). Mostly static, three scene changes, one over-exposed
/// frame, and a return to an earlier scene.
pub fn episode() -> Vec<[Tensor; 2]> {
    let plan: [((usize, usize), bool); 16] = [
        ((60, 60), false),
        ((60, 60), false),
        ((60, 60), false),
        ((60, 60), false),
        ((70, 80), false),
        ((70, 80), false),
        ((70, 80), false),
        ((70, 80), true),
        ((70, 80), false),
        ((90, 100), false),
        ((90, 100), false),
        ((90, 100), false),
        ((60, 60), false),
        ((60, 60), false),
        ((60, 60), false),
        ((60, 60), false),
    ];
    plan.iter().map(|&(p, e)| scene(p, e)).collect()
}

pub const INSTRUCTION: &str = "put the red block on the left of the plate";

/// Word-hash token ids for the demo instruction (the demo has no real tokenizer): BOS (2),
/// one id per word, padded to 48 with a mask.
pub fn demo_tokens(vocab: usize) -> (Tensor, Tensor) {
    let mut ids = vec![2u32];
    for w in INSTRUCTION.split_whitespace() {
        let h = w.bytes().fold(1469598103934665603u64, |h, b| {
            (h ^ b as u64).wrapping_mul(1099511628211)
        });
        ids.push(3 + (h % (vocab as u64 - 3)) as u32);
    }
    let n = ids.len();
    let mut mask = vec![1u8; n];
    ids.resize(48, 0);
    mask.resize(48, 0);
    (
        Tensor::from_vec(ids, (1, 48), &Device::Cpu).unwrap(),
        Tensor::from_vec(mask, (1, 48), &Device::Cpu).unwrap(),
    )
}

/// π0 inputs for one frame pair through the real preprocessing (resize with padding, [-1, 1],
/// three slots with the right wrist missing).
pub fn inputs_for(
    frames: &[Tensor; 2],
    cfg: &Pi0Config,
    tokens: &(Tensor, Tensor),
    state: &Tensor,
) -> anyhow::Result<Pi0Inputs> {
    let cams = CameraFrames {
        base_0_rgb: Some(frames[0].clone()),
        left_wrist_0_rgb: Some(frames[1].clone()),
        right_wrist_0_rgb: None,
    };
    let s = cfg.vision.image_size;
    let pre = preprocess_cameras(&cams, (s, s))?;
    Ok(pre.to_inputs(tokens.0.clone(), tokens.1.clone(), state.clone())?)
}

/// Raw views in the π0 camera order; the missing right wrist gets a black frame (masked, so
/// the geometry expert never sees it).
pub fn raw_views(frames: &[Tensor; 2]) -> Vec<Tensor> {
    let black = Tensor::zeros((128, 128, 3), DType::U8, &Device::Cpu).unwrap();
    vec![frames[0].clone(), frames[1].clone(), black]
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let spec = RandomStrata::tiny(args.seed);
    let mut policy = build(&args, &spec)?;
    print_sizes();
    let steps = play(&mut policy, &spec, args.seed)?;
    let all = print_summary(&steps, &policy);
    if let Some(path) = &args.out {
        let st = policy.cache_stats();
        let v = json!({"seed": args.seed, "device": args.device.device.to_string(),
            "dtype": args.device.dtype_name(), "instruction": INSTRUCTION, "steps": steps, "cache": st,
            "hit_rate": st.hit_rate(), "write_rate": st.write_rate(), "skip_rate": st.skip_rate(),
            "vggt_calls": policy.expert_calls(), "amortized_step_ms": all});
        std::fs::write(path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The random-weight tiny StrataVLA on the chosen device, with a line saying what it is.
fn build(args: &DemoArgs, spec: &RandomStrata) -> anyhow::Result<StrataPolicy<GeometryEncoder>> {
    let dev = args.device.open()?;
    let t0 = std::time::Instant::now();
    // Host-drawn weights: the same model on every device and dtype.
    let policy: StrataPolicy<GeometryEncoder> =
        StrataPolicy::random_on(spec, WeightSource::Host, args.device.model_dtype(), &dev)?;
    let on = if dev.is_cpu() && args.device.dtype == DType::F32 {
        String::new()
    } else {
        format!(" on {} in {}", args.device.device, args.device.dtype_name())
    };
    println!(
        "strata demo: random-weight StrataVLA (seed {}; π0 {}x{} + expert {}x{}, SigLIP {} px, VGGT {}x{} at {} px, adapters after layers {:?}){on} built in {:.0} ms",
        args.seed,
        spec.pi0.paligemma.width,
        spec.pi0.paligemma.depth,
        spec.pi0.action_expert.width,
        spec.pi0.action_expert.depth,
        spec.pi0.vision.image_size,
        spec.vggt.embed_dim,
        spec.vggt.depth,
        spec.vggt.img_size,
        spec.strata.layers,
        t0.elapsed().as_secs_f64() * 1e3
    );
    Ok(policy)
}

/// What full-size StrataVLA adds to π0, and the instruction the episode uses.
fn print_sizes() {
    let full = StrataConfig::new(2048, 18, 2048);
    println!(
        "full-size StrataVLA (adapters after layers {:?}, D_s {}, on π0 + VGGT-1B) adds {} parameters ({} per adapter, {} router)",
        full.layers,
        full.adapter.interaction_dim,
        full.num_params(),
        strata_vla::GeometryAdapter::num_params(&full.adapter),
        strata_vla::GeometryRouter::num_params(&full.router)
    );
    println!("instruction: \"{INSTRUCTION}\" (word-hash token ids; weights are random, so actions mean nothing)\n");
}

/// Plays the built-in episode, one printed row per step; returns each step's telemetry.
fn play(
    policy: &mut StrataPolicy<GeometryEncoder>,
    spec: &RandomStrata,
    seed: u64,
) -> anyhow::Result<Vec<StepTelemetry>> {
    println!(
        "{:>4}  {:<6} {:>6} {:>7}  {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}  {:>9}",
        "step",
        "route",
        "alpha",
        "cached",
        "vision",
        "router",
        "geometry",
        "prefix",
        "denoise",
        "total ms",
        "inj.ratio"
    );
    let tokens = demo_tokens(spec.pi0.vocab_size);
    let mut sampler = FlowMatchingSampler::new(seed);
    let state = Tensor::zeros((1, 8), DType::F32, &Device::Cpu)?;
    policy.reset();
    let mut steps: Vec<StepTelemetry> = Vec::new();
    for (i, frames) in episode().iter().enumerate() {
        let inputs = inputs_for(frames, &spec.pi0, &tokens, &state)?;
        let noise = sampler.noise(
            &[1, spec.pi0.chunk_size, spec.pi0.max_action_dim],
            &Device::Cpu,
        )?;
        let out = policy.step(&inputs, &raw_views(frames), &noise)?;
        let t = &out.telemetry;
        let l = &t.latency_ms;
        let ratio = t
            .injection_ratios
            .first()
            .map(|r| format!("{:.2e}", r.1))
            .unwrap_or_else(|| "-".into());
        println!(
            "{:>4}  {:<6} {:>6.3} {:>7}  {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8.1}  {:>9}",
            i,
            t.route.name(),
            t.alpha,
            policy.cache_entries(),
            l.vision,
            l.router,
            l.geometry,
            l.prefix,
            l.denoise,
            step_ms(t),
            ratio
        );
        steps.push(t.clone());
    }
    Ok(steps)
}

/// A step's wall time: the sum of its stages.
fn step_ms(t: &StepTelemetry) -> f64 {
    let l = &t.latency_ms;
    l.vision + l.router + l.geometry + l.prefix + l.denoise
}

/// The per-route table and the cache line; returns the amortized step time.
fn print_summary(steps: &[StepTelemetry], policy: &StrataPolicy<GeometryEncoder>) -> f64 {
    let st = policy.cache_stats();
    let mean = |route: Route| -> Option<f64> {
        let xs: Vec<f64> = steps
            .iter()
            .filter(|s| s.route == route)
            .map(step_ms)
            .collect();
        (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
    };
    let all: f64 = steps.iter().map(step_ms).sum::<f64>() / steps.len() as f64;
    println!("\n| route | steps | mean step ms |\n|---|---:|---:|");
    for r in [Route::Miss, Route::Hit, Route::Bypass] {
        let n = steps.iter().filter(|s| s.route == r).count();
        println!(
            "| {} | {n} | {} |",
            r.name(),
            mean(r)
                .map(|m| format!("{m:.1}"))
                .unwrap_or_else(|| "-".into())
        );
    }
    println!("| amortized | {} | {all:.1} |", steps.len());
    println!(
        "\ncache: hit rate {:.0}% and write rate {:.0}% of {} geometry-active steps, skip rate {:.0}% of {} steps, peak entries {}, resident {} KiB; VGGT calls {}",
        100.0 * st.hit_rate(), 100.0 * st.write_rate(), st.active_steps, 100.0 * st.skip_rate(), st.steps, st.peak_entries, st.resident_bytes / 1024, policy.expert_calls()
    );
    all
}
