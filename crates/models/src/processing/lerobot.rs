//! lerobot's processor pipelines saved beside a policy (`policy_preprocessor.json`,
//! `policy_postprocessor.json`, `src/lerobot/processor/pipeline.py`): what they say about state,
//! actions and prompts.

use std::path::Path;

use crate::error::bail_config;
use crate::{Error, Result};

use super::delta::DeltaActions;
use super::normalize::{
    NormMode, NormStatsFile, Normalizer, StatsFormat, LEROBOT_ACTION_KEY, LEROBOT_STATE_KEY,
};

/// The pipelines lerobot saves beside a policy (`PolicyProcessorPipeline.save_pretrained`,
/// `src/lerobot/processor/pipeline.py`): `{"name", "steps": [{"registry_name", "config",
/// "state_file"?}]}`, stateful steps' tensors in `{name}_step_{i}_{registry_name}.safetensors`.
pub const LEROBOT_PREPROCESSOR_FILE: &str = "policy_preprocessor.json";
pub const LEROBOT_POSTPROCESSOR_FILE: &str = "policy_postprocessor.json";

/// Steps of lerobot's π0 pipelines (`src/lerobot/policies/pi0/processor_pi0.py`) that change
/// nothing strata has to redo: key renaming (the robot profile maps keys), batching, device
/// moves, and the newline the PaliGemma prompt format ends with (which [`PromptTokenizer`]
/// adds).
const LEROBOT_PASSIVE_STEPS: [&str; 4] = [
    "rename_observations_processor",
    "to_batch_processor",
    "device_processor",
    "pi0_new_line_processor",
];

/// What a lerobot π0 checkpoint's processor files say about state, actions and prompts.
#[derive(Debug, Clone)]
pub struct LeRobotProcessors {
    /// `observation.state` as the `normalizer_processor` step maps it.
    pub state: Normalizer,
    /// `action` as the `unnormalizer_processor` step maps it back.
    pub actions: Normalizer,
    /// The action width the unnormalizer's `action` feature declares.
    pub action_dim: Option<usize>,
    /// `tokenizer_processor`'s `max_length`.
    pub max_token_len: Option<usize>,
    /// `tokenizer_processor`'s `tokenizer_name` (a Hub id, or a folder saved beside the files).
    pub tokenizer_name: Option<String>,
    /// `relative_actions_processor` when enabled (lerobot's `use_relative_actions`).
    pub delta: Option<DeltaActions>,
}

/// One parsed step: its registry name, config and the stats it owns.
struct LeRobotStep<'a> {
    name: &'a str,
    config: &'a serde_json::Value,
    state_file: Option<&'a str>,
}

fn read_pipeline(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_str(&text)
        .map_err(|e| Error::Config(format!("{}: not JSON: {e}", path.display())))
}

fn pipeline_steps<'a>(root: &'a serde_json::Value, path: &Path) -> Result<Vec<LeRobotStep<'a>>> {
    let Some(steps) = root.get("steps").and_then(|s| s.as_array()) else {
        bail_config!(
            "{}: no `steps` list (not a lerobot processor pipeline?)",
            path.display()
        );
    };
    let null = &serde_json::Value::Null;
    steps
        .iter()
        .enumerate()
        .map(|(i, step)| {
            let Some(name) = step
                .get("registry_name")
                .and_then(|n| n.as_str())
                .or_else(|| step.get("class").and_then(|n| n.as_str()))
            else {
                bail_config!("{} step {i}: no `registry_name`", path.display());
            };
            Ok(LeRobotStep {
                name,
                config: step.get("config").unwrap_or(null),
                state_file: step.get("state_file").and_then(|f| f.as_str()),
            })
        })
        .collect()
}

