//! `strata bench pi0`: π0's prefix pass and denoise loop from a memory-mapped checkpoint, and
//! (`--train`) one training step beside lerobot's `PI0Pytorch` (`tools/bench/torch_train_pi0.py`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use clap::Args;
use serde_json::json;
use strata_models::checkpoint::{random_tensors, Checkpoint};
use strata_models::pi0::{Pi0, Pi0Config, Pi0Inputs};

use crate::device::DeviceArgs;

use super::timing::*;
use super::SizePreset;

#[derive(Args)]
pub struct Pi0Bench {
    /// Model size: `mid` (SigLIP 384×6 layers, Gemma 512×6, expert 256×6, full vocabulary) or
    /// `full` (π0: So400m + gemma_2b + gemma_300m).
    #[arg(long, value_enum, default_value_t = SizePreset::Mid)]
    preset: SizePreset,
    /// Load this π0 checkpoint folder (config.json + weights) instead of random weights.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Cameras (all valid).
    #[arg(long, default_value_t = 2)]
    cameras: usize,
    /// Language tokens (all valid).
    #[arg(long, default_value_t = 48)]
    tokens: usize,
    /// Euler steps.
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// Timed runs (the median is reported).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Untimed warm-up runs.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Vocabulary size of random weights (default: the preset's, 257,152). The embedding is
    /// only gathered from, so inference time does not depend on it; a training step updates the
    /// whole table, so side-by-side runs pass the baseline's size.
    #[arg(long)]
    vocab_size: Option<usize>,
    /// Time training steps instead: forward (flow-matching loss, mean over every element) +
    /// backward + AdamW (strata's trainer optimizer: global clipping at 1.0, β (0.9, 0.95), decay
    /// 0.01) with every π0 tensor trained (full fine-tuning), random weights, f32.
    #[arg(long, conflicts_with = "checkpoint")]
    train: bool,
    /// Samples per training step (with `--train`).
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    /// Where to write the JSON result (default `bench/results/pi0_cpu_mid.json`, with `--train`
    /// `bench/results/pi0_train_cpu_mid.json`).
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArgs,
}

