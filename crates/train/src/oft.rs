//! Training StrataVLA on OpenVLA-OFT: OFT's own objective, finetune.py's L1 loss on the
//! normalized action chunk (paper, "We preserve the native action objective of each base model
//! … continuous ℓ1 regression for OpenVLA-OFT"), plus the router's weak-supervision BCE, with
//! the two stages of the π0 trainer (Stage I: adapters + router, the base frozen and detached;
//! Stage II: everything but the geometry expert) and the paper's OFT optimization row.
//!
//! `L = L1 + λ·BCE(α, y_gate)`. α gates the adapters as on π0 ([`Gate`]): forced to 1 during
//! the router warm-up (with the quality gate), the router's continuous α afterwards.
//!
//! What is here: the parameter store, the stage model, the loss, one AdamW update, and
//! [`OftLearner`], which puts them and [`OftData`] under the shared two-stage loop
//! (`crate::trainer::train_with`, `strata train --init <OFT folder>`).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use strata_models::oft::{Oft, OftConfig, OftInputs};
use strata_models::pi0::FlowMatchingSampler;
use strata_models::pi0::PrefixHook;
use strata_vla::adapter::{GeometryAdapter, GeometryInjection};
use strata_vla::config::{build_modules, StrataConfig};
use strata_vla::oft_policy::router_alpha;
use strata_vla::router::{GeometryRouter, HeadDropout};

use crate::config::{GroupLrs, Precision, StageConfig, TrainConfig};
use crate::episodes::Episodes;
use crate::forward::{gate_bce, Gate, LossOut};
use crate::learner::{CheckpointFiles, Learner, Objective, StepContext, StepLosses};
use crate::oft_data::OftData;
use crate::optim::{AdamW, UpdateStats};
use crate::params::{
    assign_vars, checked_vars, is_base_tensor, strata_modules, FreshModules, Group, Stage,
};
use crate::{Error, Result};

/// Table `tab:optimization_details`, row "LIBERO / OpenVLA-OFT" (paper lines 667–685), batch
/// 128 in both stages: Stage I 8K updates (GA 1.0e-4, router 3.0e-4, warm-up 500), Stage II
/// 72K (backbone 1.0e-5, action 3.0e-5, GA 5.0e-5, router 1.0e-4, warm-up 1,000).
pub fn paper_stages() -> (StageConfig, StageConfig) {
    let one = StageConfig {
        steps: 8_000,
        warmup: 500,
        lr: GroupLrs {
            backbone: 0.0,
            action_expert: 0.0,
            adapter: 1.0e-4,
            router: 3.0e-4,
        },
    };
    let two = StageConfig {
        steps: 72_000,
        warmup: 1_000,
        lr: GroupLrs {
            backbone: 1.0e-5,
            action_expert: 3.0e-5,
            adapter: 5.0e-5,
            router: 1.0e-4,
        },
    };
    (one, two)
}

/// Batch size of the paper's OFT row.
pub const PAPER_BATCH: usize = 128;

/// Every trainable tensor of StrataVLA on OFT (the OFT tensors that reach its outputs, the
/// adapters and the router) as f32 variables under their checkpoint names.
pub struct OftParamStore {
    vars: BTreeMap<String, Var>,
    oft_cfg: OftConfig,
    strata_cfg: StrataConfig,
    device: Device,
}

/// Whether a tensor of the store can influence OFT's loss. Everything OFT reads does, except an
/// adapter after the Llama's last layer: it changes image-patch rows after the last attention,
/// which no action row reads (π0's trainer drops the same adapter, `crate::params::reaches_loss`).
pub fn reaches_loss(name: &str, depth: usize) -> bool {
    let last = format!(
        "{}.{}.",
        strata_vla::config::ADAPTERS_PREFIX,
        depth.saturating_sub(1)
    );
    !name.starts_with(&last)
}

/// OFT + adapters + router as one stage builds them.
pub struct OftStageModel {
    pub oft: Oft,
    pub adapters: BTreeMap<usize, GeometryAdapter>,
    pub router: GeometryRouter,
}

impl OftParamStore {
    /// From tensors under their checkpoint names: exactly [`Oft::used_params`] plus the
    /// adapters and the router (each missing, unexpected or mis-shaped tensor is named); the
    /// checkpoint's unused tensors (`lm_head`, the last ViT blocks …) are not trained and must
    /// not be passed.
    pub fn new(
        tensors: HashMap<String, Tensor>,
        oft_cfg: OftConfig,
        strata_cfg: StrataConfig,
        device: &Device,
    ) -> Result<Self> {
        let t = &oft_cfg.text_config;
        strata_cfg.check_fits(
            "OFT's Llama",
            t.num_hidden_layers,
            t.hidden_size,
            strata_cfg.adapter.geometry_dim,
        )?;
        let mut spec = Oft::used_params(&oft_cfg)?;
        spec.extend(strata_cfg.param_spec()?);
        let vars = checked_vars("OFT training parameters", tensors, &spec, device)?;
        Ok(Self {
            vars,
            oft_cfg,
            strata_cfg,
            device: device.clone(),
        })
    }

