//! `strata bench train`: seconds per update at the mid config (Stage I and II), and dev loss with
//! and without geometry on a geometry-dependent synthetic task.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::bail;
use candle_core::{DType, Device};
use clap::Args;
use strata_train::config::TrainConfig;
use strata_train::data::TrainData;
use strata_train::labels::WeakLabeler;
use strata_train::params::ParamStore;
use strata_train::trainer::{train, CheckpointFiles, RunOptions};
use strata_vla::geometry::GeometryEncoder;

use crate::device::DeviceArgs;

use super::timing::*;

#[derive(Args)]
pub struct TrainBench {
    /// Updates timed per stage at the mid config (after one untimed warm-up update).
    #[arg(long, default_value_t = 3)]
    updates: u64,
    /// Samples per update at the mid config.
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    /// Updates per run of the synthetic geometry comparison (0 skips it).
    #[arg(long, default_value_t = 600)]
    synthetic_updates: u64,
    /// Seeds of the synthetic comparison (each seed: one run with, one without geometry).
    #[arg(long, default_value_t = 2)]
    seeds: u64,
    /// Where to write the JSON result.
    #[arg(long, default_value = "bench/results/train_cpu.json")]
    out: PathBuf,
    /// Where the updates run (training is f32 only).
    #[command(flatten)]
    device: DeviceArgs,
}

/// Seconds per update at the mid config, and the synthetic geometry comparison.
pub fn run_bench(b: TrainBench) -> anyhow::Result<()> {
    let dev = b.device.open_for_training("strata bench train")?;
    let tmp = tempfile::tempdir()?;
    let mut report = serde_json::Map::new();
    report.insert(
        "machine".into(),
        serde_json::json!({"threads": rayon_threads(), "device": b.device.device.to_string(), "dtype": "f32"}),
    );
    report.insert("mid".into(), mid_seconds_per_update(&b, &dev, tmp.path())?);
    if b.synthetic_updates > 0 {
        report.insert(
            "synthetic".into(),
            synthetic_comparison(&b, &dev, tmp.path())?,
        );
    }
    if let Some(dir) = b.out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(
        &b.out,
        serde_json::to_string_pretty(&serde_json::Value::Object(report))?,
    )?;
    println!("wrote {}", b.out.display());
    Ok(())
}

/// π0 mid (SigLIP 384×6 @224, Gemma 512×6, expert 256×6, full vocabulary) with VGGT mid as the
/// geometry expert and three adapters: seconds per update per stage, plain and with gradient
/// checkpointing, and the memory the updates add.
fn mid_seconds_per_update(
    b: &TrainBench,
    dev: &Device,
    tmp: &Path,
) -> anyhow::Result<serde_json::Value> {
    use strata_train::synthetic::{write_dataset, SyntheticSpec};
    let spec = strata_vla::random::RandomStrata::mid();
    let (tensors, vggt_w) = spec.tensors(true)?;
    let store = ParamStore::new_on(tensors, spec.pi0.clone(), spec.strata.clone(), dev)?;
    let agg = strata_models::vggt::Aggregator::new(
        &spec.vggt,
        candle_nn::VarBuilder::from_tensors(vggt_w, DType::F32, dev),
    )?;
    let expert = GeometryEncoder::new(agg);
    let ds = tmp.join("mid_data");
    let size = 224;
    let oracle = write_dataset(
        &ds,
        &SyntheticSpec {
            episodes: 4,
            length: 8,
            size,
            seed: 1,
        },
        16,
    )?;
    drop(oracle);
    let tok = tmp.join("tokenizer.json");
    std::fs::write(
        &tok,
        strata_vla::random::word_level_tokenizer_json(
            strata_train::synthetic::INSTRUCTION,
            spec.pi0.vocab_size,
        )?,
    )?;
    let mut cfg = TrainConfig::preset("tiny")?;
    cfg.batch_size = b.batch_size;
    cfg.data.sampler = strata_data::sampler::SamplerConfig::Uniform(Default::default());
    let data = TrainData::new(
        &ds,
        &cfg.data,
        store.pi0_config(),
        store.strata_config(),
        &tok,
        &expert,
        WeakLabeler::new(None),
    )?;
    // VGGT cost per sample (no gradient), measured once per frame; training memoises it.
    let t = Instant::now();
    let items: Vec<(usize, usize)> = (0..b.batch_size).map(|i| (i % 4, i / 4)).collect();
    data.batch(&items)?;
    let first_batch_s = t.elapsed().as_secs_f64();
    let mut stages = serde_json::Map::new();
    for (stage, name) in [
        (strata_train::params::Stage::One, "stage_1"),
        (strata_train::params::Stage::Two, "stage_2"),
    ] {
        // Plain backward, then with the joint layers checkpointed: time and the memory the
        // updates add on top of what the process held before them (peak RSS − RSS before).
        let mut modes = serde_json::Map::new();
        for (checkpointing, mode) in [(false, "plain"), (true, "gradient_checkpointing")] {
            let before = status_bytes("VmRSS:");
            let peak_reset = reset_peak_rss();
            let secs = time_updates(&store, &data, &cfg, stage, &items, b.updates, checkpointing)?;
            let peak = peak_rss_bytes();
            let added_mib = match (peak_reset, before, peak) {
                (true, Some(b0), Some(p)) => Some(p.saturating_sub(b0) as f64 / (1 << 20) as f64),
                _ => None,
            };
            tracing::info!(
                "mid {name} ({mode}): {:.2} s per update (batch {}), +{:.0} MiB peak",
                median(&secs),
                b.batch_size,
                added_mib.unwrap_or(f64::NAN)
            );
            modes.insert(
                mode.into(),
                serde_json::json!({"seconds_per_update_median": median(&secs), "runs": secs,
                    "peak_rss_added_mib": added_mib}),
            );
        }
        let plain = modes["plain"]["seconds_per_update_median"].clone();
        stages.insert(
            name.into(),
            serde_json::json!({"seconds_per_update_median": plain, "modes": modes,
                "trainable_params": store.trainable(stage).iter().map(|(_, v)| v.elem_count()).sum::<usize>()}),
        );
    }
    Ok(serde_json::json!({
        "config": "pi0 mid (SigLIP 384x6 @224, Gemma 512x6, expert 256x6, vocab 257152, chunk 50) + VGGT mid (embed 384, depth 4, 518px) + adapters {1,3,5} + router",
        "batch_size": b.batch_size,
        "first_batch_seconds_incl_vggt": first_batch_s,
        "note": "updates timed with the geometry memory memoised (VGGT is frozen and runs once per frame)",
        "stages": stages,
    }))
}

