//! Training configuration and presets.
//!
//! The structure follows the paper's optimisation details (per-group peak learning rates for
//! backbone / action expert + projections / adapters / router, warm-up then cosine to 10 %,
//! AdamW β = (0.9, 0.95), ε = 1e-8, decay 0.01, clipping 1.0, N_force = 500, or 300 for the
//! real-world preset, λ = 0.05, best dev checkpoint within the last 5K updates). The paper's
//! table of per-row step counts and learning rates was not available when these presets were
//! written: the preset numbers marked "strata default" are ours (openpi's π0 fine-tuning peak
//! of 2.5e-5 for the base policy, 10× that for the new modules), not the paper's.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use strata_models::{Error, Result};

use crate::data::DataConfig;
use crate::optim::AdamWConfig;
use crate::params::Group;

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
    /// `libero`, `simplerenv`, `real_world` (paper rows; numbers: see the module doc) or `tiny`
    /// (a few updates, for tests and trying the pipeline on CPU).
    pub fn preset(name: &str) -> Result<Self> {
        let base = |n_force, s1: u64, s2: u64| TrainConfig {
            preset: name.to_string(),
            batch_size: 32,
            stage1: StageConfig {
                steps: s1,
                warmup: 500,
                lr: GroupLrs {
                    backbone: 0.0,
                    action_expert: 0.0,
                    adapter: 2.5e-4,
                    router: 2.5e-4,
                },
            },
            stage2: StageConfig {
                steps: s2,
                warmup: 1_000,
                lr: GroupLrs {
                    backbone: 2.5e-5,
                    action_expert: 5e-5,
                    adapter: 1e-4,
                    router: 1e-4,
                },
            },
            n_force,
            gate_loss_weight: crate::forward::GATE_LOSS_WEIGHT,
            adamw: AdamWConfig::default(),
            min_lr_ratio: 0.1,
            best_window: 5_000,
            eval_every: 1_000,
            save_every: 1_000,
            log_every: 10,
            seed: 0,
            geometry: true,
            data: DataConfig::default(),
        };
        Ok(match name {
            // strata defaults (see the module doc), paper N_force.
            "libero" => base(500, 5_000, 30_000),
            "simplerenv" => base(500, 5_000, 50_000),
            "real_world" => {
                let mut c = base(300, 3_000, 20_000);
                c.batch_size = 16;
                c
            }
            "tiny" => {
                let mut c = base(4, 6, 6);
                c.batch_size = 2;
                c.stage1.warmup = 2;
                c.stage2.warmup = 2;
                c.stage1.lr.adapter = 1e-3;
                c.stage1.lr.router = 1e-3;
                c.stage2.lr = GroupLrs {
                    backbone: 1e-4,
                    action_expert: 1e-3,
                    adapter: 1e-3,
                    router: 1e-3,
                };
                c.best_window = 6;
                c.eval_every = 3;
                c.save_every = 3;
                c.log_every = 1;
                c
            }
            other => {
                return Err(Error::Config(format!(
                    "unknown training preset {other:?} (libero, simplerenv, real_world, tiny)"
                )))
            }
        })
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
        if self.eval_every == 0 || self.save_every == 0 || self.log_every == 0 {
            return Err(Error::Config(
                "eval_every, save_every and log_every must be ≥ 1".into(),
            ));
        }
        Ok(())
    }
}
