//! `strata train`, `strata gain` and `strata bench train`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{DType, Device};
use clap::{Args, ValueEnum};
use strata_train::config::TrainConfig;
use strata_train::data::{NoGeometry, TrainData};
use strata_train::labels::{GainTable, WeakLabeler};
use strata_train::learner::{CheckpointFiles, Learner, Pi0Learner};
use strata_train::oft::{OftLearner, OftParamStore};
use strata_train::oft_data::{GripperConvention, OftData};
use strata_train::params::{FreshModules, ParamStore};
use strata_train::trainer::{train_with, RunOptions, Summary};
use strata_vla::depth::{DepthGeometry, DepthGeometryConfig};
use strata_vla::expert::{Expert, ExpertConfig};
use strata_vla::geometry::GeometryEncoder;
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

/// The base policy a run trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TrainBase {
    /// π0: flow matching, π0 checkpoint folders.
    Pi0,
    /// OpenVLA-OFT: L1 regression, OFT checkpoint folders (`config.json` is OpenVLA's).
    Oft,
}

/// How the dataset stores the gripper action, for OFT (π0 trains on it as stored).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum GripperArg {
    /// The environment's signed command (−1 open, +1 close), as openpi's LIBERO datasets and
    /// `strata demo record` store it.
    Signed,
    /// OFT's own [0, 1], 1 = open.
    OftUnit,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Checkpoint to start from: π0 or OpenVLA-OFT (adapters and router are added,
    /// zero-initialised), or a StrataVLA checkpoint of either. Needs `config.json`, the
    /// weights and `tokenizer.json`; OFT folders also load released `.pt` heads.
    #[arg(long, required_unless_present = "print_config")]
    init: Option<PathBuf>,
    /// The base policy; default: what `--init`'s config.json is (π0 without `--init`). Picks
    /// the preset's row (`libero` for OFT is the paper's OFT row).
    #[arg(long, value_enum)]
    base: Option<TrainBase>,
    /// OFT only: how the dataset stores the gripper action (OFT trains on 1 = open, 0 = close).
    #[arg(long, value_enum, default_value_t = GripperArg::Signed)]
    gripper: GripperArg,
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
    /// Backbone layers (zero-based) the fresh Geometry Adapters follow, comma-separated,
    /// instead of the paper's (π0 {2, 8, 13}, OFT {4, 15, 24}, those that exist): for reduced
    /// models that lack them. Only for an INIT without strata_config.json.
    #[arg(long, value_delimiter = ',')]
    adapter_layers: Option<Vec<usize>>,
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
    /// The model to measure (a StrataVLA checkpoint, or π0 / OpenVLA-OFT: adapters then start
    /// at zero).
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
    let path = dir.join(strata_vla::config::STRATA_CONFIG_FILE);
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

/// The base a run trains: `--base`, which must agree with `--init`'s folder, else the folder's.
fn train_base(a: &TrainArgs) -> anyhow::Result<TrainBase> {
    let found = a.init.as_deref().map(|init| {
        if strata_models::oft::is_oft_folder(init) {
            TrainBase::Oft
        } else {
            TrainBase::Pi0
        }
    });
    match (a.base, found) {
        (Some(b), Some(f)) if b != f => bail!(
            "--base {b:?} but {} is {} checkpoint",
            a.init.as_deref().unwrap_or(Path::new("")).display(),
            if f == TrainBase::Oft {
                "an OpenVLA-OFT"
            } else {
                "a π0"
            }
        ),
        (Some(b), _) => Ok(b),
        (None, Some(f)) => Ok(f),
        (None, None) => Ok(TrainBase::Pi0),
    }
}

/// The run's TrainConfig: the base's preset or `--config`, with this command's overrides.
fn resolve_config(a: &TrainArgs, base: TrainBase) -> anyhow::Result<TrainConfig> {
    let mut cfg = match (&a.config, base) {
        (Some(_), _) | (None, TrainBase::Pi0) => load_config(a.preset, a.config.as_deref())?,
        (None, TrainBase::Oft) => TrainConfig::oft_preset(a.preset.name())?,
    };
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
    Ok(cfg)
}

/// The run's geometry expert, what its checkpoints record and the VGGT folder they link; the
/// baseline (geometry disabled) needs no VGGT (a `--pi0-only` / `--base-only` folder has none).
struct RunExpert {
    expert: Box<dyn GeometryExpert>,
    config: ExpertConfig,
    vggt: Option<PathBuf>,
}

fn run_expert(
    a: &TrainArgs,
    init: &Path,
    cfg: &TrainConfig,
    dev: &Device,
) -> anyhow::Result<RunExpert> {
    if !cfg.geometry {
        return Ok(RunExpert {
            expert: Box::new(NoGeometry {
                dim: adapter_geometry_dim(init)?,
            }),
            config: ExpertConfig::Vggt,
            vggt: None,
        });
    }
    let (e, config, vggt) = geometry_expert(
        init,
        a.geometry_expert,
        a.vggt.as_deref(),
        cfg.precision.geometry_expert.dtype(),
        dev,
    )?;
    Ok(RunExpert {
        expert: Box::new(e),
        config,
        vggt,
    })
}

/// How the run makes fresh adapters and router (for an INIT without them).
fn fresh_modules<'a>(a: &'a TrainArgs, cfg: &TrainConfig, expert: &RunExpert) -> FreshModules<'a> {
    FreshModules {
        geometry_dim: expert.expert.dim(),
        seed: cfg.seed,
        layers: a.adapter_layers.as_deref(),
    }
}

