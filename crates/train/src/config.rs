//! Training configuration and presets.
//!
//! Every preset number is the paper's (the StrataVLA paper, Appendix
//! "Additional Training and Data Details"): the rows of Table `tab:optimization_details`
//! (lines 588–687: steps, batch, backbone / action / GA / router peak LR, warm-up per stage; a
//! dash = frozen = 0 here), the samplers of §"Dataset Construction and Sampling" (lines
//! 689–774), AdamW β = (0.9, 0.95), ε = 1e-8, decay 0.01, clipping 1.0, linear warm-up then
//! cosine to 10 %, optimizer and schedule reset between stages (lines 779–785), the best dev
//! checkpoint within the final 5K updates (lines 802–805), N_force = 500 / 300 (lines 852–860),
//! λ = 0.05 (line 905) and router dropout 0.1 (line 922); the implementation notes of line 249:
//! "PaliGemma and the Action Expert run in BF16, VGGT in FP16, and GA LayerNorms in FP32;
//! gradient checkpointing is used for the 18 joint-attention layers" ([`Precision::paper`],
//! `gradient_checkpointing`).
//!
//! Where the paper is silent:
//! - **LIBERO dev split.** The recipe selects checkpoints and estimates g_k on a development
//!   split but sizes one only for SimplerEnv (2 %, episode-disjoint, line 738) and the real
//!   world (4 of 40 per category–scene pair, line 768). `libero` takes SimplerEnv's 2 %,
//!   stratified per (suite, task): 1 of each task's 50 demonstrations.
//! - **Dev cadence.** How often the dev loss is evaluated inside the final 5K updates is not
//!   given; every 1,000 updates (5 evaluations in the window) here, as are checkpoints.
//! - **Flow time.** §Method (line 231) says τ ~ U(0, 1) while π0's code draws Beta(1.5, 1)·0.999 + 0.001;
//!   the default is π0's (the base policy was pre-trained with it), [`FlowTime::Uniform`] is
//!   the text's.
//! - **Adapter and router precision.** Line 249 names FP32 for the GA LayerNorms only; strata
//!   runs the rest of the adapters and the router in the policy's BF16 (their inputs are the
//!   backbone's BF16 hidden states), LayerNorms in f32 as everywhere in strata, and the router's
//!   α and BCE in f32.

use std::collections::BTreeMap;

use candle_core::DType;
use serde::{Deserialize, Serialize};

use strata_data::sampler::{
    CategorySceneConfig, SamplerConfig, SuiteMixtureConfig, TemperatureConfig,
};

use crate::data::DataConfig;
use crate::optim::AdamWConfig;
use crate::params::Group;
use crate::{Error, Result};

/// Peak learning rate per optimizer group.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupLrs {
    pub backbone: f64,
    pub action_expert: f64,
    pub adapter: f64,
    pub router: f64,
}

impl GroupLrs {
    pub fn get(&self, g: Group) -> f64 {
        match g {
            Group::Backbone => self.backbone,
            Group::ActionExpert => self.action_expert,
            Group::Adapter => self.adapter,
            Group::Router => self.router,
        }
    }

    /// Every group's rate times `factor` (the schedule).
    pub fn scaled(&self, factor: f64) -> BTreeMap<Group, f64> {
        Group::ALL
            .iter()
            .map(|&g| (g, self.get(g) * factor))
            .collect()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Updates in this stage (0 skips it).
    pub steps: u64,
    pub warmup: u64,
    pub lr: GroupLrs,
}

/// A module's compute precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ComputeDtype {
    #[default]
    F32,
    Bf16,
    F16,
}

impl ComputeDtype {
    pub fn dtype(self) -> DType {
        match self {
            ComputeDtype::F32 => DType::F32,
            ComputeDtype::Bf16 => DType::BF16,
            ComputeDtype::F16 => DType::F16,
        }
    }
}

/// Compute precision per module in training (autocast: the master weights, their gradients and
/// AdamW's moments stay f32; each module's forward casts its weights to its dtype, and the casts
/// carry the gradients back to f32). Norms, softmax, RoPE, the state/action/time projections
/// and the flow loss run in f32 whatever is chosen, as openpi keeps them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Precision {
    /// PaliGemma (SigLIP + Gemma) and the action expert. One dtype for both: their streams
    /// share every attention.
    pub policy: ComputeDtype,
    /// The Geometry Adapters (LayerNorms always f32) and the router.
    pub adapters: ComputeDtype,
    /// The frozen geometry expert (VGGT) that computes the memory.
    pub geometry_expert: ComputeDtype,
}

impl Precision {
    /// Everything in f32.
    pub const F32: Precision = Precision {
        policy: ComputeDtype::F32,
        adapters: ComputeDtype::F32,
        geometry_expert: ComputeDtype::F32,
    };

