//! `strata bench …`: timings written as JSON (never timed assertions in tests).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use strata_models::checkpoint::{num_params, random_tensors, Checkpoint};
use strata_models::pi0::{GemmaConfig, Pi0, Pi0Config, Pi0Inputs};
use strata_models::siglip::SiglipVisionConfig;
use strata_models::vggt::{Aggregator, AggregatorConfig};
use strata_vla::policy::{RandomStrata, WeightSource};
use strata_vla::{Route, StrataConfig, StrataPolicy};

use crate::device::DeviceArgs;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time the VGGT aggregator forward (random weights, random views) on the CPU.
    Vggt(VggtBench),
    /// Time π0's prefix pass and 10-step denoise, loading weights from a memory-mapped
    /// safetensors file, and report peak RSS relative to the weight bytes.
    Pi0(Pi0Bench),
    /// The paper's efficiency table (mid or full size): base π0, π0 + adapters with
    /// precomputed geometry, VGGT, cache miss, cache hit, amortized over an episode.
    Strata(StrataBench),
    /// Training: seconds per update at the mid config (Stage I and II), and dev loss with and
    /// without geometry on a geometry-dependent synthetic task.
    Train(crate::train::TrainBench),
    /// AV1 decoding: frames/s of this build's decoders (rav1d ± asm, ffmpeg-next with
    /// `--features video`) and their max pixel difference from FFmpeg's rgb24 output.
    Video(video::VideoBench),
    /// f32 matrix-multiply throughput (GFLOP/s) on the shapes the models multiply: the roof the
    /// other rows are measured against.
    Gemm(gemm::GemmBench),
}

#[path = "bench_gemm.rs"]
mod gemm;

#[path = "bench_video.rs"]
mod video;

/// Model size of the π0 and StrataVLA benches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SizePreset {
    /// Reduced sizes that run on a laptop CPU.
    Mid,
    /// The official sizes (π0: So400m + gemma_2b + gemma_300m; VGGT-1B).
    Full,
}

impl std::fmt::Display for SizePreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SizePreset::Mid => "mid",
            SizePreset::Full => "full",
        })
    }
}

#[derive(Args)]
pub struct StrataBench {
    /// `mid` (the π0 bench's mid π0, VGGT embed 384 × depth 4, adapters after {1, 3, 5}) or
    /// `full` (π0 = SigLIP So400m + gemma_2b + gemma_300m expert, official config; VGGT-1B
    /// aggregator; three adapters after {2, 8, 13} with D_s 512; router).
    #[arg(long, value_enum, default_value_t = SizePreset::Mid)]
    preset: SizePreset,
    /// Random weights (N(0, 0.02²)): the only source here, so no checkpoint is needed. With
    /// `--preset full` (required there) they are drawn on the device, in the model dtype.
    #[arg(long)]
    random_weights: bool,
    /// Timed runs per row (median and p90 are reported); default 3 on the CPU, 20 on CUDA.
    #[arg(long)]
    runs: Option<usize>,
    /// Untimed warm-up runs per row; default 1 on the CPU, 3 on CUDA.
    #[arg(long)]
    warmup: Option<usize>,
    /// Where to write the JSON result (a markdown table is written beside it, `.md`); default
    /// `bench/results/strata_<cpu|cuda>_<preset>[_<dtype>].json`.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArgs,
}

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

#[derive(Args)]
pub struct VggtBench {
    /// Trunk and DINO width.
    #[arg(long, default_value_t = 384)]
    embed_dim: usize,
    /// Trunk depth (frame/global block pairs).
    #[arg(long, default_value_t = 4)]
    depth: usize,
    /// DINO patch-embed depth (default: same as --depth).
    #[arg(long)]
    dino_depth: Option<usize>,
    /// Attention heads (trunk and DINO); VGGT-1B uses head_dim 64.
    #[arg(long, default_value_t = 6)]
    heads: usize,
    /// Image side in pixels (multiple of 14).
    #[arg(long, default_value_t = 518)]
    img_size: usize,
    /// Views per sequence.
    #[arg(long, default_value_t = 2)]
    views: usize,
    /// Timed runs (the median is reported).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Untimed warm-up runs.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Full VGGT-1B sizes (overrides the size flags).
    #[arg(long)]
    full: bool,
    /// Where to write the JSON result.
    #[arg(long, default_value = "bench/results/vggt_cpu_mid.json")]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Vggt(b) => vggt(b),
        BenchCommand::Pi0(b) => pi0(b),
        BenchCommand::Strata(b) => strata(b),
        BenchCommand::Train(b) => crate::train::run_bench(b),
        BenchCommand::Video(b) => video::run(b),
        BenchCommand::Gemm(b) => gemm::run(b),
    }
}

