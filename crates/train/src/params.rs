//! The trainable StrataVLA: every π0, adapter and router tensor as a [`Var`] under its checkpoint
//! name, the optimizer groups they belong to, and the model each stage trains.
//!
//! Paper Appendix "Two-Stage Optimization": Stage I trains the Geometry Adapters and the router
//! with the base policy frozen; Stage II trains everything except VGGT (which is never part of
//! this store: its memory comes through [`strata_vla::expert::GeometryExpert`] without gradient).
//! A stage's frozen tensors enter the model *detached*, so candle records no weight gradient for
//! them (and cannot change them): Stage I leaves every base tensor bit-identical.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use strata_models::checkpoint::{check_tensors, TensorInfo};
use strata_models::pi0::{Pi0, Pi0Config};
use strata_vla::adapter::GeometryAdapter;
use strata_vla::config::{build_modules, StrataConfig, ADAPTERS_PREFIX, ROUTER_PREFIX};
use strata_vla::router::GeometryRouter;

use crate::config::Precision;
use crate::{Error, Result};

/// Optimizer groups, each with its own peak learning rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    /// π0: SigLIP, the projector and the PaliGemma language model (embeddings included).
    /// OpenVLA-OFT: the Prismatic VLM (both ViTs, the projector, the Llama).
    Backbone,
    /// π0: the action expert plus the state/action/time projections. OpenVLA-OFT: the L1
    /// action head and the proprio projector (the paper's "Action" column: "the continuous
    /// parallel-decoding head for OpenVLA-OFT").
    ActionExpert,
    /// `geometry_adapters.*`.
    Adapter,
    /// `geometry_router.*`.
    Router,
}

impl Group {
    pub const ALL: [Group; 4] = [
        Group::Backbone,
        Group::ActionExpert,
        Group::Adapter,
        Group::Router,
    ];

    /// The group of a checkpoint tensor name.
    pub fn of(name: &str) -> Group {
        if name.starts_with(&format!("{ADAPTERS_PREFIX}.")) {
            Group::Adapter
        } else if name.starts_with(&format!("{ROUTER_PREFIX}.")) {
            Group::Router
        } else if name.starts_with("paligemma_with_expert.paligemma.")
            || OFT_BACKBONE.iter().any(|p| name.starts_with(p))
        {
            Group::Backbone
        } else {
            // gemma_expert.*, state_proj, action_in_proj, action_time_mlp_*, action_out_proj
            Group::ActionExpert
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Group::Backbone => "backbone",
            Group::ActionExpert => "action_expert",
            Group::Adapter => "adapter",
            Group::Router => "router",
        }
    }
}

/// OpenVLA-OFT's VLM prefixes (`OpenVLAForActionPrediction` names).
const OFT_BACKBONE: [&str; 3] = ["vision_backbone.", "projector.", "language_model."];

/// Whether AdamW's weight decay applies: not to biases, norm weights (LayerNorm / RMSNorm) or
/// the scalar gates γ, w_text, w_vis, b (paper Appendix, optimizer details).
pub fn decays(name: &str) -> bool {
    let leaf = name.rsplit('.').next().unwrap_or(name);
    let parent = name
        .rsplit('.')
        .nth(1)
        .map(|p| p.to_ascii_lowercase())
        .unwrap_or_default();
    let is_norm = parent.contains("norm");
    let is_gate = matches!(leaf, "gamma" | "w_text" | "w_vis")
        || (Group::of(name) == Group::Router && leaf == "b");
    !(leaf == "bias" || (is_norm && leaf == "weight") || is_gate)
}