    /// Paper line 249: policy BF16, VGGT FP16, GA LayerNorms FP32 (see the module doc for the
    /// rest of the adapters and the router).
    pub fn paper() -> Self {
        Precision {
            policy: ComputeDtype::Bf16,
            adapters: ComputeDtype::Bf16,
            geometry_expert: ComputeDtype::F16,
        }
    }

    pub fn is_f32(&self) -> bool {
        *self == Self::F32
    }

    /// The precision `strata train` uses on `device`: as configured on CUDA; f32 on the CPU,
    /// where candle has no half-precision GEMM worth using (bf16 is widened to f32 per product),
    /// with the reason. The trainer itself runs any precision on any device (the CPU tests
    /// check half precision that way).
    pub fn on_device(&self, device: &candle_core::Device) -> (Precision, Option<String>) {
        if device.is_cpu() && !self.is_f32() {
            let note = format!(
                "precision {}: the CPU trains in f32 (candle has no fast half-precision CPU \
                 GEMM); the configured precision applies on CUDA",
                serde_json::to_string(self).unwrap_or_default()
            );
            (Self::F32, Some(note))
        } else {
            (*self, None)
        }
    }
}

/// How flow-matching times τ are drawn in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlowTime {
    /// π0's code (openpi `pi0.py`, lerobot `PI0Pytorch.sample_time`): Beta(1.5, 1)·0.999 + 0.001.
    #[default]
    Beta,
    /// The paper's text: τ ~ U(0, 1) (clamped to [0.001, 1] as π0 keeps τ off 0).
    Uniform,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The preset this config started from (informational).
    pub preset: String,
    pub batch_size: usize,
    pub stage1: StageConfig,
    pub stage2: StageConfig,
    /// Updates (counted from the start of Stage I) with α forced to 1.
    pub n_force: u64,
    pub gate_loss_weight: f64,
    /// Dropout inside both routing heads (text and visual), training only (paper line 922).
    #[serde(default = "default_router_dropout")]
    pub router_dropout: f64,
    /// How flow times are drawn (see the module doc).
    #[serde(default)]
    pub flow_time: FlowTime,
    /// Recompute each joint-attention layer in the backward pass instead of keeping its
    /// activations ([`crate::checkpointing`]; same gradients, less memory, ~1 more forward of
    /// the layers per update).
    #[serde(default)]
    pub gradient_checkpointing: bool,
    /// Compute precision per module (f32 when absent).
    #[serde(default)]
    pub precision: Precision,
    /// The instruction-prior phrases and the relation each names; `None` is the built-in
    /// lexicon (`crate::labels::PRIOR_LEXICON`; the paper names the relations, not the words).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_lexicon: Option<Vec<crate::labels::PriorPhrase>>,
    pub adamw: AdamWConfig,
    pub min_lr_ratio: f64,
    /// The best dev-loss checkpoint is kept among evaluations in the last `best_window` updates.
    pub best_window: u64,
    pub eval_every: u64,
    pub save_every: u64,
    pub log_every: u64,
    pub seed: u64,
    /// `false`: geometry disabled (no adapter call; the router is not trained) — the baseline
    /// of the geometry-gain comparison.
    pub geometry: bool,
    pub data: DataConfig,
}

