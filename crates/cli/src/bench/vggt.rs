//! `strata bench vggt`: the VGGT aggregator forward on random views.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use strata_models::checkpoint::{num_params, random_tensors};
use strata_models::vggt::{Aggregator, AggregatorConfig};

use crate::device::DeviceArgs;

use super::timing::*;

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

pub(super) fn run(b: VggtBench) -> anyhow::Result<()> {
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
        VarBuilder::from_tensors(weights, b.device.model_dtype(), &dev),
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