/// A `/proc/self/status` memory field (`VmHWM`: peak resident, `VmRSS`: current), in bytes.
pub(crate) fn status_bytes(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Peak resident memory of this process, in bytes.
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// Restarts the peak-RSS counter (Linux `clear_refs` 5), so a phase can be measured alone.
pub(crate) fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Reads one number computed from `t` back to the host, so the work behind it has finished.
fn touch(t: &Tensor) -> anyhow::Result<()> {
    t.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()?;
    Ok(())
}

/// Median of a non-empty sample.
fn median(xs: &[f64]) -> f64 {
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

fn progress(total: usize, msg: &'static str) -> ProgressBar {
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} runs, {elapsed}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(msg);
    bar
}

fn write_json(path: &std::path::Path, value: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, format!("{text}\n")).with_context(|| format!("writing {}", path.display()))
}

fn mid_pi0_config() -> Pi0Config {
    let gemma = |width, mlp_dim| GemmaConfig {
        width,
        depth: 6,
        mlp_dim,
        num_heads: 8,
        num_kv_heads: 1,
        head_dim: 64,
    };
    Pi0Config {
        paligemma: gemma(512, 2048),
        action_expert: gemma(256, 1024),
        vision: SiglipVisionConfig {
            hidden_size: 384,
            intermediate_size: 1536,
            num_hidden_layers: 6,
            num_attention_heads: 6,
            ..SiglipVisionConfig::default()
        },
        ..Pi0Config::default()
    }
}

