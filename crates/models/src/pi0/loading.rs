//! Loading π0 by its official tensor names: the `PI0Pytorch` state-dict prefixes, the older
//! layouts renamed to them, the name check that reports every missing, unexpected or
//! mis-shaped tensor, and the published checkpoint folders.

use candle_core::{DType, Device};

use std::collections::BTreeMap;

use super::{Pi0, Pi0Config};
use crate::checkpoint::{
    check_tensors, record_params, Checkpoint, CheckpointError, ParamSpec, TensorInfo,
};
use crate::Result;

/// Checkpoint names (PI0Pytorch `state_dict`, no `model.` prefix).
pub(super) const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
pub(super) const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
const EMBED_TOKENS: &str =
    "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";

/// Older layouts → PI0Pytorch names, applied in order to each key (after dropping lerobot
/// `PI0Policy`'s `model.` prefix):
///
/// | stored prefix | canonical prefix | where it comes from |
/// |---|---|---|
/// | `paligemma_with_expert.paligemma.language_model.model.` | `paligemma_with_expert.paligemma.model.language_model.` | transformers < 4.52 PaliGemma (`language_model` was a `GemmaForCausalLM`) |
/// | `paligemma_with_expert.paligemma.language_model.lm_head.` | `paligemma_with_expert.paligemma.lm_head.` | same |
/// | `paligemma_with_expert.paligemma.vision_tower.` | `paligemma_with_expert.paligemma.model.vision_tower.` | same |
/// | `paligemma_with_expert.paligemma.multi_modal_projector.` | `paligemma_with_expert.paligemma.model.multi_modal_projector.` | same |
/// | `time_mlp_in.` / `time_mlp_out.` | `action_time_mlp_in.` / `action_time_mlp_out.` | openpi naming (lerobot `_fix_pytorch_state_dict_keys`) |
pub const LEGACY_RENAMES: [(&str, &str); 6] = [
    (
        "paligemma_with_expert.paligemma.language_model.model.",
        "paligemma_with_expert.paligemma.model.language_model.",
    ),
    (
        "paligemma_with_expert.paligemma.language_model.lm_head.",
        "paligemma_with_expert.paligemma.lm_head.",
    ),
    (
        "paligemma_with_expert.paligemma.vision_tower.",
        "paligemma_with_expert.paligemma.model.vision_tower.",
    ),
    (
        "paligemma_with_expert.paligemma.multi_modal_projector.",
        "paligemma_with_expert.paligemma.model.multi_modal_projector.",
    ),
    ("time_mlp_in.", "action_time_mlp_in."),
    ("time_mlp_out.", "action_time_mlp_out."),
];

/// The PI0Pytorch name of a stored key (lerobot `model.` prefix dropped, [`LEGACY_RENAMES`]).
pub fn canonical_name(stored: &str) -> String {
    let name = stored.strip_prefix("model.").unwrap_or(stored);
    for (old, new) in LEGACY_RENAMES {
        if let Some(rest) = name.strip_prefix(old) {
            return format!("{new}{rest}");
        }
    }
    name.to_string()
}

impl Pi0 {
    /// Every tensor of a full `PI0Pytorch.state_dict()` for this config (778 for full π0),
    /// including the two `lm_head` matrices π0 never uses; found by running the constructor
    /// against a shape recorder, so nothing is allocated.
    pub fn param_spec(cfg: &Pi0Config) -> Result<ParamSpec> {
        let mut spec = Self::used_params(cfg)?;
        spec.insert(LM_HEAD.into(), vec![cfg.vocab_size, cfg.paligemma.width]);
        spec.insert(
            EXPERT_LM_HEAD.into(),
            vec![cfg.vocab_size, cfg.action_expert.width],
        );
        Ok(spec)
    }

    /// The tensors π0 reads ([`Self::param_spec`] without the `lm_head`s).
    pub fn used_params(cfg: &Pi0Config) -> Result<ParamSpec> {
        cfg.validate()?;
        record_params(|vb| Self::build(cfg, vb))
    }

