//! `strata train`, `strata gain` and `strata bench train`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device};
use clap::{Args, ValueEnum};
use strata_train::config::TrainConfig;
use strata_train::data::{NoGeometry, TrainData};
use strata_train::labels::{GainTable, WeakLabeler};
use strata_train::params::ParamStore;
use strata_train::trainer::{train, CheckpointFiles, RunOptions};
use strata_vla::depth::{DepthGeometry, DepthGeometryConfig};
use strata_vla::geometry::GeometryEncoder;
use strata_vla::policy::{Expert, ExpertConfig};
use strata_vla::GeometryExpert;

use crate::device::DeviceArgs;

/// `TrainConfig::preset` names (crates/train/src/config.rs has the numbers).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TrainPreset {
    /// The paper's LIBERO / π0 row: batch 128, 8K Stage I + 72K Stage II updates, suite mixture.
    Libero,
    /// SimplerEnv / π0: batch 128, 7K + 63K updates, instruction-temperature sampling.
    Simplerenv,
    /// Real world / π0: batch 64, 3K + 27K updates, N_force 300, category–scene sampling.
    #[value(name = "real_world", alias = "real-world")]
    RealWorld,
    /// Smoke runs: batch 2, 6 + 6 updates.
    Tiny,
}

impl TrainPreset {
    pub fn name(self) -> &'static str {
        match self {
            TrainPreset::Libero => "libero",
            TrainPreset::Simplerenv => "simplerenv",
            TrainPreset::RealWorld => "real_world",
            TrainPreset::Tiny => "tiny",
        }
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// Checkpoint to start from: π0 (adapters and router are added, zero-initialised) or a
    /// StrataVLA checkpoint. Needs `config.json`, the weights and `tokenizer.json`.
    #[arg(long, required_unless_present = "print_config")]
    init: Option<PathBuf>,
    /// LeRobot dataset (v3.0 or v2.1) folder.
    #[arg(long, required_unless_present = "print_config")]
    dataset: Option<PathBuf>,
    /// Run folder (metrics.jsonl, loss.svg, checkpoints/, best/, summary.json).
    #[arg(long, required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// Print the resolved config as JSON (the form `--config` reads: the preset or `--config`
    /// with this command's overrides) and exit.
    #[arg(long)]
    print_config: bool,
    /// Training preset; `--config` replaces it.
    #[arg(long, value_enum, default_value_t = TrainPreset::Libero)]
    preset: TrainPreset,
    /// A full TrainConfig as JSON (see `config.json` in any run folder).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the run in `--out` from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    /// `strata gain`'s table: weak gate labels from measured geometry gains.
    #[arg(long)]
    gains: Option<PathBuf>,
    /// VGGT checkpoint for the geometry memory (default: INIT/vggt).
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// Where the geometry memory comes from: `vggt`, or `depth`, the privileged depth expert
    /// of the simulator (the dataset's `observation.depth.*` features; issue 15 §2). Default:
    /// what INIT's strata_config.json names, else vggt.
    #[arg(long, value_enum)]
    geometry_expert: Option<ExpertKind>,
    /// Stage I updates (adapters + router), instead of the config's.
    #[arg(long)]
    stage1_steps: Option<u64>,
    /// Stage II updates (everything except VGGT), instead of the config's.
    #[arg(long)]
    stage2_steps: Option<u64>,
    /// Samples per update, instead of the config's.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Seed of sampling, flow noise and times and fresh adapters, instead of the config's.
    #[arg(long)]
    seed: Option<u64>,
    /// Geometry disabled (no adapters, router untrained): the baseline run. Implies no Stage I.
    #[arg(long)]
    no_geometry: bool,
    /// Recompute the joint-attention layers in the backward pass (`true`/`false`), instead of
    /// the config's `gradient_checkpointing`.
    #[arg(long)]
    gradient_checkpointing: Option<bool>,
    /// Step folders kept besides best/.
    #[arg(long, default_value_t = 2)]
    keep_last: usize,
    /// Robot profile (`libero` or a JSON file, as `strata serve --profile`): its
    /// `delta_action_dims` sets `data.delta_action_dims` (delta-action targets).
    #[arg(long)]
    profile: Option<String>,
    /// Where the model, the geometry expert and the updates run (training is f32 only).
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Args)]
pub struct GainArgs {
    /// The model to measure (StrataVLA checkpoint, or π0: adapters then start at zero).
    #[arg(long)]
    checkpoint: PathBuf,
    /// LeRobot dataset (v3.0 or v2.1) folder; g_k is measured on its dev episodes.
    #[arg(long)]
    dataset: PathBuf,
    /// Output table (the trainer's `--gains`).
    #[arg(long)]
    out: PathBuf,
    /// Data settings (sampler and dev split) from a TrainConfig JSON; default: the preset's.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training preset whose data settings apply without `--config`.
    #[arg(long, value_enum, default_value_t = TrainPreset::Libero)]
    preset: TrainPreset,
    /// VGGT checkpoint for the geometry memory (default: CHECKPOINT/vggt).
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// Dev samples per forward pass.
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    /// Where the model and the geometry expert run (f32 only).
    #[command(flatten)]
    device: DeviceArgs,
}

