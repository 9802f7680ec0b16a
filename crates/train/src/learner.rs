//! What the two-stage loop ([`crate::trainer`]) needs from a base policy: its trainable
//! tensors, stage models, batches and native objective, and the checkpoint folder it serves
//! from. π0 ([`Pi0Learner`]: flow matching) and OpenVLA-OFT ([`crate::oft::OftLearner`]: L1
//! regression) implement it, so sampling, schedules, AdamW, dev loss, gains, checkpoints and
//! exact resume are one loop for both (paper: "We preserve the native action objective of each
//! base model").

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};
use strata_models::pi0::FlowMatchingSampler;
use strata_vla::router::HeadDropout;
use strata_vla::StrataConfig;

use crate::checkpointing::loss_and_grads;
use crate::config::{FlowTime, Precision, TrainConfig};
use crate::data::TrainData;
use crate::episodes::Episodes;
use crate::forward::{per_sample_flow, Gate, LossOut};
use crate::io::{write_atomic, write_json_atomic};
use crate::params::{ParamStore, Stage, StageModel};
use crate::{Error, Result};

/// A base policy's native action objective.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// π0: flow-matching MSE of the velocity.
    Flow,
    /// OpenVLA-OFT: L1 on the normalized action chunk.
    L1,
}

impl Objective {
    /// The y-axis of loss.svg.
    pub fn label(self) -> &'static str {
        match self {
            Objective::Flow => "flow-matching loss",
            Objective::L1 => "L1 action loss",
        }
    }

    pub fn value(self, loss: f64) -> ActionLoss {
        match self {
            Objective::Flow => ActionLoss::Flow(loss),
            Objective::L1 => ActionLoss::L1(loss),
        }
    }
}

/// One update's action loss, logged under its objective's name (`"flow"` or `"l1"` in
/// metrics.jsonl).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionLoss {
    Flow(f64),
    L1(f64),
}

impl ActionLoss {
    pub fn value(self) -> f64 {
        match self {
            ActionLoss::Flow(v) | ActionLoss::L1(v) => v,
        }
    }

    pub fn objective(self) -> Objective {
        match self {
            ActionLoss::Flow(_) => Objective::Flow,
            ActionLoss::L1(_) => Objective::L1,
        }
    }

    /// Its metrics.jsonl key.
    pub fn key(self) -> &'static str {
        match self {
            ActionLoss::Flow(_) => "flow",
            ActionLoss::L1(_) => "l1",
        }
    }
}

/// What one update's loss reports (scalars), for its metrics line.
#[derive(Debug, Clone)]
pub struct StepLosses {
    pub total: f64,
    /// The native objective.
    pub action: f64,
    /// λ·BCE's BCE, when the batch had labelled samples.
    pub gate: Option<f64>,
    pub labelled: usize,
    pub alpha_mean: f64,
    pub router_alpha_mean: f64,
}

/// The draws and switches of one update besides its items.
pub struct StepContext<'a> {
    pub gate: Gate,
    /// λ (0 with geometry disabled).
    pub gate_weight: f64,
    pub dropout: Option<HeadDropout>,
    /// π0's flow noise and times (OFT draws nothing).
    pub flow: &'a mut FlowMatchingSampler,
    pub flow_time: FlowTime,
    pub gradient_checkpointing: bool,
}

/// A base policy with its data, as the training loop drives it.
pub trait Learner {
    /// One stage's differentiable model.
    type Model;

    fn objective(&self) -> Objective;

    fn device(&self) -> &Device;

    /// Refuses settings this base cannot train with (beyond `TrainConfig::validate`).
    fn check(&self, cfg: &TrainConfig) -> Result<()>;

    /// `stage`'s model: its trained tensors are the live variables (gradients reach them),
    /// the others detached.
    fn build(&self, stage: Stage, precision: Precision) -> Result<Self::Model>;

    /// Every tensor detached: evaluation without a graph.
    fn build_frozen(&self, precision: Precision) -> Result<Self::Model>;

    /// The (name, variable) pairs `stage` trains.
    fn trainable(&self, stage: Stage) -> Vec<(String, Var)>;

    /// The dataset's episodes: the (episode, anchor) draws, the train / dev split, the dev
    /// anchors and the weak gate labels.
    fn episodes(&self) -> &Episodes;

    /// Loss of the batch of `items` and the gradients of its total.
    fn step(
        &self,
        model: &Self::Model,
        items: &[(usize, usize)],
        ctx: StepContext<'_>,
    ) -> Result<(StepLosses, GradStore)>;

    /// Per-sample native loss of `items` with `gate` (no dropout): dev loss and g_k. π0 draws
    /// its noise and times from `flow`.
    fn per_sample_losses(
        &self,
        model: &Self::Model,
        items: &[(usize, usize)],
        gate: Gate,
        flow: &mut FlowMatchingSampler,
    ) -> Result<Vec<f64>>;

    /// Overwrites the weights from a checkpoint's `model.safetensors` (a base-only one when
    /// geometry is disabled).
    fn restore(&self, weights: &HashMap<String, Tensor>, geometry: bool) -> Result<()>;

    /// Writes everything a checkpoint folder holds besides the optimizer and the trainer
    /// state into `dir`, so that `strata serve` loads it; base-only without geometry.
    fn write_checkpoint(&self, dir: &Path, geometry: bool) -> Result<()>;
}