pub(super) fn run(b: Pi0Bench) -> anyhow::Result<()> {
    if b.train {
        return pi0_train(b);
    }
    let out = b
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("bench/results/pi0_cpu_mid.json"));
    let dev = b.device.open()?;
    // Weights come from a safetensors file either way, so loading is measured as users load.
    let tmp = tempfile::tempdir()?;
    let (dir, cfg) = match &b.checkpoint {
        Some(dir) => {
            let text = std::fs::read_to_string(dir.join("config.json"))
                .with_context(|| format!("reading {}/config.json", dir.display()))?;
            (dir.clone(), Pi0Config::from_config_json(&text)?)
        }
        None => {
            let cfg = preset_pi0_config(b.preset, b.vocab_size);
            let spec = Pi0::used_params(&cfg)?;
            let weights = random_tensors(&spec, 0.02, 0, DType::F32, &Device::Cpu)?;
            candle_core::safetensors::save(&weights, tmp.path().join("model.safetensors"))?;
            (tmp.path().to_path_buf(), cfg)
        }
    };
    let rss_before = status_bytes("VmRSS:");
    let peak_reset = reset_peak_rss();
    let t0 = Instant::now();
    let ckpt = Checkpoint::open(&dir)?;
    let weight_bytes: u64 = ckpt
        .infos()
        .values()
        .map(|i| (i.shape.iter().product::<usize>() * i.dtype.size_in_bytes()) as u64)
        .sum();
    let model = Pi0::from_checkpoint(&cfg, &ckpt, b.device.model_dtype(), &dev)?;
    drop(ckpt);
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let peak_after_load = peak_rss_bytes();

    let inputs = random_inputs(&cfg, 1, b.cameras, b.tokens, &dev)?;
    let noise = Tensor::randn(0f32, 1f32, (1, cfg.chunk_size, cfg.max_action_dim), &dev)?;

    let total = b.warmup + b.runs;
    let bar = progress(total, "pi0 prefix + denoise");
    let (mut prefix_ms, mut denoise_ms) = (Vec::new(), Vec::new());
    let dt = -1.0f64 / b.steps as f64;
    for i in 0..total {
        dev.synchronize()?;
        let t0 = Instant::now();
        let (cache, pad) = model.prefix_cache(&inputs)?;
        dev.synchronize()?;
        let t1 = Instant::now();
        let mut x = noise.clone();
        for k in 0..b.steps {
            let t = Tensor::new(&[(1.0 + k as f64 * dt) as f32], &dev)?;
            let v = model.denoise_step(&cache, &pad, &inputs.state, &x, &t)?;
            x = (x + (v * dt)?)?;
        }
        x.sum_all()?.to_scalar::<f32>()?;
        if i >= b.warmup {
            prefix_ms.push((t1 - t0).as_secs_f64() * 1e3);
            denoise_ms.push(t1.elapsed().as_secs_f64() * 1e3);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let peak = peak_rss_bytes();
    let prefix_len = b.cameras * cfg.vision.num_patches() + b.tokens;
    let products_ms = denoise_products_ms(&cfg, prefix_len, b.steps, &dev)?;
    let base = rss_before.unwrap_or(0);
    let ratio = |p: Option<u64>| p.map(|p| p.saturating_sub(base) as f64 / weight_bytes as f64);
    let result = json!({
        "benchmark": "pi0_prefix_and_denoise",
        "device": b.device.device.to_string(),
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": b.device.dtype_name(),
        "preset": if b.checkpoint.is_some() { "checkpoint".to_string() } else { b.preset.to_string() },
        "config": cfg,
        "cameras": b.cameras,
        "language_tokens": b.tokens,
        "euler_steps": b.steps,
        "prefix_tokens": prefix_len,
        "warmup_runs": b.warmup,
        "runs": b.runs,
        "prefix_median_ms": median(&prefix_ms),
        "denoise_median_ms": median(&denoise_ms),
        "denoise_products_ms": products_ms,
        "denoise_over_products": median(&denoise_ms) / products_ms,
        "chunk_median_ms": median(&prefix_ms.iter().zip(&denoise_ms).map(|(a, b)| a + b).collect::<Vec<_>>()),
        "prefix_ms": prefix_ms,
        "denoise_ms": denoise_ms,
        "load_ms": load_ms,
        "weight_bytes": weight_bytes,
        "rss_before_load_bytes": rss_before,
        "peak_rss_reset_before_load": peak_reset,
        "peak_rss_after_load_bytes": peak_after_load,
        "peak_rss_bytes": peak,
        "peak_rss_over_weights_after_load": ratio(peak_after_load),
        "peak_rss_over_weights": ratio(peak),
    });
    write_json(&out, &result)?;
    println!(
        "pi0 ({}): prefix {:.0} ms + {} Euler steps {:.0} ms (median of {}) | load {:.0} ms | peak RSS {:.2}x weight bytes ({:.0} MiB weights) -> {}",
        result["preset"].as_str().unwrap_or(""),
        result["prefix_median_ms"].as_f64().unwrap_or(f64::NAN),
        b.steps,
        result["denoise_median_ms"].as_f64().unwrap_or(f64::NAN),
        b.runs,
        load_ms,
        ratio(peak).unwrap_or(f64::NAN),
        weight_bytes as f64 / (1 << 20) as f64,
        out.display()
    );
    Ok(())
}

/// The matrix products of one π0 denoising step against a prefix of `prefix_len` tokens, as
/// `(m, k, n, count, linear)`: `[m, k] · [k, n]`, `count` times, `linear` for a `Linear`'s
/// product rather than attention's (`PI0Pytorch.denoise_step`: the suffix embedding, every
/// expert layer's projections, MLP and attention over prefix + suffix keys, `action_out_proj`).
fn denoise_products(cfg: &Pi0Config, prefix_len: usize) -> Vec<(usize, usize, usize, usize, bool)> {
    let e = &cfg.action_expert;
    let (chunk, ls) = (cfg.chunk_size, cfg.chunk_size + 1);
    let (q, kv) = (e.num_heads * e.head_dim, e.num_kv_heads * e.head_dim);
    let g = e.num_heads / e.num_kv_heads.max(1);
    let lk = prefix_len + ls;
    let layers = e.depth;
    vec![
        (1, cfg.max_state_dim, e.width, 1, true),
        (chunk, cfg.max_action_dim, e.width, 1, true),
        (chunk, 2 * e.width, e.width, 1, true),
        (chunk, e.width, e.width, 1, true),
        (ls, e.width, q, layers, true),
        (ls, e.width, kv, 2 * layers, true),
        (g * ls, e.head_dim, lk, e.num_kv_heads * layers, false),
        (g * ls, lk, e.head_dim, e.num_kv_heads * layers, false),
        (ls, q, e.width, layers, true),
        (ls, e.width, e.mlp_dim, 2 * layers, true),
        (ls, e.mlp_dim, e.width, layers, true),
        (chunk, e.width, cfg.max_action_dim, 1, true),
    ]
}

/// Milliseconds the products of [`denoise_products`] take through candle's matmul on their own
/// (random operands, each the median of 7 calls after 2), summed over `steps` steps: the
/// denominator of issue 16's "denoise loop ≤ 2× its matrix products". With bf16 products on
/// the CPU the `Linear` ones are timed through the packed bf16 kernel, as the loop runs them.
fn denoise_products_ms(
    cfg: &Pi0Config,
    prefix_len: usize,
    steps: usize,
    dev: &Device,
) -> anyhow::Result<f64> {
    let bf16 = dev.is_cpu() && strata_models::nn::cpu_bf16_products();
    let mut total = 0.0;
    for (m, k, n, count, linear) in denoise_products(cfg, prefix_len) {
        let packed = if bf16 && linear {
            super::gemm::bf16_median_ms(m, k, n, 2, 7)?
        } else {
            None
        };
        let ms = match packed {
            Some(ms) => ms,
            None => super::gemm::matmul_median_ms(m, k, n, 2, 7, dev)?,
        };
        total += ms * count as f64;
    }
    Ok(total * steps as f64)
}

/// `batch` random observations: every camera and language token valid, images in [-1, 1].
fn random_inputs(
    cfg: &Pi0Config,
    batch: usize,
    cameras: usize,
    tokens: usize,
    dev: &Device,
) -> candle_core::Result<Pi0Inputs> {
    let s = cfg.vision.image_size;
    Ok(Pi0Inputs {
        images: (0..cameras)
            .map(|_| Tensor::rand(-1f32, 1f32, (batch, 3, s, s), dev))
            .collect::<candle_core::Result<_>>()?,
        image_masks: (0..cameras)
            .map(|_| Tensor::ones(batch, DType::U8, dev))
            .collect::<candle_core::Result<_>>()?,
        lang_tokens: Tensor::zeros((batch, tokens), DType::U32, dev)?,
        lang_masks: Tensor::ones((batch, tokens), DType::U8, dev)?,
        state: Tensor::rand(-1f32, 1f32, (batch, cfg.max_state_dim), dev)?,
    })
}

/// The π0 bench's config for `preset`, with the vocabulary resized if asked.
fn preset_pi0_config(preset: SizePreset, vocab_size: Option<usize>) -> Pi0Config {
    let mut cfg = match preset {
        SizePreset::Mid => Pi0Config::mid(),
        SizePreset::Full => Pi0Config::default(),
    };
    if let Some(v) = vocab_size {
        cfg.vocab_size = v;
    }
    cfg
}

/// `strata bench pi0 --train`: seconds per full fine-tuning step of π0 (the PyTorch side is
/// `tools/bench/torch_train_pi0.py`: lerobot's `PI0Pytorch.forward` + `torch.optim.AdamW`).
fn pi0_train(b: Pi0Bench) -> anyhow::Result<()> {
    use strata_train::optim::{AdamW, AdamWConfig};
    use strata_train::params::Group;
    let out = b
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("bench/results/pi0_train_cpu_mid.json"));
    let dev = b.device.open_for_training("strata bench pi0 --train")?;
    let cfg = preset_pi0_config(b.preset, b.vocab_size);
    let spec = Pi0::used_params(&cfg)?;
    let vars = random_tensors(&spec, 0.02, 0, DType::F32, &dev)?
        .into_iter()
        .map(|(k, t)| Ok((k, candle_core::Var::from_tensor(&t)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let tensors = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let model = Pi0::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &dev))?;
    let mut opt = AdamW::new(vars, AdamWConfig::default())?;
    let lrs = Group::ALL.iter().map(|g| (*g, 1e-4)).collect();

    let n = b.batch_size;
    let inputs = random_inputs(&cfg, n, b.cameras, b.tokens, &dev)?;
    let shape = (n, cfg.chunk_size, cfg.max_action_dim);
    let actions = Tensor::randn(0f32, 1f32, shape, &dev)?;

    let rss_before = status_bytes("VmRSS:");
    let peak_reset = reset_peak_rss();
    let total = b.warmup + b.runs;
    let bar = progress(total, "pi0 training steps");
    let (mut step_ms, mut losses) = (Vec::new(), Vec::new());
    for i in 0..total {
        let noise = Tensor::randn(0f32, 1f32, shape, &dev)?;
        let time = Tensor::rand(0.001f32, 1f32, n, &dev)?;
        dev.synchronize()?;
        let t0 = Instant::now();
        let loss = model
            .forward_train(&inputs, &actions, &noise, &time)?
            .loss
            .mean_all()?;
        let grads = loss.backward()?;
        opt.step(&grads, &lrs)?;
        let loss = loss.to_scalar::<f32>()?;
        dev.synchronize()?;
        if i >= b.warmup {
            step_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            losses.push(loss);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let result = json!({
        "benchmark": "pi0_train_step",
        "device": b.device.device.to_string(),
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": "f32",
        "preset": b.preset.to_string(),
        "config": cfg,
        "params": params,
        "batch_size": n,
        "cameras": b.cameras,
        "language_tokens": b.tokens,
        "warmup_runs": b.warmup,
        "runs": b.runs,
        "step_median_ms": median(&step_ms),
        "step_ms": step_ms,
        "losses": losses,
        "rss_before_bytes": rss_before,
        "peak_rss_reset_before_steps": peak_reset,
        "peak_rss_bytes": peak_rss_bytes(),
    });
    write_json(&out, &result)?;
    println!(
        "pi0 training step ({}, batch {n}): {:.0} ms (median of {}) | peak RSS {:.0} MiB -> {}",
        b.preset,
        median(&step_ms),
        b.runs,
        peak_rss_bytes().unwrap_or(0) as f64 / (1 << 20) as f64,
        out.display()
    );
    Ok(())
}