fn load_config(preset: TrainPreset, file: Option<&Path>) -> anyhow::Result<TrainConfig> {
    Ok(match file {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("{}", p.display()))?
        }
        None => TrainConfig::preset(preset.name())?,
    })
}

/// The adapters' memory width: a StrataVLA checkpoint's, else VGGT-1B's 2,048 (fresh adapters).
fn adapter_geometry_dim(init: &Path) -> anyhow::Result<usize> {
    Ok(strata_config_in(init)?.map_or(2048, |c| c.adapter.geometry_dim))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ExpertKind {
    Vggt,
    Depth,
}

/// Memory width of the depth expert when INIT has no adapters yet (VGGT-1B's 2048 would make
/// the adapters' key/value projections the largest matrices of a small π0).
pub(crate) const DEPTH_DEFAULT_DIM: usize = 256;

/// The `strata_config.json` of checkpoint folder `dir`, if it has one.
pub(crate) fn strata_config_in(dir: &Path) -> anyhow::Result<Option<strata_vla::StrataConfig>> {
    let path = dir.join(strata_vla::policy::STRATA_CONFIG_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Some(
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?,
    ))
}

/// The geometry expert a run from `init` trains with (`kind`, else what INIT names, else
/// VGGT), what its checkpoints record, and the VGGT folder they link.
fn geometry_expert(
    init: &Path,
    kind: Option<ExpertKind>,
    vggt: Option<&Path>,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<(Expert, ExpertConfig, Option<PathBuf>)> {
    let init_cfg = strata_config_in(init)?;
    let recorded = init_cfg.as_ref().map(|c| &c.geometry_expert);
    let kind = kind.unwrap_or(match recorded {
        Some(ExpertConfig::Depth(_)) => ExpertKind::Depth,
        _ => ExpertKind::Vggt,
    });
    match kind {
        ExpertKind::Vggt => {
            let (e, path) = vggt_expert(init, vggt, dtype, dev)?;
            Ok((Expert::Vggt(Box::new(e)), ExpertConfig::Vggt, Some(path)))
        }
        ExpertKind::Depth => {
            let cfg = match (recorded, &init_cfg) {
                (Some(ExpertConfig::Depth(d)), _) => d.clone(),
                (_, Some(c)) => DepthGeometryConfig::new(c.adapter.geometry_dim),
                (_, None) => DepthGeometryConfig::new(DEPTH_DEFAULT_DIM),
            };
            let e = DepthGeometry::new(cfg.clone())?;
            Ok((Expert::Depth(e), ExpertConfig::Depth(cfg), None))
        }
    }
}

/// The VGGT geometry expert from `vggt` (default `init/vggt`), in `dtype`.
fn vggt_expert(
    init: &Path,
    vggt: Option<&Path>,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<(GeometryEncoder, PathBuf)> {
    let path = vggt
        .map(Path::to_path_buf)
        .unwrap_or_else(|| init.join("vggt"));
    let agg = strata_models::vggt::Aggregator::from_pretrained(&path, dtype, dev)
        .with_context(|| format!("loading the VGGT geometry checkpoint {}", path.display()))?;
    Ok((GeometryEncoder::new(agg), path))
}

pub fn run_train(a: TrainArgs) -> anyhow::Result<()> {
    let mut cfg = load_config(a.preset, a.config.as_deref())?;
    if let Some(n) = a.stage1_steps {
        cfg.stage1.steps = n;
    }
    if let Some(n) = a.stage2_steps {
        cfg.stage2.steps = n;
    }
    if let Some(b) = a.batch_size {
        cfg.batch_size = b;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(on) = a.gradient_checkpointing {
        cfg.gradient_checkpointing = on;
    }
    if a.no_geometry {
        cfg.geometry = false;
        cfg.stage1.steps = 0;
    }
    if let Some(p) = &a.profile {
        cfg.data.delta_action_dims = strata_serve::server::RobotProfile::load(p)?.delta_action_dims;
    }
    cfg.validate()?;
    if a.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let (Some(init), Some(dataset), Some(out)) = (&a.init, &a.dataset, &a.out) else {
        bail!("--init, --dataset and --out are required (without --print-config)");
    };
    let dev = a.device.open_for_training("strata train")?;
    let (precision, note) = cfg.precision.on_device(&dev);
    if let Some(note) = note {
        eprintln!("warning: {note}");
    }
    // The run folder's config.json records what runs.
    cfg.precision = precision;
    // The baseline needs no VGGT (a `--pi0-only` checkpoint has none) and writes plain π0
    // checkpoints.
    let (trained, no_geometry);
    let (expert, expert_cfg, vggt_path): (&dyn GeometryExpert, _, _) = if cfg.geometry {
        let (e, ecfg, path) = geometry_expert(
            init,
            a.geometry_expert,
            a.vggt.as_deref(),
            cfg.precision.geometry_expert.dtype(),
            &dev,
        )?;
        trained = e;
        (&trained, ecfg, path)
    } else {
        no_geometry = NoGeometry {
            dim: adapter_geometry_dim(init)?,
        };
        (&no_geometry, ExpertConfig::Vggt, None)
    };
    let (mut store, pi0_config) =
        ParamStore::from_checkpoint_on(init, expert.dim(), cfg.seed, &dev)?;
    store.set_geometry_expert(expert_cfg);
    let gains = a.gains.as_deref().map(GainTable::load).transpose()?;
    let tokenizer = init.join("tokenizer.json");
    let data = TrainData::new(
        dataset,
        &cfg.data,
        store.pi0_config(),
        store.strata_config(),
        &tokenizer,
        expert,
        WeakLabeler::new(gains).with_lexicon(cfg.prior_lexicon.clone()),
    )?;
    tracing::info!(
        "training on {} ({} episodes, {} frames; {} train / {} dev episodes), {} + {} updates on {}",
        dataset.display(),
        data.dataset().num_episodes(),
        data.dataset().num_frames(),
        data.sampler().train_episodes().len(),
        data.sampler().dev_episodes().len(),
        cfg.stage1.steps,
        cfg.stage2.steps,
        a.device.device
    );
    let summary = train(
        &cfg,
        &store,
        &data,
        &CheckpointFiles {
            pi0_config,
            tokenizer,
            vggt: vggt_path,
        },
        &RunOptions {
            out: out.clone(),
            resume: a.resume,
            // The bar is an info-level display: `-q` hides it.
            progress: tracing::enabled!(tracing::Level::INFO),
            stop_after: None,
            keep_last: a.keep_last,
        },
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    println!(
        "run folder {}: metrics.jsonl, loss.svg, latest checkpoint in latest.json{}",
        out.display(),
        if summary.best.is_some() {
            ", best dev checkpoint in best/"
        } else {
            ""
        }
    );
    Ok(())
}

pub fn run_gain(a: GainArgs) -> anyhow::Result<()> {
    let dev = a.device.open_for_training("strata gain")?;
    let cfg = load_config(a.preset, a.config.as_deref())?;
    let (expert, _, _) = geometry_expert(&a.checkpoint, None, a.vggt.as_deref(), DType::F32, &dev)?;
    let (store, _) = ParamStore::from_checkpoint_on(&a.checkpoint, expert.dim(), cfg.seed, &dev)?;
    let data = TrainData::new(
        &a.dataset,
        &cfg.data,
        store.pi0_config(),
        store.strata_config(),
        &a.checkpoint.join("tokenizer.json"),
        &expert,
        WeakLabeler::new(None),
    )?;
    tracing::info!(
        "measuring g_k on {} dev samples of {} on {}",
        data.dev_items()?.len(),
        a.dataset.display(),
        a.device.device
    );
    let table = strata_train::gain::compute_gains(&store, &data, a.batch_size, cfg.seed)?;
    strata_train::io::write_json_atomic(&a.out, &table)?;
    println!("| task | L_base | L_geo | g_k | samples |\n|---|---:|---:|---:|---:|");
    for (task, g) in &table.tasks {
        println!(
            "| {task} | {:.5} | {:.5} | {:+.4} | {} |",
            g.l_base, g.l_geo, g.gain, g.samples
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}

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
    use strata_train::synthetic::{write_dataset, SyntheticSpec};
    let dev = b.device.open_for_training("strata bench train")?;
    let tmp = tempfile::tempdir()?;
    let mut report = serde_json::Map::new();
    report.insert(
        "machine".into(),
        serde_json::json!({"threads": rayon_threads(), "device": b.device.device.to_string(), "dtype": "f32"}),
    );

    // 1. Mid config: π0 mid (SigLIP 384×6 @224, Gemma 512×6, expert 256×6, full vocabulary),
    //    VGGT mid as the geometry expert, three adapters; seconds per update per stage.
    let spec = crate::bench::mid_strata_spec();
    let (tensors, vggt_w) = spec.tensors(true)?;
    let store = ParamStore::new_on(tensors, spec.pi0.clone(), spec.strata.clone(), &dev)?;
    let agg = strata_models::vggt::Aggregator::new(
        &spec.vggt,
        candle_nn::VarBuilder::from_tensors(vggt_w, DType::F32, &dev),
    )?;
    let expert = GeometryEncoder::new(agg);
    let ds = tmp.path().join("mid_data");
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
    let tok = tmp.path().join("tokenizer.json");
    std::fs::write(
        &tok,
        strata_models::processing::word_level_tokenizer_json(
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
            let before = crate::bench::status_bytes("VmRSS:");
            let peak_reset = crate::bench::reset_peak_rss();
            let secs = time_updates(&store, &data, &cfg, stage, &items, b.updates, checkpointing)?;
            let peak = crate::bench::peak_rss_bytes();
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
    report.insert(
        "mid".into(),
        serde_json::json!({
            "config": "pi0 mid (SigLIP 384x6 @224, Gemma 512x6, expert 256x6, vocab 257152, chunk 50) + VGGT mid (embed 384, depth 4, 518px) + adapters {1,3,5} + router",
            "batch_size": b.batch_size,
            "first_batch_seconds_incl_vggt": first_batch_s,
            "note": "updates timed with the geometry memory memoised (VGGT is frozen and runs once per frame)",
            "stages": stages,
        }),
    );

    // 2. The geometry-dependent synthetic task: dev loss with adapters (oracle geometry through
    //    the GeometryExpert trait) against the same run with geometry disabled.
    if b.synthetic_updates > 0 {
        let mut rows = Vec::new();
        for seed in 0..b.seeds {
            let root = tmp.path().join(format!("syn_{seed}"));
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
                let store = synthetic_store(seed, &dev)?;
                std::fs::write(
                    root.join("tokenizer.json"),
                    strata_models::processing::word_level_tokenizer_json(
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
                cfg.data.sampler = strata_data::sampler::SamplerConfig::Uniform(
                    strata_data::sampler::UniformConfig {
                        dev_fraction: 0.2,
                        split_seed: seed,
                    },
                );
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
                        pi0_config: serde_json::to_string(store.pi0_config())?,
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
        report.insert(
            "synthetic".into(),
            serde_json::json!({
                "task": "target at image position (u, v) and hidden depth d in [0.5, 2]; 3-dim actions 0.3*(p - g) toward p = (u d, v d, d); the oracle geometry expert gives d as sinusoidal memory tokens",
                "model": "small pi0 (SigLIP 32x2 @42, Gemma 64x3, expert 32x3, chunk 4) + one adapter after layer 0 (D_s 32, 4 heads) + router",
                "updates": b.synthetic_updates,
                "dataset": {"episodes": 60, "length": 12, "image": 32, "dev_fraction": 0.2},
                "runs": rows,
            }),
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
        strata_vla::policy::StrataConfig::new(cfg.paligemma.width, cfg.paligemma.depth, 16);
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
    t.extend(strata_vla::policy::init_strata_tensors(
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

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
