//! What a checkpoint folder holds around the weights, as strata, openpi and lerobot write it:
//! the normalization stats (openpi `norm_stats.json`, lerobot processor files), the prompt
//! tokenizer and its token limit, and whether actions are relative to the state.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use strata_models::pi0::prompt_max_len_from_config_json;
use strata_models::processing::{
    DeltaActions, LeRobotProcessors, NormMode, NormStatsFile, ProcessingRecord,
    StateActionProcessor, DEFAULT_MAX_TOKEN_LEN, LEROBOT_POSTPROCESSOR_FILE,
    LEROBOT_PREPROCESSOR_FILE, PROCESSING_FILE,
};

use crate::server::RobotProfile;

/// How to open a checkpoint, besides its folder.
#[derive(Debug, Clone)]
pub struct CheckpointOptions {
    /// VGGT checkpoint (StrataVLA only); default `DIR/vggt`.
    pub vggt: Option<PathBuf>,
    /// PaliGemma's `tokenizer.json`, for folders without one (lerobot's name the Hub's
    /// `google/paligemma-3b-pt-224` instead of shipping it).
    pub tokenizer: Option<PathBuf>,
    /// The prompt of observations that carry none (openpi `serve_policy.py --default-prompt`,
    /// `InjectDefaultPrompt`).
    pub default_prompt: Option<String>,
    /// OpenVLA-OFT: the dataset whose statistics un-normalize the actions (`unnorm_key`);
    /// required when `dataset_statistics.json` holds several.
    pub unnorm_key: Option<String>,
    pub dtype: DType,
    pub device: Device,
    /// π0's noise: every episode's generator is seeded from this and the episode
    /// ([`crate::episode`]).
    pub seed: u64,
}

impl Default for CheckpointOptions {
    fn default() -> Self {
        Self {
            vggt: None,
            tokenizer: None,
            default_prompt: None,
            unnorm_key: None,
            dtype: DType::F32,
            device: Device::Cpu,
            seed: 0,
        }
    }
}

/// The normalization a checkpoint folder ships.
pub(crate) enum Stats {
    /// openpi's `norm_stats.json` (also strata's, from `strata train` / `checkpoint init`).
    OpenPi(NormStatsFile),
    /// lerobot's `policy_{pre,post}processor.json` and their normalizer safetensors.
    LeRobot(Box<LeRobotProcessors>),
}

impl Stats {
    /// The state's q01 / q99, the bounds strata's training clipped it to (see
    /// `ProcessingRecord::state_clip`).
    pub(crate) fn state_clip_bounds(&self) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
        match self {
            Stats::OpenPi(file) => {
                let key = strata_models::processing::OPENPI_STATE_KEY;
                let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
                Ok((f32s(file.stat(key, "q01")?), f32s(file.stat(key, "q99")?)))
            }
            Stats::LeRobot(_) => anyhow::bail!(
                "strata_processing.json asks for the state clipped to the training q01/q99, \
                 which lerobot processor files do not carry"
            ),
        }
    }
}

/// openpi's `norm_stats.json`: beside the weights, or where openpi keeps it in a checkpoint,
/// `assets/<asset_id>/norm_stats.json` (`policy_config.create_trained_policy`; the PyTorch
/// conversion copies `assets/`). The asset id may hold a `/` (`physical-intelligence/libero`).
fn find_openpi_stats(dir: &Path) -> anyhow::Result<Option<PathBuf>> {
    let top = dir.join("norm_stats.json");
    if top.is_file() {
        return Ok(Some(top));
    }
    let mut found = Vec::new();
    let mut stack = vec![(dir.join("assets"), 0)];
    while let Some((d, depth)) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() && depth < 3 {
                stack.push((p, depth + 1));
            } else if p.file_name().is_some_and(|n| n == "norm_stats.json") {
                found.push(p);
            }
        }
    }
    found.sort();
    match found.len() {
        0 => Ok(None),
        1 => Ok(found.pop()),
        _ => anyhow::bail!(
            "{}: several openpi norm_stats.json under assets/ ({}); copy the one to serve with to {}",
            dir.display(),
            found.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
            top.display()
        ),
    }
}

impl Stats {
    pub(crate) fn lerobot(&self) -> Option<&LeRobotProcessors> {
        match self {
            Stats::LeRobot(l) => Some(l),
            Stats::OpenPi(_) => None,
        }
    }

    pub(crate) fn source(&self, dir: &Path) -> String {
        match self {
            Stats::OpenPi(f) => f.source().to_string(),
            Stats::LeRobot(_) => dir.join(LEROBOT_PREPROCESSOR_FILE).display().to_string(),
        }
    }

    /// State in, actions out: openpi's z-score (pi0 configs use no quantiles), or the modes
    /// lerobot's files declare.
    pub(crate) fn processor(
        &self,
        dir: &Path,
        max_state_dim: usize,
        profile: &RobotProfile,
    ) -> anyhow::Result<StateActionProcessor> {
        Ok(match self {
            Stats::OpenPi(file) => StateActionProcessor::from_stats(
                file,
                NormMode::MeanStd,
                max_state_dim,
                profile.action_dim,
            )?,
            Stats::LeRobot(l) => {
                if let Some(d) = l.action_dim.filter(|&d| d != profile.action_dim) {
                    anyhow::bail!(
                        "{}: the checkpoint's action feature has {d} dims but robot profile {} has action_dim {}",
                        dir.join(LEROBOT_POSTPROCESSOR_FILE).display(),
                        profile.name,
                        profile.action_dim
                    );
                }
                StateActionProcessor::new(
                    l.state.clone(),
                    l.actions.clone(),
                    max_state_dim,
                    profile.action_dim,
                )?
            }
        })
    }
}