/// Files every checkpoint carries besides the weights, so that `strata serve` loads it.
#[derive(Debug, Clone)]
pub struct CheckpointFiles {
    /// The base policy's `config.json` text (π0's, or OpenVLA's for OFT).
    pub config_json: String,
    pub tokenizer: PathBuf,
    /// The geometry checkpoint (VGGT folder) linked as `vggt`, if any.
    pub vggt: Option<PathBuf>,
}

impl CheckpointFiles {
    /// Writes config.json and tokenizer.json, and with geometry `strata_config.json` and the
    /// `vggt` link.
    pub(crate) fn write(&self, dir: &Path, strata: &StrataConfig, geometry: bool) -> Result<()> {
        write_atomic(&dir.join("config.json"), self.config_json.as_bytes())?;
        if geometry {
            write_json_atomic(&dir.join(strata_vla::config::STRATA_CONFIG_FILE), strata)?;
        }
        let tok = dir.join("tokenizer.json");
        std::fs::copy(&self.tokenizer, &tok).map_err(|e| Error::io(&self.tokenizer, e))?;
        if let Some(vggt) = self.vggt.as_ref().filter(|_| geometry) {
            let target = std::fs::canonicalize(vggt).map_err(|e| Error::io(vggt, e))?;
            #[cfg(unix)]
            std::os::unix::fs::symlink(&target, dir.join("vggt"))
                .map_err(|e| Error::io(&target, e))?;
        }
        Ok(())
    }
}

/// π0 + StrataVLA on a LeRobot dataset: flow matching (`crate::forward`).
pub struct Pi0Learner<'a, 'd> {
    pub store: &'a ParamStore,
    pub data: &'a TrainData<'d>,
    /// `None`: the learner cannot write checkpoints (gain measurement).
    pub files: Option<&'a CheckpointFiles>,
}

fn mean(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F32)?.mean_all()?.to_scalar::<f32>()? as f64)
}

impl StepLosses {
    /// The scalars of a π0 or OFT loss.
    pub(crate) fn of(l: &LossOut) -> Result<Self> {
        Ok(Self {
            total: l.total.to_scalar::<f32>()? as f64,
            action: l.action.to_scalar::<f32>()? as f64,
            gate: l
                .gate
                .as_ref()
                .map(|g| g.to_scalar::<f32>().map(f64::from))
                .transpose()?,
            labelled: l.labelled,
            alpha_mean: mean(&l.alpha)?,
            router_alpha_mean: mean(&l.router_alpha)?,
        })
    }
}

impl Learner for Pi0Learner<'_, '_> {
    type Model = StageModel;

    fn objective(&self) -> Objective {
        Objective::Flow
    }

    fn device(&self) -> &Device {
        self.store.device()
    }

    fn check(&self, _cfg: &TrainConfig) -> Result<()> {
        Ok(())
    }

    fn build(&self, stage: Stage, precision: Precision) -> Result<StageModel> {
        self.store.build_in(stage, precision)
    }

    fn build_frozen(&self, precision: Precision) -> Result<StageModel> {
        self.store.build_frozen_in(precision)
    }

    fn trainable(&self, stage: Stage) -> Vec<(String, Var)> {
        self.store.trainable(stage)
    }

    fn episodes(&self) -> &Episodes {
        self.data.episodes()
    }

    fn step(
        &self,
        model: &StageModel,
        items: &[(usize, usize)],
        ctx: StepContext<'_>,
    ) -> Result<(StepLosses, GradStore)> {
        let dev = self.store.device();
        let batch = self.data.batch(items)?.to_device(dev)?;
        let b = items.len();
        let horizon = batch.actions.dim(1)?;
        let noise = ctx.flow.noise(&[b, horizon, self.data.action_dim()], dev)?;
        let time = match ctx.flow_time {
            FlowTime::Beta => ctx.flow.time(b, dev)?,
            FlowTime::Uniform => ctx.flow.uniform_time(b, dev)?,
        };
        let (l, grads) = loss_and_grads(
            model,
            &batch,
            ctx.gate,
            &noise,
            &time,
            ctx.gate_weight,
            ctx.dropout,
            ctx.gradient_checkpointing,
        )?;
        Ok((StepLosses::of(&l)?, grads))
    }

    fn per_sample_losses(
        &self,
        model: &StageModel,
        items: &[(usize, usize)],
        gate: Gate,
        flow: &mut FlowMatchingSampler,
    ) -> Result<Vec<f64>> {
        let dev = self.store.device();
        let batch = self.data.batch(items)?.to_device(dev)?;
        let b = items.len();
        let noise = flow.noise(&[b, batch.actions.dim(1)?, self.data.action_dim()], dev)?;
        let time = flow.time(b, dev)?;
        per_sample_flow(model, &batch, gate, &noise, &time)
    }

    fn restore(&self, weights: &HashMap<String, Tensor>, geometry: bool) -> Result<()> {
        if geometry {
            self.store.assign(weights)
        } else {
            self.store.assign_pi0(weights)
        }
    }

    fn write_checkpoint(&self, dir: &Path, geometry: bool) -> Result<()> {
        let files = self.files.ok_or_else(|| {
            Error::Config("this π0 learner was made without checkpoint files".into())
        })?;
        if geometry {
            self.store.save(&dir.join("model.safetensors"))?;
        } else {
            self.store.save_pi0(&dir.join("model.safetensors"))?;
        }
        files.write(dir, self.store.strata_config(), geometry)?;
        strata_data::stats::write_openpi_norm_stats(
            dir.join("norm_stats.json"),
            &self.data.state_norm,
            &self.data.action_norm,
        )?;
        // Delta actions and the prompt limit, so that `strata serve` undoes what training did.
        self.data.processing_record().write(dir)?;
        Ok(())
    }
}