/// The geometry-dependent synthetic task: dev loss with adapters (oracle geometry through the
/// GeometryExpert trait) against the same run with geometry disabled, per seed.
fn synthetic_comparison(
    b: &TrainBench,
    dev: &Device,
    tmp: &Path,
) -> anyhow::Result<serde_json::Value> {
    use strata_train::synthetic::{write_dataset, SyntheticSpec};
    let mut rows = Vec::new();
    for seed in 0..b.seeds {
        let root = tmp.join(format!("syn_{seed}"));
        let oracle = write_dataset(
            &root.join("data"),
            &SyntheticSpec {
                episodes: 60,
                length: 12,
                size: 32,
                seed: 100 + seed,
            },
            16,
        )?;
        let mut row = serde_json::Map::new();
        row.insert("seed".into(), seed.into());
        for geometry in [true, false] {
            let store = synthetic_store(seed, dev)?;
            std::fs::write(
                root.join("tokenizer.json"),
                strata_vla::random::word_level_tokenizer_json(
                    strata_train::synthetic::INSTRUCTION,
                    300,
                )?,
            )?;
            let mut cfg = TrainConfig::preset("tiny")?;
            cfg.seed = seed;
            cfg.batch_size = 8;
            cfg.geometry = geometry;
            let n = b.synthetic_updates;
            // Same number of updates either way: with geometry, a short Stage I first.
            cfg.stage1.steps = if geometry { n / 5 } else { 0 };
            cfg.stage1.warmup = 10.min(cfg.stage1.steps);
            cfg.stage2.steps = n - cfg.stage1.steps;
            cfg.stage2.warmup = 20;
            cfg.n_force = n / 10;
            cfg.best_window = n;
            cfg.eval_every = (n / 6).max(1);
            cfg.save_every = n;
            cfg.log_every = 10;
            cfg.data.sampler =
                strata_data::sampler::SamplerConfig::Uniform(strata_data::sampler::UniformConfig {
                    dev_fraction: 0.2,
                    split_seed: seed,
                });
            cfg.data.dev_stride = 3;
            let data = TrainData::new(
                &root.join("data"),
                &cfg.data,
                store.pi0_config(),
                store.strata_config(),
                &root.join("tokenizer.json"),
                &oracle,
                WeakLabeler::new(None),
            )?;
            let label = if geometry {
                "with_geometry"
            } else {
                "geometry_disabled"
            };
            let t = Instant::now();
            let s = train(
                &cfg,
                &store,
                &data,
                &CheckpointFiles {
                    config_json: serde_json::to_string(store.pi0_config())?,
                    tokenizer: root.join("tokenizer.json"),
                    vggt: None,
                },
                &RunOptions {
                    out: root.join(label),
                    progress: tracing::enabled!(tracing::Level::INFO),
                    keep_last: 1,
                    ..RunOptions::default()
                },
            )?;
            let final_dev = s.dev_losses.last().map(|d| d.1);
            tracing::info!(
                "synthetic seed {seed} {label}: final dev loss {final_dev:?}, best {:?}",
                s.best.as_ref().map(|b| b.dev_loss)
            );
            row.insert(
                label.into(),
                serde_json::json!({"dev_losses": s.dev_losses, "best": s.best, "final_dev_loss": final_dev,
                    "seconds": t.elapsed().as_secs_f64()}),
            );
        }
        rows.push(serde_json::Value::Object(row));
    }
    Ok(serde_json::json!({
        "task": "target at image position (u, v) and hidden depth d in [0.5, 2]; 3-dim actions 0.3*(p - g) toward p = (u d, v d, d); the oracle geometry expert gives d as sinusoidal memory tokens",
        "model": "small pi0 (SigLIP 32x2 @42, Gemma 64x3, expert 32x3, chunk 4) + one adapter after layer 0 (D_s 32, 4 heads) + router",
        "updates": b.synthetic_updates,
        "dataset": {"episodes": 60, "length": 12, "image": 32, "dev_fraction": 0.2},
        "runs": rows,
    }))
}

