//! `strata bench …`: timings written as JSON (never timed assertions in tests).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use strata_models::checkpoint::{num_params, random_tensors, Checkpoint};
use strata_models::pi0::{GemmaConfig, Pi0, Pi0Config, Pi0Inputs};
use strata_models::siglip::SiglipVisionConfig;
use strata_models::vggt::{Aggregator, AggregatorConfig};
use strata_vla::policy::RandomStrata;
use strata_vla::{GeometryEncoder, Route, StrataConfig, StrataPolicy};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time the VGGT aggregator forward (random weights, random views) on the CPU.
    Vggt(VggtBench),
    /// Time π0's prefix pass and 10-step denoise, loading weights from a memory-mapped
    /// safetensors file, and report peak RSS relative to the weight bytes.
    Pi0(Pi0Bench),
    /// The paper's efficiency table on the mid configs: base π0, π0 + adapters with
    /// precomputed geometry, VGGT, cache miss, cache hit, amortized over an episode.
    Strata(StrataBench),
}

#[derive(Args)]
pub struct StrataBench {
    /// Timed runs per row (the median is reported).
    #[arg(long, default_value_t = 3)]
    runs: usize,
    /// Where to write the JSON result (a markdown table is written beside it, `.md`).
    #[arg(long, default_value = "bench/results/strata_cpu_mid.json")]
    out: PathBuf,
}

#[derive(Args)]
pub struct Pi0Bench {
    /// Model size: `mid` (SigLIP 384×6 layers, Gemma 512×6, expert 256×6, full vocabulary) or
    /// `full` (π0: So400m + gemma_2b + gemma_300m).
    #[arg(long, default_value = "mid")]
    preset: String,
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
    /// Where to write the JSON result.
    #[arg(long, default_value = "bench/results/pi0_cpu_mid.json")]
    out: PathBuf,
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
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Vggt(b) => vggt(b),
        BenchCommand::Pi0(b) => pi0(b),
        BenchCommand::Strata(b) => strata(b),
    }
}