/// `config.eps` and the stats file of a (un)normalizer step, as a [`NormStatsFile`].
fn step_stats(dir: &Path, pipeline: &Path, step: &LeRobotStep) -> Result<NormStatsFile> {
    let Some(file) = step.state_file else {
        bail_config!(
            "{}: the `{}` step names no `state_file` with its stats",
            pipeline.display(),
            step.name
        );
    };
    let stats = NormStatsFile::from_lerobot_safetensors(dir.join(file))?;
    match step.config.get("eps") {
        None | Some(serde_json::Value::Null) => Ok(stats),
        Some(v) => match v.as_f64() {
            Some(eps) => stats.with_lerobot_eps(eps),
            None => bail_config!(
                "{}: `{}` eps is not a number",
                pipeline.display(),
                step.name
            ),
        },
    }
}

/// The mode a (un)normalizer step applies to `key` (`_NormalizationMixin`): the feature's type
/// looked up in `norm_map` (default `IDENTITY`); observations it does not list, or that
/// `normalize_observation_keys` leaves out, pass unchanged. Actions always use the `ACTION`
/// entry.
fn step_mode(pipeline: &Path, step: &LeRobotStep, key: &str, is_action: bool) -> Result<NormMode> {
    let cfg = step.config;
    let feature_type = if is_action {
        Some("ACTION")
    } else {
        let listed = cfg
            .get("normalize_observation_keys")
            .and_then(|k| k.as_array())
            .is_none_or(|keys| keys.iter().any(|k| k.as_str() == Some(key)));
        cfg.get("features")
            .and_then(|f| f.get(key))
            .filter(|_| listed)
            .and_then(|f| f.get("type"))
            .and_then(|t| t.as_str())
    };
    let Some(feature_type) = feature_type else {
        return Ok(NormMode::Identity);
    };
    match cfg.get("norm_map").and_then(|m| m.get(feature_type)) {
        None => Ok(NormMode::Identity),
        Some(mode) => match mode.as_str() {
            Some(mode) => NormMode::from_lerobot(mode).map_err(|e| {
                Error::Config(format!(
                    "{} `{}` norm_map.{feature_type}: {e}",
                    pipeline.display(),
                    step.name
                ))
            }),
            None => bail_config!(
                "{} `{}`: norm_map.{feature_type} is not a string",
                pipeline.display(),
                step.name
            ),
        },
    }
}

/// lerobot's `RelativeActionsProcessorStep._build_mask`: every action dim is relative unless
/// its name (lower-cased) equals or contains one of `exclude_joints`; without names or
/// exclusions, all are.
fn relative_mask(cfg: &serde_json::Value, action_dim: usize) -> Vec<bool> {
    let strings = |k: &str| -> Option<Vec<String>> {
        cfg.get(k).and_then(|v| v.as_array()).map(|a| {
            a.iter()
                .filter_map(|s| s.as_str())
                .map(str::to_lowercase)
                .collect()
        })
    };
    let exclude: Vec<String> = strings("exclude_joints")
        .unwrap_or_default()
        .into_iter()
        .filter(|s| !s.is_empty())
        .collect();
    let Some(names) = strings("action_names").filter(|_| !exclude.is_empty()) else {
        return vec![true; action_dim];
    };
    let mut mask: Vec<bool> = names
        .iter()
        .take(action_dim)
        .map(|n| !exclude.iter().any(|t| n == t || n.contains(t.as_str())))
        .collect();
    mask.resize(action_dim, true);
    mask
}

impl LeRobotProcessors {
    /// Whether `dir` holds lerobot's processor files.
    pub fn present(dir: &Path) -> bool {
        dir.join(LEROBOT_PREPROCESSOR_FILE).is_file()
    }

    /// Reads `policy_preprocessor.json` and `policy_postprocessor.json` in `dir` and the
    /// normalizer safetensors they name. A step strata does not implement is an error naming
    /// it, so that nothing the checkpoint's pipeline does is silently skipped.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let pre_path = dir.join(LEROBOT_PREPROCESSOR_FILE);
        let post_path = dir.join(LEROBOT_POSTPROCESSOR_FILE);
        let pre_root = read_pipeline(&pre_path)?;
        let post_root = read_pipeline(&post_path)?;
        let pre = pipeline_steps(&pre_root, &pre_path)?;
        let post = pipeline_steps(&post_root, &post_path)?;