fn pi0(b: Pi0Bench) -> anyhow::Result<()> {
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
    let model = Pi0::from_checkpoint(&cfg, &ckpt, b.device.dtype, &dev)?;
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
/// `(m, k, n, count)`: `[m, k] · [k, n]`, `count` times (`PI0Pytorch.denoise_step`: the suffix
/// embedding, every expert layer's projections, MLP and attention over prefix + suffix keys,
/// `action_out_proj`).
fn denoise_products(cfg: &Pi0Config, prefix_len: usize) -> Vec<(usize, usize, usize, usize)> {
    let e = &cfg.action_expert;
    let (chunk, ls) = (cfg.chunk_size, cfg.chunk_size + 1);
    let (q, kv) = (e.num_heads * e.head_dim, e.num_kv_heads * e.head_dim);
    let g = e.num_heads / e.num_kv_heads.max(1);
    let lk = prefix_len + ls;
    let layers = e.depth;
    vec![
        (1, cfg.max_state_dim, e.width, 1),
        (chunk, cfg.max_action_dim, e.width, 1),
        (chunk, 2 * e.width, e.width, 1),
        (chunk, e.width, e.width, 1),
        (ls, e.width, q, layers),
        (ls, e.width, kv, 2 * layers),
        (g * ls, e.head_dim, lk, e.num_kv_heads * layers),
        (g * ls, lk, e.head_dim, e.num_kv_heads * layers),
        (ls, q, e.width, layers),
        (ls, e.width, e.mlp_dim, 2 * layers),
        (ls, e.mlp_dim, e.width, layers),
        (chunk, e.width, cfg.max_action_dim, 1),
    ]
}

/// Milliseconds the products of [`denoise_products`] take through candle's matmul on their own
/// (random operands, each the median of 7 calls after 2), summed over `steps` steps: the
/// denominator of issue 16's "denoise loop ≤ 2× its matrix products".
fn denoise_products_ms(
    cfg: &Pi0Config,
    prefix_len: usize,
    steps: usize,
    dev: &Device,
) -> anyhow::Result<f64> {
    let mut total = 0.0;
    for (m, k, n, count) in denoise_products(cfg, prefix_len) {
        total += gemm::matmul_median_ms(m, k, n, 2, 7, dev)? * count as f64;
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
        SizePreset::Mid => mid_pi0_config(),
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

fn cpu_model() -> Option<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("model name"))?;
    Some(line.split(':').nth(1)?.trim().to_string())
}

fn vggt(b: VggtBench) -> anyhow::Result<()> {
    let cfg = if b.full {
        AggregatorConfig::default()
    } else {
        let dino_depth = b.dino_depth.unwrap_or(b.depth);
        AggregatorConfig::reduced(b.img_size, b.embed_dim, b.heads, dino_depth, b.depth)
    };
    let dev = b.device.open()?;
    let spec = Aggregator::param_spec(&cfg)?;
    // Seeded host weights (the same model on every device), cast and moved.
    let weights = random_tensors(&spec, 0.02, 0, DType::F32, &Device::Cpu)?;
    let model = Aggregator::new(
        &cfg,
        VarBuilder::from_tensors(weights, b.device.dtype, &dev),
    )?;
    let images = Tensor::rand(
        0f32,
        1f32,
        (1, b.views, 3, cfg.img_size, cfg.img_size),
        &dev,
    )?;

    let total = b.warmup + b.runs;
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} runs, {elapsed}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message("vggt aggregator");
    let mut times_ms = Vec::with_capacity(b.runs);
    for i in 0..total {
        dev.synchronize()?;
        let t0 = Instant::now();
        let out = model.forward(&images)?;
        // Touch the result so the whole pass has finished (CPU ops are synchronous anyway).
        touch(out.last())?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if i >= b.warmup {
            times_ms.push(ms);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut sorted = times_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let median = if sorted.is_empty() {
        f64::NAN
    } else if sorted.len() % 2 == 1 {
        sorted[sorted.len() / 2]
    } else {
        (sorted[sorted.len() / 2 - 1] + sorted[sorted.len() / 2]) / 2.0
    };
    let result = json!({
        "benchmark": "vggt_aggregator_forward",
        "device": b.device.device.to_string(),
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": b.device.dtype_name(),
        "config": cfg,
        "parameters": num_params(&spec),
        "batch": 1,
        "views": b.views,
        "tokens_per_view": cfg.patch_start_idx() + cfg.grid() * cfg.grid(),
        "warmup_runs": b.warmup,
        "runs": b.runs,
        "median_ms": median,
        "min_ms": sorted.first(),
        "max_ms": sorted.last(),
        "times_ms": times_ms,
        "peak_rss_bytes": peak_rss_bytes(),
        "candle_features": {"avx": candle_core::utils::with_avx(), "mkl": candle_core::utils::has_mkl()},
    });
    if let Some(dir) = b.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(&result)?;
    std::fs::write(&b.out, format!("{text}\n"))
        .with_context(|| format!("writing {}", b.out.display()))?;
    println!(
        "vggt aggregator: embed {} depth {} heads {} dino depth {} | {} view(s) of {}² | median {:.1} ms over {} runs | peak RSS {:.0} MiB -> {}",
        cfg.embed_dim,
        cfg.depth,
        cfg.num_heads,
        cfg.dino_config()?.depth,
        b.views,
        cfg.img_size,
        median,
        b.runs,
        peak_rss_bytes().unwrap_or(0) as f64 / (1 << 20) as f64,
        b.out.display()
    );
    Ok(())
}

/// The mid StrataVLA: the pi0 bench's mid π0, the VGGT bench's mid aggregator (embed 384,
/// depth 4, 518²), three adapters after layers {1, 3, 5} (D_s 512, 8 heads), router hidden 256.
pub fn mid_strata_spec() -> RandomStrata {
    let pi0 = mid_pi0_config();
    let vggt = AggregatorConfig::reduced(518, 384, 6, 4, 4);
    let mut strata =
        StrataConfig::new(pi0.paligemma.width, pi0.paligemma.depth, 2 * vggt.embed_dim);
    strata.layers = vec![1, 3, 5];
    RandomStrata {
        pi0,
        vggt,
        strata,
        seed: 0,
    }
}

/// Full StrataVLA: π0 with the official config (PaliGemma gemma_2b + SigLIP So400m/14 at 224,
/// gemma_300m expert, chunk 50), the VGGT-1B aggregator, adapters after layers {2, 8, 13}
/// (D_s 512, 8 heads) and the router (hidden 256): the paper's efficiency-table model.
pub fn full_strata_spec() -> RandomStrata {
    let pi0 = Pi0Config::default();
    let vggt = AggregatorConfig::default();
    let strata = StrataConfig::new(pi0.paligemma.width, pi0.paligemma.depth, 2 * vggt.embed_dim);
    RandomStrata {
        pi0,
        vggt,
        strata,
        seed: 0,
    }
}

/// Median, p90 (nearest rank), min, max and mean of a sample, in its unit.
fn summary(xs: &[f64]) -> serde_json::Value {
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    let p90 = (n > 0).then(|| s[((0.9 * n as f64).ceil() as usize).clamp(1, n) - 1]);
    json!({
        "n": n,
        "median": median(&s),
        "p90": p90,
        "min": s.first(),
        "max": s.last(),
        "mean": (n > 0).then(|| s.iter().sum::<f64>() / n as f64),
    })
}

/// GPU memory around the benchmark (`null` fields on the CPU).
#[derive(Default)]
struct MemoryLog {
    entries: Vec<(String, serde_json::Value)>,
}

impl MemoryLog {
    fn snapshot(&mut self, dev: &Device, label: &str) {
        #[cfg(feature = "cuda")]
        if dev.is_cuda() {
            let _ = dev.synchronize();
            self.entries
                .push((label.into(), crate::device::gpu_memory::snapshot(dev)));
            return;
        }
        let _ = dev;
        self.entries.push((
            label.into(),
            json!({"rss_bytes": status_bytes("VmRSS:"), "peak_rss_bytes": peak_rss_bytes()}),
        ));
    }

    /// Restarts the peak counters before a phase.
    fn reset_peak(dev: &Device) {
        #[cfg(feature = "cuda")]
        if dev.is_cuda() {
            crate::device::gpu_memory::reset_peaks(dev);
            return;
        }
        let _ = dev;
        reset_peak_rss();
    }

    /// The peak since [`Self::reset_peak`]: live tensor bytes of the CUDA memory pool, or RSS.
    fn peak(dev: &Device) -> serde_json::Value {
        #[cfg(feature = "cuda")]
        if dev.is_cuda() {
            let _ = dev.synchronize();
            let (used, reserved) = crate::device::gpu_memory::peaks(dev);
            return json!({"pool_used_high_bytes": used, "pool_reserved_high_bytes": reserved});
        }
        let _ = dev;
        json!({"peak_rss_bytes": peak_rss_bytes()})
    }
}

/// How the memory figures are measured, for the JSON.
fn memory_method(dev: &Device) -> &'static str {
    #[cfg(feature = "cuda")]
    if dev.is_cuda() {
        return if crate::device::gpu_memory::pooled(dev) {
            "CUDA: free/used = cuMemGetInfo (whole device, CUDA context, cuBLAS workspace and kernels included); peaks = high-water marks of the device's default stream-ordered memory pool (CU_MEMPOOL_ATTR_USED_MEM_HIGH: bytes of live tensors at the peak; RESERVED_MEM_HIGH: pool reservation), which every candle tensor is allocated from (cuMemAllocAsync), reset before each phase"
        } else {
            "CUDA without memory pools: free/used = cuMemGetInfo snapshots after each phase (no true peak; the pool marks are not meaningful)"
        };
    }
    let _ = dev;
    "CPU: VmRSS / VmHWM from /proc/self/status (peak reset with clear_refs 5 before each phase)"
}

fn strata(b: StrataBench) -> anyhow::Result<()> {
    use crate::demo::{demo_tokens, episode, inputs_for, raw_views, scene};
    use strata_vla::policy::GeometryExpert;
    let full = b.preset == SizePreset::Full;
    if full && !b.random_weights {
        anyhow::bail!(
            "--preset full needs --random-weights (π0 + VGGT-1B drawn on the device; this bench loads no checkpoint)"
        );
    }
    let dev = b.device.open()?;
    let dtype = b.device.dtype;
    let cuda = !dev.is_cpu();
    let runs = b.runs.unwrap_or(if cuda { 20 } else { 3 }).max(1);
    let warmup = b.warmup.unwrap_or(if cuda { 3 } else { 1 });
    let out_path = b.out.clone().unwrap_or_else(|| {
        let suffix = if dtype == DType::F32 {
            String::new()
        } else {
            format!("_{}", b.device.dtype_name())
        };
        PathBuf::from(format!(
            "bench/results/strata_{}_{}{suffix}.json",
            if cuda { "cuda" } else { "cpu" },
            b.preset
        ))
    });
    let spec = if full {
        full_strata_spec()
    } else {
        mid_strata_spec()
    };
    let mut memory = MemoryLog::default();
    memory.snapshot(&dev, "before_build");
    MemoryLog::reset_peak(&dev);
    let t0 = Instant::now();
    // Full size: drawn on the device in `dtype` (4.2 B numbers never pass through the host).
    // Mid: the seeded host weights of earlier runs, cast and moved.
    let source = if full {
        WeightSource::Device
    } else {
        WeightSource::Host
    };
    let mut policy = StrataPolicy::random_on(&spec, source, dtype, &dev)?;
    dev.synchronize()?;
    let build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let build_peak = MemoryLog::peak(&dev);
    memory.snapshot(&dev, "after_build");
    let params = num_params(&Pi0::used_params(&spec.pi0)?)
        + num_params(&Aggregator::param_spec(&spec.vggt)?)
        + spec.strata.num_params();
    eprintln!(
        "strata bench ({}, {}, {}): {:.2} B parameters built in {:.1} s; {warmup} warm-up + {runs} timed runs per row",
        b.preset,
        b.device.device,
        b.device.dtype_name(),
        params as f64 / 1e9,
        build_ms / 1e3
    );

    // Inputs are prepared on the host, as a server receives them; the models move them.
    let host = Device::Cpu;
    let tokens = demo_tokens(spec.pi0.vocab_size);
    let state = Tensor::zeros((1, spec.pi0.max_state_dim), DType::F32, &host)?;
    let noise = Tensor::randn(
        0f32,
        1f32,
        (1, spec.pi0.chunk_size, spec.pi0.max_action_dim),
        &host,
    )?;
    let frames = scene((60, 60), false);
    let inputs = inputs_for(&frames, &spec.pi0, &tokens, &state)?;
    let views = raw_views(&frames);
    let geo_views = vec![views[0].clone(), views[1].clone()];
    let episode_frames = episode();
    let bar = progress(
        7 * (warmup + runs) + episode_frames.len(),
        "strata efficiency table",
    );
    let mut peaks = serde_json::Map::new();
    // Each row: synchronise, time, synchronise again before reading the clock (CUDA kernels run
    // asynchronously; on the CPU both are no-ops), peak memory of the row.
    let mut timed =
        |row: &str, f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<Vec<f64>> {
            MemoryLog::reset_peak(&dev);
            let mut out = Vec::new();
            for i in 0..warmup + runs {
                dev.synchronize()?;
                let t = Instant::now();
                f()?;
                dev.synchronize()?;
                if i >= warmup {
                    out.push(t.elapsed().as_secs_f64() * 1e3);
                }
                bar.inc(1);
            }
            peaks.insert(row.into(), MemoryLog::peak(&dev));
            Ok(out)
        };
    let pi0 = policy.pi0().clone();
    let base = timed("base_pi0", &mut || {
        touch(&pi0.sample_actions(&inputs, &noise, None)?.actions)?;
        Ok(())
    })?;
    let expert = policy.expert().clone();
    let vggt_ms = timed("vggt", &mut || {
        touch(&expert.encode_views(&geo_views)?)?;
        Ok(())
    })?;
    // The aggregator alone, on views already resized to 518² and moved to the device (the
    // row above includes the host-side Pillow-bicubic resize, as a cache miss does).
    let prepared = {
        let p = geo_views
            .iter()
            .map(|v| expert.prepare(&v.unsqueeze(0)?))
            .collect::<strata_models::Result<Vec<_>>>()?;
        Tensor::cat(&p, 1)?.to_device(&dev)?
    };
    let aggregator_ms = timed("vggt_aggregator", &mut || {
        touch(&expert.memory(&prepared)?)?;
        Ok(())
    })?;
    let mut miss_steps = Vec::new();
    let miss = timed("miss", &mut || {
        policy.reset();
        miss_steps.push(policy.step(&inputs, &views, &noise)?.telemetry);
        Ok(())
    })?;
    let mut hit_steps = Vec::new();
    let hit = timed("hit", &mut || {
        hit_steps.push(policy.step(&inputs, &views, &noise)?.telemetry);
        Ok(())
    })?;
    if hit_steps.iter().any(|t| t.route != Route::Hit)
        || miss_steps.iter().any(|t| t.route != Route::Miss)
    {
        anyhow::bail!(
            "the benchmark frames did not route as planned (router gate below tau_route?)"
        );
    }
    // Adapters with precomputed geometry = a timed hit step without router and cache lookup
    // (its stage times are read after device synchronisation).
    let ga_only: Vec<f64> = hit_steps
        .iter()
        .skip(warmup)
        .map(|t| t.latency_ms.vision + t.latency_ms.prefix + t.latency_ms.denoise)
        .collect();
    let stage = |steps: &[strata_vla::policy::StepTelemetry]| {
        let pick = |f: fn(&strata_vla::policy::StageMs) -> f64| {
            summary(
                &steps
                    .iter()
                    .skip(warmup)
                    .map(|t| f(&t.latency_ms))
                    .collect::<Vec<_>>(),
            )
        };
        json!({
            "vision": pick(|l| l.vision), "router": pick(|l| l.router),
            "geometry": pick(|l| l.geometry), "prefix": pick(|l| l.prefix),
            "denoise": pick(|l| l.denoise),
        })
    };
    let (miss_stages, hit_stages) = (stage(&miss_steps), stage(&hit_steps));
    MemoryLog::reset_peak(&dev);
    policy.reset();
    let mut episode_ms = Vec::new();
    let mut routes = Vec::new();
    for frames in &episode_frames {
        let inputs = inputs_for(frames, &spec.pi0, &tokens, &state)?;
        dev.synchronize()?;
        let t = Instant::now();
        let out = policy.step(&inputs, &raw_views(frames), &noise)?;
        dev.synchronize()?;
        episode_ms.push(t.elapsed().as_secs_f64() * 1e3);
        routes.push(out.telemetry.route);
        bar.inc(1);
    }
    peaks.insert("episode".into(), MemoryLog::peak(&dev));
    bar.finish_and_clear();
    memory.snapshot(&dev, "after_bench");
    let st = policy.cache_stats().clone();
    let base_med = median(&base);
    let amortized = episode_ms.iter().sum::<f64>() / episode_ms.len() as f64;
    let p90 = |xs: &[f64]| summary(xs)["p90"].as_f64().unwrap_or(f64::NAN);
    let n_ep = episode_frames.len();
    let rows = [
        (
            "π0 per chunk (prefix + 10 Euler steps)",
            median(&base),
            p90(&base),
        ),
        (
            "π0 + 3 GAs, precomputed geometry",
            median(&ga_only),
            p90(&ga_only),
        ),
        (
            "VGGT alone (2 views, 518²)",
            median(&vggt_ms),
            p90(&vggt_ms),
        ),
        (
            "VGGT aggregator only (views resized, on device)",
            median(&aggregator_ms),
            p90(&aggregator_ms),
        ),
        (
            "cache miss (router + VGGT + GAs + π0)",
            median(&miss),
            p90(&miss),
        ),
        (
            "cache hit (router + dHash + GAs + π0)",
            median(&hit),
            p90(&hit),
        ),
        (
            &*format!("amortized over the {n_ep}-step episode (mean)"),
            amortized,
            p90(&episode_ms),
        ),
    ];
    let mut md =
        String::from("| configuration | median ms | p90 ms | vs π0 |\n|---|---:|---:|---:|\n");
    for (name, ms, p) in &rows {
        md.push_str(&format!(
            "| {name} | {ms:.1} | {p:.1} | {:+.1}% |\n",
            100.0 * (ms / base_med - 1.0)
        ));
    }
    let where_ = if cuda {
        format!(
            "{} ({})",
            b.device.device,
            gpu_name().unwrap_or_else(|| "CUDA".into())
        )
    } else {
        format!("CPU, {} threads", candle_core::utils::get_num_threads())
    };
    md.push_str(&format!(
        "\nEpisode: {} steps, hit rate {:.0}%, write rate {:.0}% (of {} geometry-active steps), skip rate {:.0}%, peak entries {}, resident {:.1} MiB. {where_}, {}, {} preset ({:.2} B parameters), random weights; {runs} timed runs per row after {warmup} warm-up, p90 of the episode row over its steps.\n",
        st.steps, 100.0 * st.hit_rate(), 100.0 * st.write_rate(), st.active_steps, 100.0 * st.skip_rate(), st.peak_entries,
        st.resident_bytes as f64 / (1 << 20) as f64, b.device.dtype_name(), b.preset, params as f64 / 1e9
    ));
    let memory_json: serde_json::Map<String, serde_json::Value> =
        memory.entries.into_iter().collect();
    let result = json!({
        "benchmark": "strata_efficiency",
        "preset": b.preset,
        "device": b.device.device.to_string(),
        "gpu": if cuda { gpu_name() } else { None },
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": b.device.dtype_name(),
        "weights": if full { "random, drawn on the device" } else { "random (seeded, host)" },
        "parameters": params,
        "build_ms": build_ms,
        "pi0": spec.pi0,
        "vggt": spec.vggt,
        "strata": spec.strata,
        "warmup_runs": warmup,
        "runs": runs,
        "timing": "wall clock between device synchronisations (Device::synchronize before starting and before reading the clock); stage times of steps likewise",
        "base_pi0_ms": base,
        "ga_precomputed_ms": ga_only,
        "vggt_ms": vggt_ms,
        "vggt_aggregator_ms": aggregator_ms,
        "miss_ms": miss,
        "hit_ms": hit,
        "miss_stage_ms": miss_stages,
        "hit_stage_ms": hit_stages,
        "episode_step_ms": episode_ms,
        "episode_routes": routes,
        "summary_ms": {
            "base_pi0": summary(&base), "ga_precomputed": summary(&ga_only),
            "vggt": summary(&vggt_ms), "vggt_aggregator": summary(&aggregator_ms),
            "miss": summary(&miss), "hit": summary(&hit), "episode_step": summary(&episode_ms),
        },
        "medians_ms": rows.iter().map(|(n, m, p)| json!({"row": n, "median_ms": m, "p90_ms": p})).collect::<Vec<_>>(),
        "amortized_ms": amortized,
        "cache": st,
        "hit_rate": st.hit_rate(),
        "write_rate": st.write_rate(),
        "skip_rate": st.skip_rate(),
        "memory": {
            "method": memory_method(&dev),
            "snapshots": memory_json,
            "build_peak": build_peak,
            "row_peaks": peaks,
        },
        "peak_rss_bytes": peak_rss_bytes(),
    });
    write_json(&out_path, &result)?;
    let md_path = out_path.with_extension("md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    print!("{md}");
    println!("-> {} and {}", out_path.display(), md_path.display());
    Ok(())
}

/// The GPU's name as `nvidia-smi` reports it (the binary may run where no Rust tooling is).
fn gpu_name() -> Option<String> {
    let out = std::process::Command::new("nvidia-smi")
        .args(["--query-gpu=name", "--format=csv,noheader"])
        .output()
        .ok()?;
    let name = String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()?
        .trim()
        .to_string();
    (!name.is_empty()).then_some(name)
}
