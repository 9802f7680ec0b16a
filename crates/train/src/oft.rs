//! Training StrataVLA on OpenVLA-OFT: OFT's own objective, finetune.py's L1 loss on the
//! normalized action chunk (paper, "We preserve the native action objective of each base model
//! … continuous ℓ1 regression for OpenVLA-OFT"), plus the router's weak-supervision BCE, with
//! the two stages of the π0 trainer (Stage I: adapters + router, the base frozen and detached;
//! Stage II: everything but the geometry expert) and the paper's OFT optimization row.
//!
//! `L = L1 + λ·BCE(α, y_gate)`. α gates the adapters as on π0 ([`Gate`]): forced to 1 during
//! the router warm-up (with the quality gate), the router's continuous α afterwards.
//!
//! What is here: the parameter store, the stage model, the loss and one AdamW update. What is
//! not yet: `strata train` on a LeRobot dataset for OFT (the batches' token layout — prompt,
//! action-token bins, STOP — and OFT's normalization from the dataset), so a run is driven
//! through this API.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use strata_models::oft::{Oft, OftConfig, OftInputs};
use strata_models::pi0::PrefixHook;
use strata_vla::adapter::{GeometryAdapter, GeometryInjection};
use strata_vla::config::{build_modules, StrataConfig};
use strata_vla::oft_policy::router_alpha;
use strata_vla::router::{GeometryRouter, HeadDropout};

use crate::config::{GroupLrs, StageConfig};
use crate::forward::{gate_bce, Gate};
use crate::optim::{AdamW, UpdateStats};
use crate::params::{checked_vars, Group, Stage};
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

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn strata_config(&self) -> &StrataConfig {
        &self.strata_cfg
    }

    pub fn oft_config(&self) -> &OftConfig {
        &self.oft_cfg
    }

    /// Writes the weights as one `model.safetensors` that `Oft::from_pretrained` /
    /// `StrataOft::open` read (the heads under `action_head.` / `proprio_projector.` inside it):
    /// every variable, plus the checkpoint tensors OFT never reads (`Oft::unused_params`) as
    /// zeros, so the file holds the official key set. The folder's other files (config.json,
    /// dataset_statistics.json, tokenizer.json, strata_config.json) are the caller's.
    pub fn save_weights(&self, path: &std::path::Path) -> Result<()> {
        let mut tensors: HashMap<String, Tensor> = self
            .vars
            .iter()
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
        let tensors: HashMap<String, Tensor> = self
            .vars
            .iter()
            .map(|(k, v)| {
                let t = if stage.trains(Group::of(k)) {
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

/// The loss terms (scalars) and the α the adapters used.
#[derive(Debug, Clone)]
pub struct OftLossOut {
    pub total: Tensor,
    /// finetune.py's L1 loss over the whole chunk.
    pub l1: Tensor,
    pub gate: Option<Tensor>,
    pub alpha: Tensor,
    pub router_alpha: Tensor,
    pub labelled: usize,
}

/// Forward + loss of `batch`: the router on the prompt and the projected patches, the adapters
/// inside the Llama pass with the α `gate` picks, the L1 head loss and λ·BCE.
pub fn loss(
    model: &OftStageModel,
    batch: &OftBatch,
    gate: Gate,
    gate_weight: f64,
    dropout: Option<HeadDropout>,
) -> Result<OftLossOut> {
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
    let l1 = oft.l1_losses(&out.normalized_actions, &batch.actions)?.loss;
    let (gate_loss, labelled) = gate_bce(
        &routed.alpha,
        &batch.quality,
        &batch.gate_label,
        &batch.gate_labelled,
        model.router.config().tau_q,
    )?;
    let total = match &gate_loss {
        Some(bce) => (&l1 + (bce.to_dtype(l1.dtype())? * gate_weight)?)?,
        None => l1.clone(),
    };
    Ok(OftLossOut {
        total,
        l1,
        gate: gate_loss,
        alpha,
        router_alpha: routed.alpha,
        labelled,
    })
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
) -> Result<(OftLossOut, UpdateStats)> {
    let model = store.model(stage)?;
    let out = loss(&model, batch, gate, gate_weight, None)?;
    let grads = out.total.backward()?;
    let stats = opt.step(&grads, lrs)?;
    Ok((out, stats))
}