        let mut state = None;
        let mut max_token_len = None;
        let mut tokenizer_name = None;
        let mut relative = None;
        for step in &pre {
            match step.name {
                "normalizer_processor" => {
                    let mode = step_mode(&pre_path, step, LEROBOT_STATE_KEY, false)?;
                    let stats = step_stats(dir, &pre_path, step)?;
                    state = Some(stats.normalizer(LEROBOT_STATE_KEY, mode)?);
                }
                "tokenizer_processor" => {
                    if let Some(n) = step.config.get("max_length") {
                        let Some(n) = n.as_u64().filter(|&n| n > 0) else {
                            bail_config!(
                                "{}: tokenizer_processor max_length {n} is not a positive integer",
                                pre_path.display()
                            );
                        };
                        max_token_len = Some(n as usize);
                    }
                    tokenizer_name = step
                        .config
                        .get("tokenizer_name")
                        .and_then(|n| n.as_str())
                        .map(str::to_string);
                }
                "relative_actions_processor" => relative = Some(step.config),
                name if LEROBOT_PASSIVE_STEPS.contains(&name) => {}
                other => bail_config!(
                    "{}: step `{other}` is not one strata implements (π0's pipeline has {:?}, normalizer_processor, tokenizer_processor, relative_actions_processor)",
                    pre_path.display(),
                    LEROBOT_PASSIVE_STEPS
                ),
            }
        }
        let mut actions = None;
        let mut action_dim = None;
        let mut absolute = false;
        for step in &post {
            match step.name {
                "unnormalizer_processor" => {
                    let mode = step_mode(&post_path, step, LEROBOT_ACTION_KEY, true)?;
                    let stats = step_stats(dir, &post_path, step)?;
                    actions = Some(stats.normalizer(LEROBOT_ACTION_KEY, mode)?);
                    action_dim = step
                        .config
                        .get("features")
                        .and_then(|f| f.get(LEROBOT_ACTION_KEY))
                        .and_then(|f| f.get("shape"))
                        .and_then(|s| s.as_array())
                        .and_then(|s| s.first())
                        .and_then(|d| d.as_u64())
                        .map(|d| d as usize);
                }
                "absolute_actions_processor" => {
                    absolute = step.config.get("enabled").and_then(|e| e.as_bool()) == Some(true);
                }
                "device_processor" => {}
                other => bail_config!(
                    "{}: step `{other}` is not one strata implements (π0's postprocessor has unnormalizer_processor, absolute_actions_processor, device_processor)",
                    post_path.display()
                ),
            }
        }
        // No (un)normalizer step: lerobot passes the values through.
        let identity = |key: &str, source: &Path| {
            Normalizer::identity(key, &source.display().to_string(), StatsFormat::LeRobot)
        };
        let state = state.unwrap_or_else(|| identity(LEROBOT_STATE_KEY, &pre_path));
        let actions = actions.unwrap_or_else(|| identity(LEROBOT_ACTION_KEY, &post_path));
        // The relative step converts targets in training; its absolute partner undoes it at
        // inference. Served outputs need the latter; a pipeline with one but not the other
        // cannot have been saved by lerobot's π0 factory.
        let relative_on = relative
            .and_then(|c| c.get("enabled"))
            .and_then(|e| e.as_bool())
            == Some(true);
        if relative_on != absolute {
            bail_config!(
                "{} has relative_actions_processor enabled={relative_on} but {} has absolute_actions_processor enabled={absolute}",
                pre_path.display(),
                post_path.display()
            );
        }
        let delta = match (relative_on, relative) {
            (true, Some(cfg)) => {
                let Some(dim) = action_dim.or((actions.dim() > 0).then(|| actions.dim())) else {
                    bail_config!(
                        "{}: relative actions are enabled but no action width is declared (unnormalizer features.action.shape)",
                        post_path.display()
                    );
                };
                Some(DeltaActions::from_mask(relative_mask(cfg, dim)))
            }
            _ => None,
        };
        Ok(Self {
            state,
            actions,
            action_dim,
            max_token_len,
            tokenizer_name,
            delta,
        })
    }
}