pub fn run_train(a: TrainArgs) -> anyhow::Result<()> {
    let base = train_base(&a)?;
    let mut cfg = resolve_config(&a, base)?;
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
    let expert = run_expert(&a, init, &cfg, &dev)?;
    let gains = a.gains.as_deref().map(GainTable::load).transpose()?;
    let labeler = WeakLabeler::new(gains).with_lexicon(cfg.prior_lexicon.clone());
    let tokenizer = init.join("tokenizer.json");
    let opts = RunOptions {
        out: out.clone(),
        resume: a.resume,
        // The bar is an info-level display: `-q` hides it.
        progress: tracing::enabled!(tracing::Level::INFO),
        stop_after: None,
        keep_last: a.keep_last,
    };
    let fresh = fresh_modules(&a, &cfg, &expert);
    let files = |config_json| CheckpointFiles {
        config_json,
        tokenizer: tokenizer.clone(),
        vggt: expert.vggt.clone(),
    };
    let summary = match base {
        TrainBase::Pi0 => {
            let (mut store, config_json) = ParamStore::from_checkpoint_fresh(init, fresh, &dev)?;
            store.set_geometry_expert(expert.config.clone());
            let data = TrainData::new(
                dataset,
                &cfg.data,
                store.pi0_config(),
                store.strata_config(),
                &tokenizer,
                expert.expert.as_ref(),
                labeler,
            )?;
            let files = files(config_json);
            let learner = Pi0Learner {
                store: &store,
                data: &data,
                files: Some(&files),
            };
            train_logged(&a, &cfg, "π0", &learner, &opts)?
        }
        TrainBase::Oft => {
            let (mut store, config_json) = OftParamStore::from_checkpoint(init, fresh, &dev)?;
            store.set_geometry_expert(expert.config.clone());
            let gripper = match a.gripper {
                GripperArg::Signed => GripperConvention::Signed,
                GripperArg::OftUnit => GripperConvention::OftUnit,
            };
            let data = OftData::new(
                dataset,
                &cfg.data,
                store.oft_config(),
                store.strata_config(),
                &tokenizer,
                expert.expert.as_ref(),
                labeler,
                gripper,
            )?;
            let files = files(config_json);
            let learner = OftLearner {
                store: &store,
                data: &data,
                files: Some(&files),
            };
            train_logged(&a, &cfg, "OpenVLA-OFT", &learner, &opts)?
        }
    };
    print_summary(&summary, out)
}

/// Logs what the run trains on, then trains it.
fn train_logged<L: Learner>(
    a: &TrainArgs,
    cfg: &TrainConfig,
    base: &str,
    learner: &L,
    opts: &RunOptions,
) -> anyhow::Result<Summary> {
    let ep = learner.episodes();
    let (ds, sampler) = (ep.dataset(), ep.sampler());
    tracing::info!(
        "training {base} on {} ({} episodes, {} frames; {} train / {} dev episodes), {} + {} updates on {}",
        ds.root().display(),
        ds.num_episodes(),
        ds.num_frames(),
        sampler.train_episodes().len(),
        sampler.dev_episodes().len(),
        cfg.stage1.steps,
        cfg.stage2.steps,
        a.device.device
    );
    Ok(train_with(cfg, learner, opts)?)
}

fn print_summary(summary: &Summary, out: &Path) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(summary)?);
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
    let oft = strata_models::oft::is_oft_folder(&a.checkpoint);
    let cfg = match (&a.config, oft) {
        (None, true) => TrainConfig::oft_preset(a.preset.name())?,
        _ => load_config(a.preset, a.config.as_deref())?,
    };
    let (expert, _, _) = geometry_expert(&a.checkpoint, None, a.vggt.as_deref(), DType::F32, &dev)?;
    let tokenizer = a.checkpoint.join("tokenizer.json");
    let labeler = WeakLabeler::new(None);
    let fresh = FreshModules {
        geometry_dim: expert.dim(),
        seed: cfg.seed,
        layers: None,
    };
    let table = if oft {
        let (store, _) = OftParamStore::from_checkpoint(&a.checkpoint, fresh, &dev)?;
        let data = OftData::new(
            &a.dataset,
            &cfg.data,
            store.oft_config(),
            store.strata_config(),
            &tokenizer,
            &expert,
            labeler,
            GripperConvention::Signed,
        )?;
        let learner = OftLearner {
            store: &store,
            data: &data,
            files: None,
        };
        gains_of(&a, &learner, cfg.seed)?
    } else {
        let (store, _) = ParamStore::from_checkpoint_fresh(&a.checkpoint, fresh, &dev)?;
        let data = TrainData::new(
            &a.dataset,
            &cfg.data,
            store.pi0_config(),
            store.strata_config(),
            &tokenizer,
            &expert,
            labeler,
        )?;
        let learner = Pi0Learner {
            store: &store,
            data: &data,
            files: None,
        };
        gains_of(&a, &learner, cfg.seed)?
    };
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

/// g_k of `learner` on its dev split, logged.
fn gains_of<L: Learner>(a: &GainArgs, learner: &L, seed: u64) -> anyhow::Result<GainTable> {
    tracing::info!(
        "measuring g_k on {} dev samples of {} on {}",
        learner.episodes().dev_items()?.len(),
        a.dataset.display(),
        a.device.device
    );
    Ok(strata_train::gain::measure_gains(
        learner,
        a.batch_size,
        seed,
    )?)
}