    /// From an OFT checkpoint folder (`Oft::used_tensors`: released `.pt` heads or strata's
    /// single safetensors). A StrataVLA folder (`strata_config.json` beside it) brings its
    /// adapters and router; a plain OFT one gets fresh ones as the paper initialises them
    /// (W_up = 0, so training starts from exactly OFT) as `fresh` says: by default after the
    /// Llama layers of {4, 15, 24} that exist. Returns the store and the folder's `config.json`
    /// text.
    pub fn from_checkpoint(
        dir: &Path,
        fresh: FreshModules<'_>,
        device: &Device,
    ) -> Result<(Self, String)> {
        use strata_vla::config::{ADAPTERS_PREFIX, ROUTER_PREFIX};
        let ours = [format!("{ADAPTERS_PREFIX}."), format!("{ROUTER_PREFIX}.")];
        let (oft_cfg, config_json, mut tensors) =
            Oft::used_tensors(dir, device, &[&ours[0], &ours[1]])?;
        let t = &oft_cfg.text_config;
        let default =
            || StrataConfig::openvla_oft(t.hidden_size, t.num_hidden_layers, fresh.geometry_dim);
        let strata_cfg = strata_modules(dir, default, fresh, device, &mut tensors)?;
        Ok((
            Self::new(tensors, oft_cfg, strata_cfg, device)?,
            config_json,
        ))
    }

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// Overwrites the variables from a `model.safetensors` that [`Self::save_weights`] wrote
    /// (its never-read tensors are skipped); without `geometry` a base-only one, and the
    /// adapters and router keep their values.
    pub fn assign(&self, tensors: &HashMap<String, Tensor>, geometry: bool) -> Result<()> {
        let unused = Oft::unused_params(&self.oft_cfg)?;
        let mut used = tensors.clone();
        used.retain(|k, _| !unused.contains_key(k));
        let wanted = |k: &str| geometry || is_base_tensor(k);
        assign_vars(&self.vars, &used, wanted, &self.device)
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn strata_config(&self) -> &StrataConfig {
        &self.strata_cfg
    }

    /// Records the geometry expert the run trains with (written to strata_config.json).
    pub fn set_geometry_expert(&mut self, expert: strata_vla::expert::ExpertConfig) {
        self.strata_cfg.geometry_expert = expert;
    }

    pub fn oft_config(&self) -> &OftConfig {
        &self.oft_cfg
    }

    /// Writes the weights as one `model.safetensors` that `Oft::from_pretrained` /
    /// `StrataOft::open` read (the heads under `action_head.` / `proprio_projector.` inside it):
    /// every variable, plus the checkpoint tensors OFT never reads (`Oft::unused_params`) as
    /// zeros, so the file holds the official key set. The folder's other files (config.json,
    /// dataset_statistics.json, tokenizer.json, strata_config.json) are the caller's.
    /// Without `geometry` the adapters and the router are left out: a plain OFT folder.
    pub fn save_weights(&self, path: &Path, geometry: bool) -> Result<()> {
        let mut tensors: HashMap<String, Tensor> = self
            .vars
            .iter()
            .filter(|(k, _)| geometry || is_base_tensor(k))
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().to_device(&Device::Cpu)?)))
            .collect::<Result<_>>()?;
        for (name, shape) in Oft::unused_params(&self.oft_cfg)? {
            tensors.insert(name, Tensor::zeros(shape, DType::F32, &Device::Cpu)?);
        }
        crate::io::save_safetensors(path, &tensors)
    }

    /// The (name, variable) pairs `stage` trains: those of its groups that can reach the loss
    /// ([`reaches_loss`]).
    pub fn trainable(&self, stage: Stage) -> Vec<(String, Var)> {
        let depth = self.oft_cfg.text_config.num_hidden_layers;
        self.vars
            .iter()
            .filter(|(k, _)| stage.trains(Group::of(k)) && reaches_loss(k, depth))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// The model `stage` trains: its tensors are the live variables, the others detached
    /// copies (no gradient recorded, so Stage I cannot change the base).
    pub fn model(&self, stage: Stage) -> Result<OftStageModel> {
        self.assemble(|k| stage.trains(Group::of(k)))
    }

    /// Every tensor detached: evaluation without a graph.
    pub fn model_frozen(&self) -> Result<OftStageModel> {
        self.assemble(|_| false)
    }

    fn assemble(&self, tracked: impl Fn(&str) -> bool) -> Result<OftStageModel> {
        let tensors: HashMap<String, Tensor> = self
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
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &self.device);
        let oft = Oft::new(&self.oft_cfg, vb.clone())?;
        let (adapters, router) = build_modules(&self.strata_cfg, vb)?;
        Ok(OftStageModel {
            oft,
            adapters,
            router,
        })
    }
}

