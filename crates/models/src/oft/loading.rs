//! Loading OpenVLA-OFT by its official names and files.
//!
//! A released LIBERO checkpoint folder (as `experiments/robot/openvla_utils.py` `get_vla`,
//! `get_action_head`, `get_proprio_projector` read it):
//!
//! | file | holds |
//! |---|---|
//! | `config.json` | [`OpenVlaConfig`] (`OpenVLAConfig`, with `text_config`) |
//! | `model.safetensors` or `model.safetensors.index.json` + `model-*.safetensors` | the VLA (LoRA merged): `vision_backbone.*`, `projector.*`, `language_model.*` |
//! | `action_head--<step>_checkpoint.pt` | `torch.save` of the DDP-wrapped `L1RegressionActionHead`: keys `module.model.*` |
//! | `proprio_projector--<step>_checkpoint.pt` | same for `ProprioProjector`: keys `module.fc1.*`, `module.fc2.*` |
//! | `dataset_statistics.json` | the action / proprio bounds per dataset ([`OftNormStats`]) |
//!
//! A folder strata writes keeps the heads inside the safetensors under `action_head.` /
//! `proprio_projector.` instead; then the `.pt` files are not needed.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::config::{LlamaConfig, OftActionConfig, OftConfig, VitConfig};
use super::stats::OftNormStats;
use super::vit::Vit;
use super::Oft;
use crate::checkpoint::{check_tensors, record_params, Checkpoint, ParamSpec, TensorInfo};
use crate::error::bail_config;
use crate::{Error, Result};

/// Name prefix of the action head (`action_head.` in the fixtures and strata's folders).
pub const ACTION_HEAD: &str = "action_head";
/// Name prefix of the proprio projector.
pub const PROPRIO_PROJECTOR: &str = "proprio_projector";
/// The VLA's `lm_head`: in every checkpoint, never read (the L1 path ignores logits).
const LM_HEAD: &str = "language_model.lm_head.weight";

fn default_vision_backbone_id() -> String {
    "dinosiglip-vit-so-224px".into()
}
fn default_llm_backbone_id() -> String {
    "llama2-7b-pure".into()
}
fn default_arch_specifier() -> String {
    "no-align+fused-gelu-mlp".into()
}
fn default_resize() -> String {
    "resize-naive".into()
}
fn default_pad_token_id() -> usize {
    32_000
}
fn default_pad_to_multiple_of() -> usize {
    64
}

/// `OpenVLAConfig` (`prismatic/extern/hf/configuration_prismatic.py`) as a released
/// `config.json` holds it. Fields strata does not need (`architectures`, `auto_map`,
/// `torch_dtype`, …) are kept in `other`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OpenVlaConfig {
    #[serde(default = "default_vision_backbone_id")]
    pub vision_backbone_id: String,
    #[serde(default = "default_llm_backbone_id")]
    pub llm_backbone_id: String,
    #[serde(default = "default_arch_specifier")]
    pub arch_specifier: String,
    #[serde(default)]
    pub use_fused_vision_backbone: Option<bool>,
    #[serde(default = "default_resize")]
    pub image_resize_strategy: String,
    #[serde(default)]
    pub text_config: Option<LlamaConfig>,
    #[serde(default = "default_pad_token_id")]
    pub pad_token_id: usize,
    #[serde(default = "default_pad_to_multiple_of")]
    pub pad_to_multiple_of: usize,
    #[serde(default)]
    pub timm_model_ids: Option<Vec<String>>,
    #[serde(default)]
    pub timm_override_act_layers: Option<Vec<Option<String>>>,
    #[serde(default)]
    pub image_sizes: Option<Vec<usize>>,
    #[serde(default)]
    pub norm_stats: Option<serde_json::Value>,
    /// strata's own field (not in OpenVLA): explicit ViT sizes for models that are not the
    /// released timm ones (tests, small trained models). Absent = read from `timm_model_ids`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strata_vision: Option<[VitConfig; 2]>,
    /// strata's own field: OFT's action constants. Absent = LIBERO ([`OftActionConfig::libero`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strata_action: Option<OftActionConfig>,
    #[serde(flatten)]
    pub other: BTreeMap<String, serde_json::Value>,
}

