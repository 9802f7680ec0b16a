//! The training objective: π0's flow-matching loss with the adapters injected through π0's
//! prefix hook, plus the router's weak-supervision loss.
//!
//! `L = L_flow + λ·BCE(α, y_gate)` with λ = 0.05 over labelled samples whose views pass the
//! quality gate (q ≥ τ_q). While α is forced to 1 (the first N_force updates) the adapters see
//! α = 1 but the router still learns from its BCE term; afterwards the router's continuous α
//! gates the adapters end to end (no discrete bypass in training, and no geometry cache).

use candle_core::{DType, Device, Tensor, D};
use strata_models::pi0::{Embedded, Pi0Inputs, PrefixHook};
use strata_vla::adapter::GeometryInjection;
use strata_vla::router::{HeadDropout, PrefixTokens};

use crate::params::StageModel;
use crate::{Error, Result};

/// One batch, ready for the model.
#[derive(Debug, Clone)]
pub struct Batch {
    pub inputs: Pi0Inputs,
    /// Normalized actions `[B, H, action_dim]`.
    pub actions: Tensor,
    /// `[B, H]` f32, 1 where the chunk ran past the episode end (no loss there).
    pub action_pad: Tensor,
    /// Geometry memory `[B, Ng, Dg]` (no gradient).
    pub memory: Tensor,
    /// Image-quality score `[B]` of the geometry views.
    pub quality: Tensor,
    /// `[B]` gate labels (0/1) and `[B]` 1 where a label exists.
    pub gate_label: Tensor,
    pub gate_labelled: Tensor,
}

impl Batch {
    pub fn size(&self) -> usize {
        self.action_pad.dim(0).unwrap_or(0)
    }

    /// The batch on `device` ([`crate::data::TrainData`] assembles batches on the host, as a
    /// PyTorch `DataLoader` does; the loop moves each to the model's device). A no-op copy-free
    /// clone when it is already there.
    pub fn to_device(&self, device: &Device) -> Result<Batch> {
        let mv = |t: &Tensor| t.to_device(device);
        let i = &self.inputs;
        Ok(Batch {
            inputs: Pi0Inputs {
                images: i
                    .images
                    .iter()
                    .map(mv)
                    .collect::<candle_core::Result<_>>()?,
                image_masks: i
                    .image_masks
                    .iter()
                    .map(mv)
                    .collect::<candle_core::Result<_>>()?,
                lang_tokens: mv(&i.lang_tokens)?,
                lang_masks: mv(&i.lang_masks)?,
                state: mv(&i.state)?,
            },
            actions: mv(&self.actions)?,
            action_pad: mv(&self.action_pad)?,
            memory: mv(&self.memory)?,
            quality: mv(&self.quality)?,
            gate_label: mv(&self.gate_label)?,
            gate_labelled: mv(&self.gate_labelled)?,
        })
    }
}

/// How the adapters are gated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Gate {
    /// α fixed (1 during the router warm-up, also `strata gain`'s "geometry enabled").
    Forced(f32),
    /// The router's continuous α.
    Router,
    /// No geometry at all: plain π0 (adapters not called).
    Off,
}

impl Gate {
    /// The α `[B]` the adapters use, on `dev`: the forced value where the views pass the
    /// quality gate (paper lines 894–897: a frame with q < τ_q has its geometry branch
    /// "deterministically disabled", also while α is forced), the router's own α, or 0.
    pub(crate) fn alpha(
        self,
        router_alpha: &Tensor,
        quality: &Tensor,
        tau_q: f64,
        dev: &Device,
    ) -> Result<Tensor> {
        let b = quality.dim(0)?;
        Ok(match self {
            Gate::Forced(a) => {
                let passes = quality.to_device(dev)?.ge(tau_q)?.to_dtype(DType::F32)?;
                (Tensor::full(a, b, dev)? * passes)?
            }
            Gate::Router => router_alpha.clone(),
            Gate::Off => Tensor::zeros(b, DType::F32, dev)?,
        })
    }
}