impl TrainConfig {
    /// The preset names.
    pub const PRESETS: [&'static str; 4] = ["libero", "simplerenv", "real_world", "tiny"];

    /// `libero`, `simplerenv`, `real_world` (the paper's rows, see the module doc) or `tiny`
    /// (a few updates, for tests and trying the pipeline on CPU).
    pub fn preset(name: &str) -> Result<Self> {
        let row = |batch_size, n_force, s1: StageConfig, s2: StageConfig, sampler| TrainConfig {
            preset: name.to_string(),
            batch_size,
            stage1: s1,
            stage2: s2,
            n_force,
            gate_loss_weight: crate::forward::GATE_LOSS_WEIGHT,
            router_dropout: default_router_dropout(),
            flow_time: FlowTime::Beta,
            gradient_checkpointing: true,
            precision: Precision::paper(),
            prior_lexicon: None,
            adamw: AdamWConfig::default(),
            min_lr_ratio: 0.1,
            best_window: 5_000,
            eval_every: 1_000,
            save_every: 1_000,
            log_every: 10,
            seed: 0,
            geometry: true,
            data: DataConfig {
                sampler,
                // openpi's clients send resize_with_pad(224) frames (its LIBERO, DROID and
                // ALOHA examples): the served geometry expert sees those, so training does.
                geometry_resize: Some(224),
                ..DataConfig::default()
            },
        };
        // Stage I trains only the GAs and the router: the table's dashes.
        let stage1 = |steps, adapter, router, warmup| StageConfig {
            steps,
            warmup,
            lr: GroupLrs {
                backbone: 0.0,
                action_expert: 0.0,
                adapter,
                router,
            },
        };
        let stage2 = |steps, backbone, action_expert, adapter, router, warmup| StageConfig {
            steps,
            warmup,
            lr: GroupLrs {
                backbone,
                action_expert,
                adapter,
                router,
            },
        };
        Ok(match name {
            // Table rows "LIBERO / π0" (lines 610–628), sampler lines 692–719.
            "libero" => row(
                128,
                500,
                stage1(8_000, 1.0e-4, 3.0e-4, 500),
                stage2(72_000, 2.0e-5, 5.0e-5, 8.0e-5, 1.0e-4, 1_000),
                SamplerConfig::SuiteMixture(SuiteMixtureConfig {
                    dev_fraction: 0.02,
                    ..SuiteMixtureConfig::default()
                }),
            ),
            // "SimplerEnv / π0" (lines 629–647), sampler lines 721–740.
            "simplerenv" => row(
                128,
                500,
                stage1(7_000, 1.0e-4, 3.0e-4, 500),
                stage2(63_000, 2.0e-5, 5.0e-5, 8.0e-5, 1.0e-4, 1_000),
                SamplerConfig::InstructionTemperature(TemperatureConfig::default()),
            ),
            // "Real world / π0" (lines 648–666), sampler lines 749–774.
            "real_world" => row(
                64,
                300,
                stage1(3_000, 1.0e-4, 2.0e-4, 300),
                stage2(27_000, 1.0e-5, 3.0e-5, 5.0e-5, 1.0e-4, 500),
                SamplerConfig::CategoryScene(CategorySceneConfig::default()),
            ),
            "tiny" => {
                let mut c = row(
                    2,
                    4,
                    stage1(6, 1e-3, 1e-3, 2),
                    stage2(6, 1e-4, 1e-3, 1e-3, 1e-3, 2),
                    SamplerConfig::InstructionTemperature(TemperatureConfig::default()),
                );
                // The synthetic task's oracle geometry looks frames up by their exact pixels.
                c.data.geometry_resize = None;
                c.gradient_checkpointing = false;
                c.precision = Precision::F32;
                c.best_window = 6;
                c.eval_every = 3;
                c.save_every = 3;
                c.log_every = 1;
                c
            }
            other => {
                return Err(Error::Config(format!(
                    "unknown training preset {other:?} ({})",
                    Self::PRESETS.join(", ")
                )))
            }
        })
    }

    /// The preset `name` for OpenVLA-OFT: `libero` is the paper's OFT row
    /// ([`crate::oft::paper_stages`], batch 128), `tiny` as for π0. Both train in f32 without
    /// gradient checkpointing (OFT's layers are not checkpointed here, and its model builds from
    /// f32 variables; the official finetune.py trains in bf16). The paper gives no OFT row for
    /// SimplerEnv or the real world.
    pub fn oft_preset(name: &str) -> Result<Self> {
        let mut c = Self::preset(name)?;
        match name {
            "libero" => {
                (c.stage1, c.stage2) = crate::oft::paper_stages();
                c.batch_size = crate::oft::PAPER_BATCH;
            }
            "tiny" => {}
            other => {
                return Err(Error::Config(format!(
                    "training preset {other:?}: the paper gives OpenVLA-OFT's optimization only \
                     for LIBERO (presets for OFT: libero, tiny)"
                )))
            }
        }
        c.preset = format!("{name}_oft");
        c.gradient_checkpointing = false;
        c.precision = Precision::F32;
        Ok(c)
    }

    pub fn total_steps(&self) -> u64 {
        self.stage1.steps + self.stage2.steps
    }

    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 {
            return Err(Error::Config("batch_size must be ≥ 1".into()));
        }
        if self.total_steps() == 0 {
            return Err(Error::Config("stage1.steps + stage2.steps is 0".into()));
        }
        for (name, s) in [("stage1", &self.stage1), ("stage2", &self.stage2)] {
            if s.steps > 0 && s.warmup > s.steps {
                return Err(Error::Config(format!(
                    "{name}.warmup {} exceeds {name}.steps {}",
                    s.warmup, s.steps
                )));
            }
            for g in Group::ALL {
                let lr = s.lr.get(g);
                if !(lr.is_finite() && lr >= 0.0) {
                    return Err(Error::Config(format!("{name}.lr.{}: {lr}", g.name())));
                }
            }
        }
        if !(0.0..1.0).contains(&self.router_dropout) {
            return Err(Error::Config(format!(
                "router_dropout {} must lie in [0, 1)",
                self.router_dropout
            )));
        }
        if self.eval_every == 0 || self.save_every == 0 || self.log_every == 0 {
            return Err(Error::Config(
                "eval_every, save_every and log_every must be ≥ 1".into(),
            ));
        }
        Ok(())
    }
}

/// Paper line 922: "a dropout rate of 0.1 inside both routing heads".
fn default_router_dropout() -> f64 {
    0.1
}
