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
    /// Write a random-weight StrataVLA checkpoint folder (not a trained model).
    Init(InitArgs),
}

/// Sizes of a random-weight checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InitPreset {
    /// The demo's sizes (~2 MB).
    Tiny,
    /// The benchmarks' mid configs (~0.8 GB).
    Mid,
}

impl std::fmt::Display for InitPreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InitPreset::Tiny => "tiny",
            InitPreset::Mid => "mid",
        })
    }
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
    /// Plain π0 only (no adapters, router, strata_config.json or VGGT): the base policy.
    #[arg(long)]
    pi0_only: bool,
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
    let spec = spec_for(a.preset, a.seed)?;
    if a.dir.exists() && std::fs::read_dir(&a.dir)?.next().is_some() && !a.force {
        bail!(
            "{} exists and is not empty (pass --force to replace it)",
            a.dir.display()
        );
    }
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
