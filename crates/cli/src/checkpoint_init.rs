//! `strata checkpoint init --preset NAME DIR`: a complete random-weight StrataVLA checkpoint
//! folder, so serving, evaluation and benchmarks can be tried without downloading weights.
//!
//! Layout (what `StrataPolicy::from_pretrained(DIR, DIR/vggt)` and the processing pipeline read):
//! `model.safetensors` (π0 + `geometry_adapters.*` + `geometry_router.*`), `config.json` (π0),
//! `strata_config.json`, `norm_stats.json` (openpi format; identity statistics), `tokenizer.json`
//! (a word-level tokenizer over LIBERO's instruction words), `vggt/model.safetensors` +
//! `vggt/aggregator_config.json`, and `checkpoint.json` saying what this is.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;
use strata_vla::config::STRATA_CONFIG_FILE;
use strata_vla::random::RandomStrata;

#[derive(Subcommand)]
pub enum CheckpointCommand {
    /// Write a random-weight StrataVLA checkpoint folder (not a trained model), on π0 or
    /// (`--base oft`) OpenVLA-OFT.
    Init(InitArgs),
}

/// Sizes of a random-weight checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InitPreset {
    /// The demo's sizes (~2 MB).
    Tiny,
    /// OpenVLA-OFT only: the size of the CPU learning runs in LIBERO (`OftConfig::small`, 112
    /// px; π0's `tiny` is its counterpart).
    Small,
    /// The benchmarks' mid configs (~0.8 GB).
    Mid,
}

impl std::fmt::Display for InitPreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InitPreset::Tiny => "tiny",
            InitPreset::Small => "small",
            InitPreset::Mid => "mid",
        })
    }
}

/// Which base policy a random checkpoint holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InitBase {
    Pi0,
    Oft,
}

#[derive(Args)]
pub struct InitArgs {
    /// Model sizes.
    #[arg(long, value_enum, default_value_t = InitPreset::Tiny)]
    preset: InitPreset,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Replace an existing non-empty folder.
    #[arg(long)]
    force: bool,
    /// Plain base policy only (no adapters, router, strata_config.json or VGGT).
    #[arg(long, alias = "base-only")]
    pi0_only: bool,
    /// The base policy: π0, or OpenVLA-OFT (an OFT folder: `config.json` as OpenVLA's, the
    /// heads inside `model.safetensors`, `dataset_statistics.json`).
    #[arg(long, value_enum, default_value_t = InitBase::Pi0)]
    base: InitBase,
    /// The checkpoint folder to write.
    dir: PathBuf,
}

/// LIBERO state and action widths (eef pos + axis-angle + gripper; 6-DoF delta + gripper).
const STATE_DIM: usize = 8;
const ACTION_DIM: usize = 7;

/// Words of the LIBERO task instructions (and a few common ones) for the demo tokenizer.
const WORDS: &str =
    "pick up the black bowl between plate and ramekin place it on next to cookie box \
    from table center top of wooden cabinet in drawer stove flat a an red blue green white yellow \
    cup mug basket ketchup alphabet soup cream cheese tomato sauce butter milk orange juice bbq \
    salad dressing chocolate pudding put open close turn push left right front back both into";

pub fn run(cmd: CheckpointCommand) -> anyhow::Result<()> {
    match cmd {
        CheckpointCommand::Init(a) => init(a),
    }
}

fn spec_for(preset: InitPreset, seed: u64) -> anyhow::Result<RandomStrata> {
    let mut spec = match preset {
        InitPreset::Tiny => RandomStrata::tiny(seed),
        InitPreset::Small => bail!(
            "--preset small is OpenVLA-OFT's (--base oft); π0's tiny is already the CPU learning runs' size"
        ),
        InitPreset::Mid => RandomStrata::mid(),
    };
    spec.seed = seed;
    Ok(spec)
}