    /// Loads π0 from a PI0Pytorch checkpoint: names with or without lerobot's `model.` prefix,
    /// current or [`LEGACY_RENAMES`] layout; `embed_tokens` falls back to the (tied)
    /// PaliGemma `lm_head`; both `lm_head`s are otherwise ignored. Every missing, unexpected or
    /// mis-shaped tensor is reported at once; weights are converted to `dtype` on `device`.
    pub fn from_checkpoint(
        cfg: &Pi0Config,
        ckpt: &Checkpoint,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        Self::from_checkpoint_sharing(cfg, ckpt, dtype, device, &[])
    }

    /// [`Self::from_checkpoint`] for a file that also holds other modules' tensors under
    /// `others` prefixes (StrataVLA's `geometry_adapters.` / `geometry_router.`).
    pub fn from_checkpoint_sharing(
        cfg: &Pi0Config,
        ckpt: &Checkpoint,
        dtype: DType,
        device: &Device,
        others: &[&str],
    ) -> Result<Self> {
        let names = Self::checkpoint_names(cfg, ckpt, others)?;
        Self::new(cfg, ckpt.var_builder_renamed(names, dtype, device))
    }

    /// Canonical name → stored name for every π0 tensor of `ckpt` (legacy layouts renamed,
    /// `embed_tokens` tied to `lm_head` when absent), after checking that the set is exactly
    /// π0's: each missing, unexpected, duplicate or mis-shaped tensor is named. Tensors under
    /// `others` prefixes belong to other modules and are skipped.
    pub fn checkpoint_names(
        cfg: &Pi0Config,
        ckpt: &Checkpoint,
        others: &[&str],
    ) -> Result<BTreeMap<String, String>> {
        let spec = Self::used_params(cfg)?;
        let mut names: BTreeMap<String, String> = BTreeMap::new();
        let mut duplicates = Vec::new();
        for stored in ckpt.infos().keys() {
            let canon = canonical_name(stored);
            if let Some(prev) = names.insert(canon.clone(), stored.clone()) {
                duplicates.push(format!("{prev} and {stored} both map to {canon}"));
            }
        }
        if !names.contains_key(EMBED_TOKENS) {
            if let Some(lm) = names.get(LM_HEAD).cloned() {
                names.insert(EMBED_TOKENS.into(), lm);
            }
        }
        let infos = ckpt.infos();
        let stored: Vec<(&str, TensorInfo)> = names
            .iter()
            .map(|(canon, stored)| (canon.as_str(), infos[stored].clone()))
            .collect();
        let mut ignored = vec![LM_HEAD, EXPERT_LM_HEAD];
        ignored.extend_from_slice(others);
        if let Err(mut e) = check_tensors(
            &ckpt.path().display().to_string(),
            stored,
            &spec,
            "",
            &ignored,
        ) {
            e.other.extend(duplicates);
            return Err(e.into());
        }
        if !duplicates.is_empty() {
            let mut e = CheckpointError {
                path: ckpt.path().display().to_string(),
                ..Default::default()
            };
            e.other = duplicates;
            return Err(Box::new(e).into());
        }
        names.retain(|canon, _| spec.contains_key(canon));
        Ok(names)
    }

    /// Loads a published π0 checkpoint folder (openpi PyTorch conversion or lerobot
    /// `pi0_base` / `pi0_libero`): the weights (`model.safetensors` or a shard index) and the
    /// `config.json` beside them (see [`Pi0Config::from_config_json`]).
    pub fn from_pretrained(
        dir: impl AsRef<std::path::Path>,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let dir = dir.as_ref();
        let config = dir.join("config.json");
        let text = std::fs::read_to_string(&config).map_err(|source| crate::Error::Io {
            path: config.display().to_string(),
            source,
        })?;
        let cfg = Pi0Config::from_config_json(&text)?;
        Self::from_checkpoint(&cfg, &Checkpoint::open(dir)?, dtype, device)
    }
}