/// A `/proc/self/status` memory field (`VmHWM`: peak resident, `VmRSS`: current), in bytes.
fn status_bytes(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Peak resident memory of this process, in bytes.
fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// Restarts the peak-RSS counter (Linux `clear_refs` 5), so a phase can be measured alone.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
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
    let dev = Device::Cpu;
    // Weights come from a safetensors file either way, so loading is measured as users load.
    let tmp = tempfile::tempdir()?;
    let (dir, cfg) = match &b.checkpoint {
        Some(dir) => {
            let text = std::fs::read_to_string(dir.join("config.json"))
                .with_context(|| format!("reading {}/config.json", dir.display()))?;
            (dir.clone(), Pi0Config::from_config_json(&text)?)
        }
        None => {
            let cfg = match b.preset.as_str() {
                "mid" => mid_pi0_config(),
                "full" => Pi0Config::default(),
                other => anyhow::bail!("unknown preset {other:?} (mid, full)"),
            };
            let spec = Pi0::used_params(&cfg)?;
            let weights = random_tensors(&spec, 0.02, 0, DType::F32, &dev)?;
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
    let model = Pi0::from_checkpoint(&cfg, &ckpt, DType::F32, &dev)?;
    drop(ckpt);
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let peak_after_load = peak_rss_bytes();

    let s = cfg.vision.image_size;
    let inputs = Pi0Inputs {
        images: (0..b.cameras)
            .map(|_| Tensor::rand(-1f32, 1f32, (1, 3, s, s), &dev))
            .collect::<candle_core::Result<_>>()?,
        image_masks: (0..b.cameras)
            .map(|_| Tensor::ones(1, DType::U8, &dev))
            .collect::<candle_core::Result<_>>()?,
        lang_tokens: Tensor::zeros((1, b.tokens), DType::U32, &dev)?,
        lang_masks: Tensor::ones((1, b.tokens), DType::U8, &dev)?,
        state: Tensor::rand(-1f32, 1f32, (1, cfg.max_state_dim), &dev)?,
    };
    let noise = Tensor::randn(0f32, 1f32, (1, cfg.chunk_size, cfg.max_action_dim), &dev)?;

    let total = b.warmup + b.runs;
    let bar = progress(total, "pi0 prefix + denoise");
    let (mut prefix_ms, mut denoise_ms) = (Vec::new(), Vec::new());
    let dt = -1.0f64 / b.steps as f64;
    for i in 0..total {
        let t0 = Instant::now();
        let (cache, pad) = model.prefix_cache(&inputs)?;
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
    let base = rss_before.unwrap_or(0);
    let ratio = |p: Option<u64>| p.map(|p| p.saturating_sub(base) as f64 / weight_bytes as f64);
    let result = json!({
        "benchmark": "pi0_prefix_and_denoise",
        "device": "cpu",
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": "f32",
        "preset": if b.checkpoint.is_some() { "checkpoint" } else { b.preset.as_str() },
        "config": cfg,
        "cameras": b.cameras,
        "language_tokens": b.tokens,
        "euler_steps": b.steps,
        "prefix_tokens": b.cameras * cfg.vision.num_patches() + b.tokens,
        "warmup_runs": b.warmup,
        "runs": b.runs,
        "prefix_median_ms": median(&prefix_ms),
        "denoise_median_ms": median(&denoise_ms),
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
    write_json(&b.out, &result)?;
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
        b.out.display()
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
    let dev = Device::Cpu;
    let spec = Aggregator::param_spec(&cfg)?;
    let weights = random_tensors(&spec, 0.02, 0, DType::F32, &dev)?;
    let model = Aggregator::new(&cfg, VarBuilder::from_tensors(weights, DType::F32, &dev))?;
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
        let t0 = Instant::now();
        let out = model.forward(&images)?;
        // Touch the result so the whole pass has finished (CPU ops are synchronous anyway).
        out.last().sum_all()?.to_scalar::<f32>()?;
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
        "device": "cpu",
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": "f32",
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

fn strata(b: StrataBench) -> anyhow::Result<()> {
    use crate::demo::{demo_tokens, episode, inputs_for, raw_views, scene};
    use strata_vla::policy::GeometryExpert;
    let spec = mid_strata_spec();
    let mut policy = StrataPolicy::random(&spec)?;
    let dev = Device::Cpu;
    let tokens = demo_tokens(spec.pi0.vocab_size);
    let state = Tensor::zeros((1, spec.pi0.max_state_dim), DType::F32, &dev)?;
    let noise = Tensor::randn(
        0f32,
        1f32,
        (1, spec.pi0.chunk_size, spec.pi0.max_action_dim),
        &dev,
    )?;
    let frames = scene((60, 60), false);
    let inputs = inputs_for(&frames, &spec.pi0, &tokens, &state)?;
    let views = raw_views(&frames);
    let geo_views = vec![views[0].clone(), views[1].clone()];
    let runs = b.runs.max(1);
    let bar = progress(6 * (runs + 1) + 16, "strata efficiency table");
    let timed = |f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<Vec<f64>> {
        let mut out = Vec::new();
        for i in 0..=runs {
            let t = Instant::now();
            f()?;
            if i > 0 {
                out.push(t.elapsed().as_secs_f64() * 1e3);
            }
            bar.inc(1);
        }
        Ok(out)
    };
    let pi0 = policy.pi0().clone();
    let base = timed(&mut || {
        pi0.sample_actions(&inputs, &noise, None)?
            .actions
            .sum_all()?
            .to_scalar::<f32>()?;
        Ok(())
    })?;
    let expert = GeometryEncoder::new(Aggregator::new(&spec.vggt, {
        let w = random_tensors(
            &Aggregator::param_spec(&spec.vggt)?,
            0.02,
            1,
            DType::F32,
            &dev,
        )?;
        candle_nn::VarBuilder::from_tensors(w, DType::F32, &dev)
    })?);
    let vggt_ms = timed(&mut || {
        expert
            .encode_views(&geo_views)?
            .sum_all()?
            .to_scalar::<f32>()?;
        Ok(())
    })?;
    let mut miss_steps = Vec::new();
    let miss = timed(&mut || {
        policy.reset();
        miss_steps.push(policy.step(&inputs, &views, &noise)?.telemetry);
        Ok(())
    })?;
    let mut hit_steps = Vec::new();
    let hit = timed(&mut || {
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
    // Adapters with precomputed geometry = a hit step without router and cache lookup.
    let ga_only: Vec<f64> = hit_steps
        .iter()
        .skip(1)
        .map(|t| t.latency_ms.vision + t.latency_ms.prefix + t.latency_ms.denoise)
        .collect();
    policy.reset();
    let mut episode_ms = Vec::new();
    let mut routes = Vec::new();
    for frames in episode() {
        let inputs = inputs_for(&frames, &spec.pi0, &tokens, &state)?;
        let t = Instant::now();
        let out = policy.step(&inputs, &raw_views(&frames), &noise)?;
        episode_ms.push(t.elapsed().as_secs_f64() * 1e3);
        routes.push(out.telemetry.route);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let st = policy.cache_stats().clone();
    let base_med = median(&base);
    let amortized = episode_ms.iter().sum::<f64>() / episode_ms.len() as f64;
    let rows = [
        ("π0 per chunk (prefix + 10 Euler steps)", median(&base)),
        ("π0 + 3 GAs, precomputed geometry", median(&ga_only)),
        ("VGGT alone (2 views, 518²)", median(&vggt_ms)),
        ("cache miss (router + VGGT + GAs + π0)", median(&miss)),
        ("cache hit (router + dHash + GAs + π0)", median(&hit)),
        ("amortized over the 16-step episode", amortized),
    ];
    let mut md = String::from("| configuration | median ms | vs π0 |\n|---|---:|---:|\n");
    for (name, ms) in &rows {
        md.push_str(&format!(
            "| {name} | {ms:.0} | {:+.1}% |\n",
            100.0 * (ms / base_med - 1.0)
        ));
    }
    md.push_str(&format!(
        "\nEpisode: {} steps, hit rate {:.0}%, write rate {:.0}% (of {} geometry-active steps), skip rate {:.0}%, peak entries {}, resident {:.1} MiB. CPU, {} threads, f32, random weights.\n",
        st.steps, 100.0 * st.hit_rate(), 100.0 * st.write_rate(), st.active_steps, 100.0 * st.skip_rate(), st.peak_entries,
        st.resident_bytes as f64 / (1 << 20) as f64, candle_core::utils::get_num_threads()
    ));
    let result = json!({
        "benchmark": "strata_efficiency",
        "device": "cpu",
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": "f32",
        "pi0": spec.pi0,
        "vggt": spec.vggt,
        "strata": spec.strata,
        "runs": runs,
        "base_pi0_ms": base,
        "ga_precomputed_ms": ga_only,
        "vggt_ms": vggt_ms,
        "miss_ms": miss,
        "hit_ms": hit,
        "episode_step_ms": episode_ms,
        "episode_routes": routes,
        "medians_ms": rows.iter().map(|(n, m)| json!({"row": n, "median_ms": m})).collect::<Vec<_>>(),
        "cache": st,
        "hit_rate": st.hit_rate(),
        "write_rate": st.write_rate(),
        "skip_rate": st.skip_rate(),
        "peak_rss_bytes": peak_rss_bytes(),
    });
    write_json(&b.out, &result)?;
    let md_path = b.out.with_extension("md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    print!("{md}");
    println!("-> {} and {}", b.out.display(), md_path.display());
    Ok(())
}