/// Writes a word-level `tokenizer.json` of the demo vocabulary (see
/// [`strata_vla::random::word_level_tokenizer_json`]).
pub fn write_tokenizer(path: &Path, vocab_size: usize) -> anyhow::Result<()> {
    let text = strata_vla::random::word_level_tokenizer_json(WORDS, vocab_size)?;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

fn identity_stats(dim: usize) -> serde_json::Value {
    json!({"mean": vec![0.0; dim], "std": vec![1.0; dim], "q01": vec![-1.0; dim], "q99": vec![1.0; dim]})
}

fn save(path: &Path, tensors: &HashMap<String, candle_core::Tensor>) -> anyhow::Result<()> {
    candle_core::safetensors::save(tensors, path)
        .with_context(|| format!("writing {}", path.display()))
}

fn init(a: InitArgs) -> anyhow::Result<()> {
    if a.dir.exists() && std::fs::read_dir(&a.dir)?.next().is_some() && !a.force {
        bail!(
            "{} exists and is not empty (pass --force to replace it)",
            a.dir.display()
        );
    }
    if a.base == InitBase::Oft {
        return init_oft(&a);
    }
    let spec = spec_for(a.preset, a.seed)?;
    let vggt_dir = a.dir.join("vggt");
    let made = if a.pi0_only { &a.dir } else { &vggt_dir };
    std::fs::create_dir_all(made).with_context(|| format!("creating {}", made.display()))?;
    println!("generating {} weights (seed {})...", a.preset, a.seed);
    let (mut main, vggt) = spec.tensors(true)?;
    if a.pi0_only {
        main.retain(|k, _| !k.starts_with("geometry_"));
    }
    let count = |m: &HashMap<String, candle_core::Tensor>| {
        m.values().map(|t| t.elem_count()).sum::<usize>()
    };
    let n_main = count(&main);
    let n_vggt = if a.pi0_only { 0 } else { count(&vggt) };
    save(&a.dir.join("model.safetensors"), &main)?;
    drop(main);
    let write = |path: PathBuf, value: &serde_json::Value| -> anyhow::Result<()> {
        std::fs::write(&path, serde_json::to_string_pretty(value)?)
            .with_context(|| format!("writing {}", path.display()))
    };
    write(a.dir.join("config.json"), &serde_json::to_value(&spec.pi0)?)?;
    if !a.pi0_only {
        let vggt: HashMap<_, _> = vggt
            .into_iter()
            .map(|(k, v)| (format!("aggregator.{k}"), v))
            .collect();
        save(&vggt_dir.join("model.safetensors"), &vggt)?;
        write(
            a.dir.join(STRATA_CONFIG_FILE),
            &serde_json::to_value(&spec.strata)?,
        )?;
        write(
            vggt_dir.join(strata_models::vggt::AGGREGATOR_CONFIG_FILE),
            &serde_json::to_value(&spec.vggt)?,
        )?;
    }
    write(
        a.dir.join("norm_stats.json"),
        &json!({"norm_stats": {"state": identity_stats(STATE_DIM), "actions": identity_stats(ACTION_DIM)}}),
    )?;
    write_tokenizer(&a.dir.join("tokenizer.json"), spec.pi0.vocab_size)?;
    let what = if a.pi0_only {
        "random-weight pi0 made by `strata checkpoint init --pi0-only`; not a trained policy"
    } else {
        "random-weight StrataVLA made by `strata checkpoint init`; not a trained policy"
    };
    write(
        a.dir.join("checkpoint.json"),
        &json!({
            "what": what,
            "preset": a.preset, "seed": a.seed, "pi0_only": a.pi0_only,
            "parameters": {"main": n_main, "vggt": n_vggt},
            "adapters": if a.pi0_only { "none" } else { "paper init: W_up = b_up = 0, gamma = 1 (exact no-ops until trained)" },
            "state_dim": STATE_DIM, "action_dim": ACTION_DIM,
        }),
    )?;
    if a.pi0_only {
        println!(
            "wrote {} ({n_main} pi0 parameters): serve it with `strata serve --checkpoint {0}`",
            a.dir.display()
        );
    } else {
        println!(
            "wrote {} ({n_main} + {n_vggt} VGGT parameters): serve it with `strata serve --checkpoint {0}`",
            a.dir.display()
        );
    }
    Ok(())
}

/// A random-weight OpenVLA-OFT folder (`--base oft`): [`strata_models::oft::OftConfig::tiny`]
/// (42 px), `small` (112 px) or `mid`; with StrataVLA, adapters after Llama layer 1 (tiny), 2
/// (small) or {1, 3, 5} (mid):
/// the paper's {4, 15, 24} exist only at full depth. Statistics are the identity (q01 = −1,
/// q99 = 1, the gripper unmasked as in LIBERO's).
fn init_oft(a: &InitArgs) -> anyhow::Result<()> {
    let (cfg, vggt_cfg, strata) = oft_sizes(a.preset);
    let vggt_dir = a.dir.join("vggt");
    let made = if a.pi0_only { &a.dir } else { &vggt_dir };
    std::fs::create_dir_all(made).with_context(|| format!("creating {}", made.display()))?;
    println!("generating OFT {} weights (seed {})...", a.preset, a.seed);
    let (cpu, f32) = (candle_core::Device::Cpu, candle_core::DType::F32);
    let mut main = strata_models::checkpoint::random_tensors(
        &strata_models::oft::Oft::param_spec(&cfg)?,
        0.02,
        a.seed,
        f32,
        &cpu,
    )?;
    let mut n_vggt = 0;
    if !a.pi0_only {
        main.extend(strata_vla::random::init_strata_tensors(
            &strata,
            a.seed + 2,
            true,
        )?);
        let spec = strata_models::vggt::Aggregator::param_spec(&vggt_cfg)?;
        let vggt = strata_models::checkpoint::random_tensors(&spec, 0.02, a.seed + 1, f32, &cpu)?;
        n_vggt = vggt.values().map(|t| t.elem_count()).sum::<usize>();
        let vggt: HashMap<_, _> = vggt
            .into_iter()
            .map(|(k, v)| (format!("aggregator.{k}"), v))
            .collect();
        save(&vggt_dir.join("model.safetensors"), &vggt)?;
        write_json(
            vggt_dir.join(strata_models::vggt::AGGREGATOR_CONFIG_FILE),
            &serde_json::to_value(&vggt_cfg)?,
        )?;
        write_json(
            a.dir.join(STRATA_CONFIG_FILE),
            &serde_json::to_value(&strata)?,
        )?;
    }
    let n_main = main.values().map(|t| t.elem_count()).sum::<usize>();
    save(&a.dir.join("model.safetensors"), &main)?;
    write_json(a.dir.join("config.json"), &oft_config_json(&cfg))?;
    write_json(
        a.dir.join("dataset_statistics.json"),
        &identity_oft_stats(&cfg.action),
    )?;
    write_tokenizer(&a.dir.join("tokenizer.json"), cfg.text_config.vocab_size)?;
    write_json(
        a.dir.join("checkpoint.json"),
        &json!({
            "what": "random-weight OpenVLA-OFT made by `strata checkpoint init --base oft`; not a trained policy",
            "preset": a.preset, "seed": a.seed, "base_only": a.pi0_only,
            "parameters": {"main": n_main, "vggt": n_vggt},
            "proprio_dim": cfg.action.proprio_dim, "action_dim": cfg.action.action_dim,
        }),
    )?;
    println!(
        "wrote {} ({n_main} + {n_vggt} VGGT parameters): serve it with `strata serve --checkpoint {0}`",
        a.dir.display()
    );
    Ok(())
}

/// OFT, VGGT and StrataVLA sizes of a preset: adapters after Llama layer 1 (tiny, D_s 64,
/// 4 heads, router hidden 32) or {1, 3, 5} (mid); the paper's {4, 15, 24} need 25+ layers.
fn oft_sizes(
    preset: InitPreset,
) -> (
    strata_models::oft::OftConfig,
    strata_models::vggt::AggregatorConfig,
    strata_vla::StrataConfig,
) {
    use strata_models::oft::OftConfig;
    use strata_models::vggt::AggregatorConfig;
    let (cfg, vggt, layers) = match preset {
        InitPreset::Tiny => (OftConfig::tiny(), AggregatorConfig::tiny(), vec![1]),
        InitPreset::Small => (OftConfig::small(), AggregatorConfig::tiny(), vec![2]),
        InitPreset::Mid => (OftConfig::mid(), AggregatorConfig::mid(), vec![1, 3, 5]),
    };
    let t = &cfg.text_config;
    let mut strata = strata_vla::StrataConfig::openvla_oft(
        t.hidden_size,
        t.num_hidden_layers,
        2 * vggt.embed_dim,
    );
    strata.layers = layers;
    if matches!(preset, InitPreset::Tiny | InitPreset::Small) {
        strata.adapter.interaction_dim = 64;
        strata.adapter.num_heads = 4;
        strata.router.router_hidden = 32;
    }
    (cfg, vggt, strata)
}

/// An OpenVLA `config.json` for `cfg`, with strata's `strata_vision` / `strata_action` for the
/// sizes no timm id names.
fn oft_config_json(cfg: &strata_models::oft::OftConfig) -> serde_json::Value {
    json!({
        "model_type": "openvla",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": true,
        "image_resize_strategy": "resize-naive",
        "text_config": cfg.text_config,
        "pad_token_id": 32000,
        "pad_to_multiple_of": 64,
        "image_sizes": [cfg.featurizer.img_size, cfg.fused_featurizer.img_size],
        "strata_vision": [cfg.featurizer, cfg.fused_featurizer],
        "strata_action": cfg.action,
    })
}

/// `dataset_statistics.json` with identity bounds (q01 = −1, q99 = 1), the gripper unmasked as
/// in LIBERO's.
fn identity_oft_stats(action: &strata_models::oft::OftActionConfig) -> serde_json::Value {
    let bounds = |dim: usize| {
        json!({"q01": vec![-1.0; dim], "q99": vec![1.0; dim],
               "mean": vec![0.0; dim], "std": vec![1.0; dim]})
    };
    let mut mask = vec![true; action.action_dim];
    *mask.last_mut().unwrap() = false;
    let mut a = bounds(action.action_dim);
    a["mask"] = json!(mask);
    json!({"strata_random": {"action": a, "proprio": bounds(action.proprio_dim)}})
}

fn write_json(path: PathBuf, value: &serde_json::Value) -> anyhow::Result<()> {
    std::fs::write(&path, serde_json::to_string_pretty(value)?)
        .with_context(|| format!("writing {}", path.display()))
}