/// Whether a π0 tensor can influence the training loss. The loss reads only the action
/// expert's output; the prefix stream's last layer contributes just its keys and values, so its
/// query and output projections, its post-attention norm and MLP, and the prefix's final norm
/// never reach the loss (PyTorch leaves them without a gradient too). An adapter after the last
/// prefix layer would not reach it either (and does not change actions at inference).
pub fn reaches_loss(name: &str, prefix_depth: usize) -> bool {
    let lm = "paligemma_with_expert.paligemma.model.language_model.";
    let Some(rest) = name.strip_prefix(lm) else {
        let last_adapter = format!("{ADAPTERS_PREFIX}.{}.", prefix_depth.saturating_sub(1));
        return !name.starts_with(&last_adapter);
    };
    if rest.starts_with("norm.") {
        return false;
    }
    let last = format!("layers.{}.", prefix_depth.saturating_sub(1));
    let Some(inner) = rest.strip_prefix(&last) else {
        return true;
    };
    !(inner.starts_with("self_attn.q_proj.")
        || inner.starts_with("self_attn.o_proj.")
        || inner.starts_with("post_attention_layernorm.")
        || inner.starts_with("mlp."))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Stage {
    /// Base policy frozen: adapters + router.
    #[serde(rename = "I")]
    One,
    /// Everything except VGGT.
    #[serde(rename = "II")]
    Two,
}

impl Stage {
    pub fn trains(self, g: Group) -> bool {
        match self {
            Stage::One => matches!(g, Group::Adapter | Group::Router),
            Stage::Two => true,
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Stage::One => "I",
            Stage::Two => "II",
        }
    }
}

/// `tensors` as f32 variables on `device`, after checking the set is exactly `spec` (each
/// missing, unexpected or mis-shaped tensor named; `what` says whose they are).
pub(crate) fn checked_vars(
    what: &str,
    tensors: HashMap<String, Tensor>,
    spec: &strata_models::checkpoint::ParamSpec,
    device: &Device,
) -> Result<BTreeMap<String, Var>> {
    let infos = tensors.iter().map(|(k, t)| {
        (
            k.as_str(),
            TensorInfo {
                shape: t.dims().to_vec(),
                dtype: t.dtype(),
            },
        )
    });
    check_tensors(what, infos, spec, "", &[])?;
    tensors
        .into_iter()
        .map(|(k, t)| {
            let t = t.to_dtype(DType::F32)?.to_device(device)?;
            Ok((k, Var::from_tensor(&t)?))
        })
        .collect()
}

/// π0 + adapters + router as one stage builds them.
pub struct StageModel {
    pub pi0: Pi0,
    pub adapters: BTreeMap<usize, GeometryAdapter>,
    pub router: GeometryRouter,
}

/// Every trainable tensor of a StrataVLA, by checkpoint name, on the device training runs on.
///
/// Training keeps f32 master weights and computes in f32 (AdamW moments too): candle has no
/// autocast, and bf16 weights would lose updates below their 8-bit significand.
pub struct ParamStore {
    vars: BTreeMap<String, Var>,
    pi0_cfg: Pi0Config,
    strata_cfg: StrataConfig,
    device: Device,
}

impl ParamStore {
    /// [`Self::new_on`] the CPU (tests and CPU-only tools).
    pub fn new(
        tensors: HashMap<String, Tensor>,
        pi0_cfg: Pi0Config,
        strata_cfg: StrataConfig,
    ) -> Result<Self> {
        Self::new_on(tensors, pi0_cfg, strata_cfg, &Device::Cpu)
    }

    /// From tensors under their checkpoint names; the set must be exactly π0's, the adapters'
    /// and the router's (each missing, unexpected or mis-shaped tensor is named). Converted to
    /// f32 and moved to `device`.
    pub fn new_on(
        tensors: HashMap<String, Tensor>,
        pi0_cfg: Pi0Config,
        strata_cfg: StrataConfig,
        device: &Device,
    ) -> Result<Self> {
        let mut spec = Pi0::used_params(&pi0_cfg)?;
        spec.extend(strata_cfg.param_spec()?);
        let vars = checked_vars("training parameters", tensors, &spec, device)?;
        Ok(Self {
            vars,
            pi0_cfg,
            strata_cfg,
            device: device.clone(),
        })
    }

    /// From a checkpoint folder (`config.json` + weights, single or sharded, any official π0
    /// layout). A StrataVLA checkpoint (`strata_config.json` beside it) brings its adapters and
    /// router; a π0-only one gets fresh ones as the paper initialises them (W_up = 0, so the
    /// start is exactly the base policy) for a geometry memory of width `geometry_dim`.
    /// Returns the store and π0's `config.json` text. On the CPU; see [`Self::from_checkpoint_on`].
    pub fn from_checkpoint(dir: &Path, geometry_dim: usize, seed: u64) -> Result<(Self, String)> {
        Self::from_checkpoint_on(dir, geometry_dim, seed, &Device::Cpu)
    }

    /// [`Self::from_checkpoint`] with the variables on `device`.
    pub fn from_checkpoint_on(
        dir: &Path,
        geometry_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Result<(Self, String)> {
        let fresh = FreshModules {
            geometry_dim,
            seed,
            layers: None,
        };
        Self::from_checkpoint_fresh(dir, fresh, device)
    }

    /// [`Self::from_checkpoint_on`] with fresh modules made as `fresh` says.
    pub fn from_checkpoint_fresh(
        dir: &Path,
        fresh: FreshModules<'_>,
        device: &Device,
    ) -> Result<(Self, String)> {
        use strata_models::checkpoint::Checkpoint;
        let read = |name: &str| -> Result<String> {
            let p = dir.join(name);
            std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))
        };
        let cfg_text = read("config.json")?;
        let pi0_cfg = Pi0Config::from_config_json(&cfg_text)?;
        let ckpt = Checkpoint::open(dir)?;
        let ours = [format!("{ADAPTERS_PREFIX}."), format!("{ROUTER_PREFIX}.")];
        let names = Pi0::checkpoint_names(&pi0_cfg, &ckpt, &[&ours[0], &ours[1]])?;
        let vb = ckpt.var_builder_renamed(names, DType::F32, device);
        let mut tensors = HashMap::new();
        for (name, shape) in Pi0::used_params(&pi0_cfg)? {
            let t = vb.get(shape.as_slice(), &name)?;
            tensors.insert(name, t);
        }
        let p = &pi0_cfg.paligemma;
        let default = || StrataConfig::new(p.width, p.depth, fresh.geometry_dim);
        let strata_cfg = strata_modules(dir, default, fresh, device, &mut tensors)?;
        Ok((
            Self::new_on(tensors, pi0_cfg, strata_cfg, device)?,
            cfg_text,
        ))
    }

    pub fn pi0_config(&self) -> &Pi0Config {
        &self.pi0_cfg
    }

    pub fn strata_config(&self) -> &StrataConfig {
        &self.strata_cfg
    }

    /// Records which geometry expert the run trains with, so its checkpoints name it.
    pub fn set_geometry_expert(&mut self, expert: strata_vla::expert::ExpertConfig) {
        self.strata_cfg.geometry_expert = expert;
    }

    /// Where the variables live: batches, noise and times of this store's updates go there.
    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// The (name, variable) pairs `stage` trains: those of its groups that reach the loss
    /// ([`reaches_loss`]).
    pub fn trainable(&self, stage: Stage) -> Vec<(String, Var)> {
        self.vars
            .iter()
            .filter(|(k, _)| self.is_trained(stage, k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Whether `stage` trains the tensor `name`.
    pub fn is_trained(&self, stage: Stage, name: &str) -> bool {
        stage.trains(Group::of(name)) && reaches_loss(name, self.pi0_cfg.paligemma.depth)
    }

    /// The model of `stage`: its trainable tensors are the variables themselves, the others
    /// detached views of them (no gradient, no update).
    pub fn build(&self, stage: Stage) -> Result<StageModel> {
        self.build_in(stage, Precision::F32)
    }

    /// [`Self::build`] in `precision` (autocast): every module casts the f32 variables to its
    /// dtype as it is built, and the casts carry the gradients back to the f32 variables.
    pub fn build_in(&self, stage: Stage, precision: Precision) -> Result<StageModel> {
        self.assemble(|name| self.is_trained(stage, name), precision)
    }

    /// The model with every tensor detached: evaluation without a graph (fused kernels).
    pub fn build_frozen(&self) -> Result<StageModel> {
        self.build_frozen_in(Precision::F32)
    }

    /// [`Self::build_frozen`] in `precision`.
    pub fn build_frozen_in(&self, precision: Precision) -> Result<StageModel> {
        self.assemble(|_| false, precision)
    }

    fn assemble(&self, tracked: impl Fn(&str) -> bool, precision: Precision) -> Result<StageModel> {
        let map: HashMap<String, Tensor> = self
            .vars
            .iter()
            .map(|(k, v)| {
                let t = if tracked(k) {
                    v.as_tensor().clone()
                } else {
                    v.as_tensor().detach()
                };
                (k.clone(), t)
            })
            .collect();
        let vb = VarBuilder::from_tensors(map, precision.policy.dtype(), &self.device);
        let pi0 = Pi0::new(&self.pi0_cfg, vb.clone())?;
        let (adapters, router) =
            build_modules(&self.strata_cfg, vb.to_dtype(precision.adapters.dtype()))?;
        Ok(StageModel {
            pi0,
            adapters,
            router,
        })
    }

    /// Current values (detached), e.g. for saving.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect()
    }

    /// Overwrites every variable from `tensors` (same names and shapes, any device; used by
    /// `--resume`).
    pub fn assign(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        self.assign_where(tensors, |_| true)
    }

    /// Only π0's tensors (a plain π0 checkpoint, from a run with geometry disabled); the
    /// adapters and the router keep their values.
    pub fn assign_pi0(&self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        self.assign_where(tensors, is_base_tensor)
    }

    fn assign_where(
        &self,
        tensors: &HashMap<String, Tensor>,
        wanted: impl Fn(&str) -> bool,
    ) -> Result<()> {
        assign_vars(&self.vars, tensors, wanted, &self.device)
    }

    /// Saves π0's tensors only: a plain π0 checkpoint (what a run with geometry disabled is).
    pub fn save_pi0(&self, path: &Path) -> Result<()> {
        let mut t = self.tensors();
        t.retain(|k, _| is_base_tensor(k));
        crate::io::save_safetensors(path, &t)
    }

    /// Saves every tensor (safetensors, checkpoint names) to `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::io::save_safetensors(path, &self.tensors())
    }
}

/// How fresh StrataVLA modules are made: the geometry memory's width, the seed of their
/// weights, and the layers they follow (`None`: the base's default, the paper's layers that
/// exist).
#[derive(Debug, Clone, Copy)]
pub struct FreshModules<'a> {
    pub geometry_dim: usize,
    pub seed: u64,
    pub layers: Option<&'a [usize]>,
}