/// The loss terms (scalars) and the α the adapters used.
#[derive(Debug, Clone)]
pub struct LossOut {
    pub total: Tensor,
    /// The base policy's native action loss: π0's flow-matching MSE, OFT's L1 over the chunk.
    pub action: Tensor,
    /// Mean BCE over the labelled samples (`None` when the batch has none).
    pub gate: Option<Tensor>,
    pub alpha: Tensor,
    pub router_alpha: Tensor,
    pub labelled: usize,
}

/// Weight λ of the gate loss.
pub const GATE_LOSS_WEIGHT: f64 = 0.05;

/// The model's pass over a batch: π0's per-element flow loss, the router's α, the α used.
pub(crate) struct BatchPass {
    /// `[B, H, action_dim]` squared error.
    pub sq_err: Tensor,
    pub router_alpha: Tensor,
    pub alpha: Tensor,
}

/// What the joint layers condition on, computed before them: the embedded prefix, the router's
/// α, the α the adapters use and the prefix's image-token mask.
pub(crate) struct Conditioning {
    pub prefix: Embedded,
    pub router_alpha: Tensor,
    pub alpha: Tensor,
    image_mask: Tensor,
    memory: Tensor,
    gate: Gate,
}

impl Conditioning {
    /// The adapters' hook with the given α (the conditioning's own, or a copy the checkpointed
    /// backward differentiates against); `None` without geometry.
    pub fn hook<'a>(&self, model: &'a StageModel, alpha: &Tensor) -> Option<GeometryInjection<'a>> {
        (self.gate != Gate::Off).then(|| {
            GeometryInjection::new(
                &model.adapters,
                self.image_mask.clone(),
                // The memory is the frozen expert's output: no gradient.
                self.memory.detach(),
                alpha.clone(),
            )
        })
    }
}

pub(crate) fn condition(
    model: &StageModel,
    batch: &Batch,
    gate: Gate,
    dropout: Option<HeadDropout>,
) -> Result<Conditioning> {
    let pi0 = &model.pi0;
    let inputs = &batch.inputs;
    let b = batch.size();
    if b == 0 {
        return Err(Error::Input("empty batch".into()));
    }
    let prefix = pi0.embed_prefix(inputs)?;
    let dev = prefix.embs.device().clone();
    let tokens = PrefixTokens::split(pi0, inputs, &prefix)?;
    let routed = model.router.forward_t(
        &tokens.lang,
        &inputs.lang_masks,
        &tokens.visual,
        &tokens.visual_mask,
        &batch.quality,
        dropout,
    )?;
    let alpha = gate.alpha(
        &routed.alpha,
        &batch.quality,
        model.router.config().tau_q,
        &dev,
    )?;
    let image_mask = tokens.image_mask(b)?;
    Ok(Conditioning {
        prefix,
        router_alpha: routed.alpha,
        alpha,
        image_mask,
        memory: batch.memory.clone(),
        gate,
    })
}

fn pass(
    model: &StageModel,
    batch: &Batch,
    gate: Gate,
    noise: &Tensor,
    time: &Tensor,
    dropout: Option<HeadDropout>,
) -> Result<BatchPass> {
    let c = condition(model, batch, gate, dropout)?;
    let hook = c.hook(model, &c.alpha);
    let out = model.pi0.forward_train_with(
        &c.prefix,
        &batch.inputs.state,
        &batch.actions,
        noise,
        time,
        hook.as_ref().map(|h| h as &dyn PrefixHook),
    )?;
    Ok(BatchPass {
        sq_err: out.loss.narrow(2, 0, batch.actions.dim(2)?)?,
        router_alpha: c.router_alpha,
        alpha: c.alpha,
    })
}