pub(crate) fn load_stats(dir: &Path) -> anyhow::Result<Stats> {
    let openpi = find_openpi_stats(dir)?;
    let lerobot = LeRobotProcessors::present(dir);
    match (openpi, lerobot) {
        (Some(path), false) => Ok(Stats::OpenPi(NormStatsFile::from_openpi_json(path)?)),
        (None, true) => Ok(Stats::LeRobot(Box::new(LeRobotProcessors::from_dir(dir)?))),
        (Some(path), true) => anyhow::bail!(
            "{}: both openpi stats ({}) and lerobot processor files ({LEROBOT_PREPROCESSOR_FILE}) are present and may disagree; remove the one not to serve with",
            dir.display(),
            path.display()
        ),
        (None, false) => anyhow::bail!(
            "{}: no normalization stats: neither openpi's norm_stats.json (beside the weights or under assets/) nor lerobot's {LEROBOT_PREPROCESSOR_FILE} + {LEROBOT_POSTPROCESSOR_FILE}",
            dir.display()
        ),
    }
}

/// The PaliGemma tokenizer: `--tokenizer`, else `DIR/tokenizer.json`, else the folder lerobot's
/// tokenizer step saved it to (`tokenizer_name` relative to the checkpoint).
pub(crate) fn find_tokenizer(
    dir: &Path,
    given: Option<&Path>,
    lerobot_name: Option<&str>,
) -> anyhow::Result<PathBuf> {
    if let Some(p) = given {
        return Ok(p.to_path_buf());
    }
    let top = dir.join("tokenizer.json");
    if top.is_file() {
        return Ok(top);
    }
    if let Some(saved) = lerobot_name
        .map(|n| dir.join(n).join("tokenizer.json"))
        .filter(|p| p.is_file())
    {
        return Ok(saved);
    }
    let hint = match lerobot_name {
        Some(name) => format!(
            " (the checkpoint's {LEROBOT_PREPROCESSOR_FILE} names `{name}`: its tokenizer.json)"
        ),
        None => " (google/paligemma-3b-pt-224's)".to_string(),
    };
    anyhow::bail!(
        "no prompt tokenizer: {} does not exist; put PaliGemma's tokenizer.json there or pass --tokenizer PATH{hint}",
        top.display()
    )
}

/// The served delta-action mask. What the checkpoint records (strata's [`PROCESSING_FILE`],
/// lerobot's `relative_actions_processor`) describes its weights and wins; the robot profile
/// speaks for checkpoints that record nothing (openpi's, whose training config holds it).
pub(crate) fn resolve_delta(
    dir: &Path,
    profile: &RobotProfile,
    record: Option<&ProcessingRecord>,
    lerobot: Option<&LeRobotProcessors>,
) -> DeltaActions {
    let from_profile = DeltaActions::first(profile.delta_action_dims);
    let recorded = match (record, lerobot) {
        (Some(r), _) => Some((
            DeltaActions::first(r.delta_action_dims),
            dir.join(PROCESSING_FILE).display().to_string(),
        )),
        (None, Some(l)) => Some((
            l.delta
                .clone()
                .unwrap_or_else(|| DeltaActions::from_mask(Vec::new())),
            format!(
                "{} relative_actions_processor",
                dir.join(LEROBOT_PREPROCESSOR_FILE).display()
            ),
        )),
        (None, None) => None,
    };
    let Some((delta, source)) = recorded else {
        let source = format!("robot profile {}", profile.name);
        tracing::info!(event = "delta actions", dims = ?from_profile.indices(), %source);
        return from_profile;
    };
    if delta.indices() == from_profile.indices() {
        tracing::info!(event = "delta actions", dims = ?delta.indices(), %source);
    } else {
        let overrides = format!(
            "robot profile {}: delta_action_dims {}",
            profile.name, profile.delta_action_dims
        );
        tracing::warn!(event = "delta actions", dims = ?delta.indices(), %source, %overrides);
    }
    delta
}

/// The prompt token limit: what `strata train` recorded, else lerobot's tokenizer step, else
/// `config.json` (`max_token_len` / `tokenizer_max_length`), else pi0's 48.
pub(crate) fn prompt_limit(
    dir: &Path,
    record: Option<&ProcessingRecord>,
    lerobot: Option<&LeRobotProcessors>,
) -> anyhow::Result<usize> {
    if let Some(r) = record {
        return Ok(r.max_token_len);
    }
    if let Some(n) = lerobot.and_then(|l| l.max_token_len) {
        return Ok(n);
    }
    let path = dir.join("config.json");
    let text =
        std::fs::read_to_string(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(prompt_max_len_from_config_json(&text)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
        .unwrap_or(DEFAULT_MAX_TOKEN_LEN))
}