impl OpenVlaConfig {
    pub fn from_json(text: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::Config(format!("OpenVLA config.json: {e}")))
    }

    /// The model these fields describe. Only the fused DINOv2 + SigLIP backbone with the fused
    /// GELU MLP projector and a Llama-2 decoder is supported (every released OFT model).
    pub fn oft_config(&self) -> Result<OftConfig> {
        if !self.vision_backbone_id.starts_with("dinosiglip") {
            bail_config!(
                "vision_backbone_id {:?} is not supported (dinosiglip-* only)",
                self.vision_backbone_id
            );
        }
        if self.use_fused_vision_backbone == Some(false) {
            bail_config!("use_fused_vision_backbone = false is not supported");
        }
        if !self.arch_specifier.ends_with("fused-gelu-mlp") {
            bail_config!(
                "arch_specifier {:?} is not supported (…fused-gelu-mlp only)",
                self.arch_specifier
            );
        }
        if !self.llm_backbone_id.starts_with("llama2") {
            bail_config!(
                "llm_backbone_id {:?} is not supported (llama2-* only)",
                self.llm_backbone_id
            );
        }
        if let Some(acts) = &self.timm_override_act_layers {
            if let Some(a) = acts.iter().flatten().next() {
                bail_config!("timm_override_act_layers {a:?} is not supported (exact GELU only)");
            }
        }
        let mut text = self
            .text_config
            .clone()
            .unwrap_or_else(LlamaConfig::llama2_7b_openvla);
        text.pad_token_id.get_or_insert(self.pad_token_id);
        // transformers' rule, made explicit: no `num_key_value_heads` means one per head.
        text.num_key_value_heads = Some(text.kv_heads());
        let [featurizer, fused_featurizer] = match &self.strata_vision {
            Some(v) => v.clone(),
            None => self.timm_vits()?,
        };
        let cfg = OftConfig {
            featurizer,
            fused_featurizer,
            text_config: text,
            action: self.strata_action.clone().unwrap_or_default(),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn timm_vits(&self) -> Result<[VitConfig; 2]> {
        let ids = self.timm_model_ids.clone().unwrap_or_else(|| {
            vec![
                "vit_large_patch14_reg4_dinov2.lvd142m".into(),
                "vit_so400m_patch14_siglip_224".into(),
            ]
        });
        let sizes = self.image_sizes.clone().unwrap_or_else(|| vec![224, 224]);
        match (ids.as_slice(), sizes.as_slice()) {
            ([a, b], [sa, sb]) => Ok([
                VitConfig::from_timm_id(a, *sa)?,
                VitConfig::from_timm_id(b, *sb)?,
            ]),
            _ => bail_config!(
                "timm_model_ids {ids:?} / image_sizes {sizes:?}: the fused backbone needs two of each"
            ),
        }
    }
}

/// The files of one OFT checkpoint folder (see the module docs), found by name.
#[derive(Debug, Clone)]
pub struct OftCheckpointFiles {
    pub dir: PathBuf,
    pub config: PathBuf,
    /// `None`: the heads are inside the VLA safetensors (a strata folder).
    pub action_head: Option<PathBuf>,
    pub proprio_projector: Option<PathBuf>,
    pub dataset_statistics: Option<PathBuf>,
}

impl OftCheckpointFiles {
    /// Finds the files in `dir`. A `*--<step>_checkpoint.pt` head must be unique (two steps
    /// side by side are an error naming both).
    pub fn find(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let io = |source| Error::Io {
            path: dir.display().to_string(),
            source,
        };
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .map_err(io)?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        let config = dir.join("config.json");
        if !config.is_file() {
            bail_config!("{}: no config.json (OpenVLA's HF config)", dir.display());
        }
        let head = |stem: &str| -> Result<Option<PathBuf>> {
            let found: Vec<&String> = names
                .iter()
                .filter(|n| n.starts_with(&format!("{stem}--")) && n.ends_with("_checkpoint.pt"))
                .collect();
            match found.as_slice() {
                [] => Ok(None),
                [one] => Ok(Some(dir.join(one))),
                many => bail_config!(
                    "{}: several {stem} checkpoints ({many:?}); keep one",
                    dir.display()
                ),
            }
        };
        let stats = dir.join("dataset_statistics.json");
        Ok(Self {
            action_head: head(ACTION_HEAD)?,
            proprio_projector: head(PROPRIO_PROJECTOR)?,
            dataset_statistics: stats.is_file().then_some(stats),
            config,
            dir,
        })
    }
}

/// A `torch.save`d head (`module.` + names) as tensors under `prefix.`.
fn read_head(path: &Path, prefix: &str) -> Result<HashMap<String, Tensor>> {
    let tensors = candle_core::pickle::read_all(path).map_err(|e| {
        Error::Config(format!(
            "{}: not a readable torch.save file: {e}",
            path.display()
        ))
    })?;
    Ok(tensors
        .into_iter()
        .map(|(k, t)| {
            let k = k.strip_prefix("module.").unwrap_or(&k).to_string();
            (format!("{prefix}.{k}"), t)
        })
        .collect())
}

impl Oft {
    /// Every tensor of the official state dicts for this config — the VLA's
    /// `OpenVLAForActionPrediction.state_dict()` plus `action_head.*` and `proprio_projector.*`
    /// — including those that cannot change OFT's outputs ([`Self::unused_params`]).
    pub fn param_spec(cfg: &OftConfig) -> Result<ParamSpec> {
        let mut spec = Self::used_params(cfg)?;
        spec.extend(Self::unused_params(cfg)?);
        Ok(spec)
    }

    /// The tensors OFT reads.
    pub fn used_params(cfg: &OftConfig) -> Result<ParamSpec> {
        cfg.validate()?;
        record_params(|vb| Self::build(cfg, vb).map_err(|e| candle_core::Error::Msg(e.to_string())))
    }

    /// The tensors a checkpoint holds that OFT never reads: the ViT blocks after the output
    /// block, the ViT final norms, SigLIP's `attn_pool` and `lm_head`.
    pub fn unused_params(cfg: &OftConfig) -> Result<ParamSpec> {
        let mut spec = Vit::unused_params(&cfg.featurizer, "vision_backbone.featurizer.")?;
        spec.extend(Vit::unused_params(
            &cfg.fused_featurizer,
            "vision_backbone.fused_featurizer.",
        )?);
        let t = &cfg.text_config;
        spec.insert(LM_HEAD.into(), vec![t.vocab_size, t.hidden_size]);
        Ok(spec)
    }

    /// Loads OFT from a VLA checkpoint and the heads (inside it, or `heads` read from the
    /// `.pt` files), after checking the whole set by name and shape: every missing,
    /// unexpected or mis-shaped tensor is named. Tensors under `others` prefixes belong to
    /// other modules (StrataVLA's adapters) and are skipped.
    pub fn from_checkpoint(
        cfg: &OftConfig,
        ckpt: &Checkpoint,
        heads: HashMap<String, Tensor>,
        dtype: DType,
        device: &Device,
        others: &[&str],
    ) -> Result<Self> {
        check_vla_tensors(cfg, ckpt, &heads, others)?;
        let vla = ckpt.var_builder(dtype, device);
        if heads.is_empty() {
            return Self::new(cfg, vla);
        }
        let heads = VarBuilder::from_tensors(heads, dtype, device);
        cfg.validate()?;
        Self::build_split(cfg, vla, heads)
    }

    /// Loads a checkpoint folder ([`OftCheckpointFiles`]) and its normalization statistics
    /// (`dataset_statistics.json`, else `config.json`'s `norm_stats`; `unnorm_key` picks the
    /// dataset, required when there are several).
    pub fn from_pretrained(
        dir: impl AsRef<Path>,
        unnorm_key: Option<&str>,
        dtype: DType,
        device: &Device,
    ) -> Result<(Self, OftNormStats)> {
        Self::from_pretrained_sharing(dir, unnorm_key, dtype, device, &[])
    }

    /// [`Self::from_pretrained`] for a folder whose safetensors also hold other modules'
    /// tensors under `others` prefixes (StrataVLA's `geometry_adapters.` / `geometry_router.`).
    pub fn from_pretrained_sharing(
        dir: impl AsRef<Path>,
        unnorm_key: Option<&str>,
        dtype: DType,
        device: &Device,
        others: &[&str],
    ) -> Result<(Self, OftNormStats)> {
        let OftFolder {
            files,
            vla_cfg,
            cfg,
            ckpt,
            heads,
        } = OftFolder::open(dir.as_ref())?;
        let model = Self::from_checkpoint(&cfg, &ckpt, heads, dtype, device, others)?;
        let read = |p: &Path| {
            std::fs::read_to_string(p).map_err(|source| Error::Io {
                path: p.display().to_string(),
                source,
            })
        };
        let proprio_dim = cfg.action.use_proprio.then_some(cfg.action.proprio_dim);
        let stats_text = match (&files.dataset_statistics, &vla_cfg.norm_stats) {
            (Some(p), _) => read(p)?,
            (None, Some(v)) => v.to_string(),
            (None, None) => bail_config!(
                "{}: no dataset_statistics.json and no norm_stats in config.json",
                files.dir.display()
            ),
        };
        let stats =
            OftNormStats::from_json(&stats_text, unnorm_key, cfg.action.action_dim, proprio_dim)?;
        Ok((model, stats))
    }

    /// The tensors of a checkpoint folder that OFT reads ([`Self::used_params`]) in f32 on
    /// `device`, under their official names (the heads under `action_head.` /
    /// `proprio_projector.` wherever they are stored), after the same checks as
    /// [`Self::from_pretrained_sharing`]; with the folder's config and `config.json` text. What
    /// training starts from (`strata train --init` an OFT folder).
    pub fn used_tensors(
        dir: impl AsRef<Path>,
        device: &Device,
        others: &[&str],
    ) -> Result<(OftConfig, String, HashMap<String, Tensor>)> {
        let folder = OftFolder::open(dir.as_ref())?;
        check_vla_tensors(&folder.cfg, &folder.ckpt, &folder.heads, others)?;
        let vb = folder.ckpt.var_builder(DType::F32, device);
        let mut tensors = HashMap::new();
        for (name, shape) in Self::used_params(&folder.cfg)? {
            let t = match folder.heads.get(&name) {
                Some(t) => t.to_dtype(DType::F32)?.to_device(device)?,
                None => vb.get(shape.as_slice(), &name)?,
            };
            tensors.insert(name, t);
        }
        let text = std::fs::read_to_string(&folder.files.config).map_err(|source| Error::Io {
            path: folder.files.config.display().to_string(),
            source,
        })?;
        Ok((folder.cfg, text, tensors))
    }
}

/// Checks a VLA checkpoint plus separately read heads against [`Oft::param_spec`]: every
/// missing, unexpected or mis-shaped tensor, and a head stored twice, is named; tensors under
/// `others` prefixes are skipped.
fn check_vla_tensors(
    cfg: &OftConfig,
    ckpt: &Checkpoint,
    heads: &HashMap<String, Tensor>,
    others: &[&str],
) -> Result<()> {
    let spec = Oft::param_spec(cfg)?;
    let mut infos: Vec<(String, TensorInfo)> = ckpt
        .infos()
        .iter()
        .map(|(k, i)| (k.clone(), i.clone()))
        .collect();
    for (k, t) in heads {
        if ckpt.infos().contains_key(k) {
            bail_config!(
                "{k} is both in {} and in a separate head file",
                ckpt.path().display()
            );
        }
        infos.push((
            k.clone(),
            TensorInfo {
                dtype: t.dtype(),
                shape: t.dims().to_vec(),
            },
        ));
    }
    check_tensors(
        &ckpt.path().display().to_string(),
        infos.iter().map(|(k, i)| (k.as_str(), i.clone())),
        &spec,
        "",
        others,
    )?;
    Ok(())
}

/// An opened checkpoint folder: its files, config, VLA safetensors and the heads read from
/// their `.pt` files (empty when the safetensors hold them).
struct OftFolder {
    files: OftCheckpointFiles,
    vla_cfg: OpenVlaConfig,
    cfg: OftConfig,
    ckpt: Checkpoint,
    heads: HashMap<String, Tensor>,
}

impl OftFolder {
    fn open(dir: &Path) -> Result<Self> {
        let files = OftCheckpointFiles::find(dir)?;
        let text = std::fs::read_to_string(&files.config).map_err(|source| Error::Io {
            path: files.config.display().to_string(),
            source,
        })?;
        let vla_cfg = OpenVlaConfig::from_json(&text)?;
        let cfg = vla_cfg.oft_config()?;
        let ckpt = Checkpoint::open(&files.dir)?;
        let mut heads = HashMap::new();
        for (file, prefix) in [
            (&files.action_head, ACTION_HEAD),
            (&files.proprio_projector, PROPRIO_PROJECTOR),
        ] {
            if let Some(p) = file {
                heads.extend(read_head(p, prefix)?);
            } else if !ckpt
                .infos()
                .keys()
                .any(|k| k.starts_with(&format!("{prefix}.")))
                && (prefix == ACTION_HEAD || cfg.action.use_proprio)
            {
                bail_config!(
                    "{}: no {prefix}--<step>_checkpoint.pt and no {prefix}.* tensors in the \
                     safetensors",
                    files.dir.display()
                );
            }
        }
        Ok(Self {
            files,
            vla_cfg,
            cfg,
            ckpt,
            heads,
        })
    }
}

/// Whether `dir` holds an OpenVLA-OFT checkpoint: its `config.json` is an `OpenVLAConfig`
/// (`model_type: "openvla"` or a `vision_backbone_id`), not π0's.
pub fn is_oft_folder(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join("config.json")) else {
        return false;
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    v.get("model_type").and_then(|m| m.as_str()) == Some("openvla")
        || v.get("vision_backbone_id").is_some()
}