/// One OFT training batch.
#[derive(Debug, Clone)]
pub struct OftBatch {
    pub inputs: OftInputs,
    /// `[B, L]` i64: finetune.py's labels (action-token bins at the action slots, STOP, −100).
    pub labels: Tensor,
    /// Normalized actions `[B, chunk, ACTION_DIM]` (the L1 target).
    pub actions: Tensor,
    /// Geometry memory `[B, Ng, Dg]` (no gradient).
    pub memory: Tensor,
    /// Image-quality score `[B]` of the geometry views.
    pub quality: Tensor,
    /// `[B]` gate labels (0/1) and `[B]` 1 where a label exists.
    pub gate_label: Tensor,
    pub gate_labelled: Tensor,
}

impl OftBatch {
    /// The batch on `device` (assembled on the host).
    pub fn to_device(&self, device: &Device) -> Result<OftBatch> {
        let mv = |t: &Tensor| t.to_device(device);
        let i = &self.inputs;
        Ok(OftBatch {
            inputs: OftInputs {
                pixel_values: mv(&i.pixel_values)?,
                input_ids: mv(&i.input_ids)?,
                attention_mask: mv(&i.attention_mask)?,
                proprio: i.proprio.as_ref().map(mv).transpose()?,
            },
            labels: mv(&self.labels)?,
            actions: mv(&self.actions)?,
            memory: mv(&self.memory)?,
            quality: mv(&self.quality)?,
            gate_label: mv(&self.gate_label)?,
            gate_labelled: mv(&self.gate_labelled)?,
        })
    }
}

/// The model's pass over a batch: the normalized chunk it predicts, the router's α and the
/// α the adapters used.
struct OftPass {
    predicted: Tensor,
    router_alpha: Tensor,
    alpha: Tensor,
}

/// The router on the prompt and the projected patches, then the adapters inside the Llama
/// pass with the α `gate` picks.
fn pass(
    model: &OftStageModel,
    batch: &OftBatch,
    gate: Gate,
    dropout: Option<HeadDropout>,
) -> Result<OftPass> {
    let oft = &model.oft;
    let b = batch.labels.dim(0)?;
    if b == 0 {
        return Err(Error::Input("empty batch".into()));
    }
    let prepared = oft.prepare(&batch.inputs, &batch.labels)?;
    let routed = router_alpha(
        oft,
        &model.router,
        &batch.inputs,
        &batch.labels,
        &prepared.embedded.projected_patches,
        &batch.quality,
        dropout,
    )?;
    let dev = prepared.embedded.embeds.device().clone();
    let alpha = gate.alpha(
        &routed.alpha,
        &batch.quality,
        model.router.config().tau_q,
        &dev,
    )?;
    let s = prepared.embedded.embeds.dim(1)?;
    let hook = (gate != Gate::Off).then(|| -> Result<GeometryInjection<'_>> {
        Ok(GeometryInjection::new(
            &model.adapters,
            oft.image_token_mask(b, s)?,
            batch.memory.detach(),
            alpha.clone(),
        ))
    });
    let hook = hook.transpose()?;
    let out = oft.decode(prepared, hook.as_ref().map(|h| h as &dyn PrefixHook))?;
    Ok(OftPass {
        predicted: out.normalized_actions,
        router_alpha: routed.alpha,
        alpha,
    })
}

/// Forward + loss of `batch`: the pass (router, adapters inside the Llama), the L1 head loss
/// and λ·BCE.
pub fn loss(
    model: &OftStageModel,
    batch: &OftBatch,
    gate: Gate,
    gate_weight: f64,
    dropout: Option<HeadDropout>,
) -> Result<LossOut> {
    let p = pass(model, batch, gate, dropout)?;
    let l1 = model.oft.l1_losses(&p.predicted, &batch.actions)?.loss;
    let (gate_loss, labelled) = gate_bce(
        &p.router_alpha,
        &batch.quality,
        &batch.gate_label,
        &batch.gate_labelled,
        model.router.config().tau_q,
    )?;
    let total = match &gate_loss {
        Some(bce) => (&l1 + (bce.to_dtype(l1.dtype())? * gate_weight)?)?,
        None => l1.clone(),
    };
    Ok(LossOut {
        total,
        action: l1,
        gate: gate_loss,
        alpha: p.alpha,
        router_alpha: p.router_alpha,
        labelled,
    })
}