/// Forward + loss for `batch` with flow-matching `noise` `[B, H, action_dim]` and `time` `[B]`;
/// `dropout` is the routing heads' (training; `None` for evaluation).
pub fn loss(
    model: &StageModel,
    batch: &Batch,
    gate: Gate,
    noise: &Tensor,
    time: &Tensor,
    gate_weight: f64,
    dropout: Option<HeadDropout>,
) -> Result<LossOut> {
    let p = pass(model, batch, gate, noise, time, dropout)?;
    objective(model, batch, p, gate_weight)
}

/// The loss of a pass: the flow loss over real chunk steps plus λ·BCE of the router's α.
pub(crate) fn objective(
    model: &StageModel,
    batch: &Batch,
    p: BatchPass,
    gate_weight: f64,
) -> Result<LossOut> {
    let action_dim = batch.actions.dim(2)?;
    // Squared error on the robot's action dims of the real chunk steps (lerobot PI0: losses
    // cut to the original action dim, `action_is_pad` steps dropped).
    let keep = (1.0 - &batch.action_pad)?.unsqueeze(2)?;
    let count = (keep.sum_all()?.to_scalar::<f32>()? as f64 * action_dim as f64).max(1.0);
    let flow = (p.sq_err.broadcast_mul(&keep)?.sum_all()? / count)?;

    let tau_q = model.router.config().tau_q;
    let (gate_loss, labelled) = gate_bce(
        &p.router_alpha,
        &batch.quality,
        &batch.gate_label,
        &batch.gate_labelled,
        tau_q,
    )?;
    let total = match &gate_loss {
        Some(bce) => (&flow + (bce * gate_weight)?)?,
        None => flow.clone(),
    };
    Ok(LossOut {
        total,
        action: flow,
        gate: gate_loss,
        alpha: p.alpha,
        router_alpha: p.router_alpha,
        labelled,
    })
}

/// The router's weak-supervision loss: mean BCE of its α against the gate labels over the
/// labelled samples whose views pass the quality gate (q ≥ τ_q), with their count; `None`
/// without any. Shared by the π0 and OFT objectives.
pub(crate) fn gate_bce(
    router_alpha: &Tensor,
    quality: &Tensor,
    gate_label: &Tensor,
    gate_labelled: &Tensor,
    tau_q: f64,
) -> Result<(Option<Tensor>, usize)> {
    let usable = (quality.ge(tau_q)?.to_dtype(DType::F32)? * gate_labelled)?;
    let labelled = usable.sum_all()?.to_scalar::<f32>()? as usize;
    if labelled == 0 {
        return Ok((None, 0));
    }
    // In f32 whatever the router's precision (1 − 1e-6 is 1 in bf16); f64 for an f64 router.
    let dt = if router_alpha.dtype() == DType::F64 {
        DType::F64
    } else {
        DType::F32
    };
    let a = router_alpha.to_dtype(dt)?;
    let a = if dt == DType::F64 {
        a.clamp(1e-6f64, 1.0 - 1e-6)?
    } else {
        a.clamp(1e-6f32, 1.0 - 1e-6)?
    };
    let y = &gate_label.to_dtype(dt)?;
    let bce = ((y * a.log()?)? + ((1.0 - y)? * (1.0 - &a)?.log()?)?)?.neg()?;
    let bce = ((bce * usable.to_dtype(dt)?)?.sum_all()? / labelled as f64)?;
    Ok((Some(bce), labelled))
}

/// Per-sample flow loss `[B]` (mean over real steps and action dims), for dev evaluation and
/// per-task gains.
pub fn per_sample_flow(
    model: &StageModel,
    batch: &Batch,
    gate: Gate,
    noise: &Tensor,
    time: &Tensor,
) -> Result<Vec<f64>> {
    let p = pass(model, batch, gate, noise, time, None)?;
    let keep = (1.0 - &batch.action_pad)?;
    let per = p
        .sq_err
        .mean(D::Minus1)?
        .mul(&keep)?
        .sum(1)?
        .div(&keep.sum(1)?.clamp(1f32, f32::MAX)?)?;
    Ok(per.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}