/// The StrataVLA modules training starts from, their tensors added to `tensors`: those of
/// checkpoint folder `dir` when it has a `strata_config.json` (checked against its weights), else
/// `fresh()`'s, initialised as the paper does (W_up = 0, so the start is exactly the base
/// policy), after `layers` instead of its default layers when given (an error with a
/// `strata_config.json`, whose layers are fixed). Their memory width must be the geometry
/// expert's `geometry_dim`.
pub(crate) fn strata_modules(
    dir: &Path,
    default: impl FnOnce() -> StrataConfig,
    fresh: FreshModules<'_>,
    device: &Device,
    tensors: &mut HashMap<String, Tensor>,
) -> Result<StrataConfig> {
    use strata_models::checkpoint::Checkpoint;
    let path = dir.join(strata_vla::config::STRATA_CONFIG_FILE);
    let FreshModules {
        geometry_dim,
        seed,
        layers,
    } = fresh;
    let cfg = if path.is_file() {
        let cfg: StrataConfig = crate::io::read_json(&path)?;
        if let Some(l) = layers.filter(|l| *l != cfg.layers.as_slice()) {
            return Err(Error::Config(format!(
                "adapter layers {l:?} were asked for, but {} fixes {:?} (they apply to fresh adapters only)",
                path.display(),
                cfg.layers
            )));
        }
        let ckpt = Checkpoint::open(dir)?;
        cfg.check_checkpoint(&ckpt)?;
        let vb = ckpt.var_builder(DType::F32, device);
        for (name, shape) in cfg.param_spec()? {
            let t = vb.get(shape.as_slice(), &name)?;
            tensors.insert(name, t);
        }
        cfg
    } else {
        let mut cfg = default();
        if let Some(l) = layers {
            cfg.layers = l.to_vec();
        }
        tensors.extend(strata_vla::random::init_strata_tensors(&cfg, seed, true)?);
        cfg
    };
    if cfg.adapter.geometry_dim != geometry_dim {
        return Err(Error::Config(format!(
            "{}: adapters expect geometry width {}, the geometry expert gives {geometry_dim}",
            path.display(),
            cfg.adapter.geometry_dim
        )));
    }
    Ok(cfg)
}