/// The synthetic comparison's model: a small π0 (SigLIP 32×2 at 42 px, Gemma 64×3, expert
/// 32×3, chunk 4, max dims 4) + one adapter after layer 0 + router.
fn synthetic_pi0() -> strata_models::pi0::Pi0Config {
    use strata_models::pi0::{GemmaConfig, Pi0Config};
    let gemma = |width, mlp_dim| GemmaConfig {
        width,
        depth: 3,
        mlp_dim,
        num_heads: 8,
        num_kv_heads: 1,
        head_dim: 8,
    };
    Pi0Config {
        paligemma: gemma(64, 128),
        action_expert: gemma(32, 64),
        vision: strata_models::siglip::SiglipVisionConfig {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_channels: 3,
            image_size: 42,
            patch_size: 14,
            layer_norm_eps: 1e-6,
        },
        vocab_size: 300,
        chunk_size: 4,
        max_state_dim: 4,
        max_action_dim: 4,
        ..Pi0Config::default()
    }
}

fn synthetic_store(seed: u64, dev: &Device) -> anyhow::Result<ParamStore> {
    let cfg = synthetic_pi0();
    let mut strata =
        strata_vla::config::StrataConfig::new(cfg.paligemma.width, cfg.paligemma.depth, 16);
    strata.layers = vec![0];
    strata.adapter.interaction_dim = 32;
    strata.adapter.num_heads = 4;
    strata.router.router_hidden = 16;
    let mut t = strata_models::checkpoint::random_tensors(
        &strata_models::pi0::Pi0::used_params(&cfg)?,
        0.05,
        seed,
        DType::F32,
        &Device::Cpu,
    )?;
    t.extend(strata_vla::random::init_strata_tensors(
        &strata,
        seed + 1,
        true,
    )?);
    Ok(ParamStore::new_on(t, cfg, strata, dev)?)
}

fn time_updates(
    store: &ParamStore,
    data: &TrainData,
    cfg: &TrainConfig,
    stage: strata_train::params::Stage,
    items: &[(usize, usize)],
    updates: u64,
    checkpointing: bool,
) -> anyhow::Result<Vec<f64>> {
    use strata_train::checkpointing::loss_and_grads;
    use strata_train::forward::Gate;
    use strata_train::optim::AdamW;
    let model = store.build(stage)?;
    let mut opt = AdamW::new(store.trainable(stage), cfg.adamw.clone())?;
    let mut flow = strata_models::pi0::FlowMatchingSampler::new(0);
    let lrs = cfg.stage2.lr.scaled(1e-3);
    let mut out = Vec::new();
    for i in 0..=updates {
        let t = Instant::now();
        let batch = data.batch(items)?.to_device(store.device())?;
        let noise = flow.noise(
            &[items.len(), batch.actions.dim(1)?, data.action_dim()],
            store.device(),
        )?;
        let time = flow.time(items.len(), store.device())?;
        let (_, grads) = loss_and_grads(
            &model,
            &batch,
            Gate::Router,
            &noise,
            &time,
            cfg.gate_loss_weight,
            Some(strata_vla::router::HeadDropout {
                p: cfg.router_dropout,
                seed: i,
            }),
            checkpointing,
        )?;
        opt.step(&grads, &lrs)?;
        if i > 0 {
            out.push(t.elapsed().as_secs_f64());
        }
    }
    if out.is_empty() {
        bail!("--updates must be ≥ 1");
    }
    Ok(out)
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