/// Per-sample L1 `[B]` (mean over the chunk and the action dims) of `batch` with `gate`, no
/// dropout: dev loss and per-task gains.
pub fn per_sample_l1(model: &OftStageModel, batch: &OftBatch, gate: Gate) -> Result<Vec<f64>> {
    let p = pass(model, batch, gate, None)?;
    let actions = batch.actions.to_dtype(p.predicted.dtype())?;
    let per = (p.predicted - actions)?.abs()?.mean((1, 2))?;
    Ok(per.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

/// One AdamW update of `stage` on `batch` at the group rates `lrs` (the schedule applied).
pub fn update(
    store: &OftParamStore,
    opt: &mut AdamW,
    stage: Stage,
    batch: &OftBatch,
    gate: Gate,
    gate_weight: f64,
    lrs: &BTreeMap<Group, f64>,
) -> Result<(LossOut, UpdateStats)> {
    let model = store.model(stage)?;
    let out = loss(&model, batch, gate, gate_weight, None)?;
    let grads = out.total.backward()?;
    let stats = opt.step(&grads, lrs)?;
    Ok((out, stats))
}

/// StrataVLA on OFT with its LeRobot data, under the shared loop: L1 regression, no flow draws.
pub struct OftLearner<'a, 'd> {
    pub store: &'a OftParamStore,
    pub data: &'a OftData<'d>,
    /// `None`: the learner cannot write checkpoints (gain measurement).
    pub files: Option<&'a CheckpointFiles>,
}

impl Learner for OftLearner<'_, '_> {
    type Model = OftStageModel;

    fn objective(&self) -> Objective {
        Objective::L1
    }

    fn device(&self) -> &Device {
        self.store.device()
    }

    /// OFT's model builds from f32 variables only, its layers are not checkpointed, and
    /// geometry needs an adapter.
    fn check(&self, cfg: &TrainConfig) -> Result<()> {
        let depth = self.store.oft_config().text_config.num_hidden_layers;
        if cfg.geometry && self.store.strata_config().layers.is_empty() {
            return Err(Error::Config(format!(
                "OFT's Llama has {depth} layers, so none of the paper's adapter layers \
                 {{4, 15, 24}} exists: give the init folder a strata_config.json naming the \
                 layers (`strata checkpoint init --base oft` writes one), or train the baseline \
                 (--no-geometry)"
            )));
        }
        if !cfg.precision.is_f32() {
            return Err(Error::Config(
                "OFT training runs in f32 only (set precision to f32)".into(),
            ));
        }
        if cfg.gradient_checkpointing {
            return Err(Error::Config(
                "gradient checkpointing covers π0's joint layers only; OFT trains without it \
                 (set gradient_checkpointing to false)"
                    .into(),
            ));
        }
        Ok(())
    }

    fn build(&self, stage: Stage, _precision: Precision) -> Result<OftStageModel> {
        self.store.model(stage)
    }

    fn build_frozen(&self, _precision: Precision) -> Result<OftStageModel> {
        self.store.model_frozen()
    }

    fn trainable(&self, stage: Stage) -> Vec<(String, Var)> {
        self.store.trainable(stage)
    }

    fn episodes(&self) -> &Episodes {
        self.data.episodes()
    }

    fn step(
        &self,
        model: &OftStageModel,
        items: &[(usize, usize)],
        ctx: StepContext<'_>,
    ) -> Result<(StepLosses, GradStore)> {
        let batch = self.data.batch(items)?.to_device(self.store.device())?;
        let l = loss(model, &batch, ctx.gate, ctx.gate_weight, ctx.dropout)?;
        let grads = l.total.backward()?;
        Ok((StepLosses::of(&l)?, grads))
    }

    fn per_sample_losses(
        &self,
        model: &OftStageModel,
        items: &[(usize, usize)],
        gate: Gate,
        _flow: &mut FlowMatchingSampler,
    ) -> Result<Vec<f64>> {
        let batch = self.data.batch(items)?.to_device(self.store.device())?;
        per_sample_l1(model, &batch, gate)
    }

    fn restore(&self, weights: &HashMap<String, Tensor>, geometry: bool) -> Result<()> {
        self.store.assign(weights, geometry)
    }

    /// An OFT folder `strata serve` and `StrataOft::open` read: model.safetensors (the heads
    /// inside), the init's config.json, dataset_statistics.json of the training episodes,
    /// tokenizer.json, and with geometry strata_config.json and the vggt link.
    fn write_checkpoint(&self, dir: &Path, geometry: bool) -> Result<()> {
        let files = self.files.ok_or_else(|| {
            Error::Config("this OFT learner was made without checkpoint files".into())
        })?;
        self.store
            .save_weights(&dir.join("model.safetensors"), geometry)?;
        files.write(dir, self.store.strata_config(), geometry)?;
        crate::io::write_json_atomic(
            &dir.join("dataset_statistics.json"),
            &self.data.stats().to_json(),
        )
    }
}