/// Overwrites the `wanted` variables from `tensors`, which must hold exactly those (same names
/// and shapes, any device and dtype): each missing, mis-shaped or unexpected tensor is named.
pub(crate) fn assign_vars(
    vars: &BTreeMap<String, Var>,
    tensors: &HashMap<String, Tensor>,
    wanted: impl Fn(&str) -> bool,
    device: &Device,
) -> Result<()> {
    for (k, v) in vars.iter().filter(|(k, _)| wanted(k)) {
        let Some(t) = tensors.get(k) else {
            return Err(Error::Input(format!("missing tensor {k}")));
        };
        if t.dims() != v.dims() {
            return Err(Error::Input(format!(
                "tensor {k}: shape {:?}, expected {:?}",
                t.dims(),
                v.dims()
            )));
        }
        v.set(&t.to_dtype(DType::F32)?.to_device(device)?)?;
    }
    if let Some(extra) = tensors
        .keys()
        .find(|k| !(wanted(k) && vars.contains_key(*k)))
    {
        return Err(Error::Input(format!("unexpected tensor {extra}")));
    }
    Ok(())
}

/// Whether `name` is a base policy's tensor (not an adapter's or the router's).
pub(crate) fn is_base_tensor(name: &str) -> bool {
    !matches!(Group::of(name), Group::Adapter | Group::Router)
}
