//! AdamW with per-group learning rates and decoupled weight decay, global gradient-norm
//! clipping, and a warm-up + cosine schedule (paper Appendix, optimization details).
//!
//! The update is PyTorch's `torch.optim.AdamW` (decoupled decay `p ← p − lr·λ·p`, then Adam with
//! bias correction) after `clip_grad_norm_(params, max_norm)` over every trainable tensor.

use std::collections::{BTreeMap, HashMap};

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};
use strata_models::{Error, Result};

use crate::params::{decays, Group};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Global L2 norm the gradients are clipped to.
    pub max_grad_norm: f64,
}

impl Default for AdamWConfig {
    /// β = (0.9, 0.95), ε = 1e-8, weight decay 0.01, clipping at 1.0.
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: 1.0,
        }
    }
}

/// Linear warm-up to the peak, then cosine decay to `min_ratio`·peak at `total` updates:
///
/// `f(s) = (s + 1) / W` for `s < W`, else `r + (1 − r)·½(1 + cos(π·(s − W)/(T − W)))`, with
/// `s` the 0-based update index in the stage, `W` warm-up, `T` total, `r` = 0.1 (clamped to `r`
/// past `T`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    pub warmup: u64,
    pub total: u64,
    pub min_ratio: f64,
}

impl Schedule {
    pub fn factor(&self, step: u64) -> f64 {
        if step < self.warmup {
            return (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((step - self.warmup) as f64 / span).min(1.0);
        self.min_ratio
            + (1.0 - self.min_ratio) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

struct Slot {
    name: String,
    var: Var,
    group: Group,
    decay: bool,
    m: Tensor,
    v: Tensor,
}

/// What one update did.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateStats {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub clipped: bool,
    /// Parameters the loss did not reach this update (left untouched, moments included, as
    /// PyTorch does for a `None` gradient) — e.g. the router while α is forced and the batch
    /// has no gate label.
    pub without_grad: usize,
}

pub struct AdamW {
    slots: Vec<Slot>,
    cfg: AdamWConfig,
    /// Updates taken (bias correction uses `step + 1` for the next one).
    step: u64,
}

impl AdamW {
    /// Fresh moments (zeros) for `params`.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self> {
        let slots = params
            .into_iter()
            .map(|(name, var)| {
                let zeros = var.as_tensor().zeros_like()?;
                Ok(Slot {
                    group: Group::of(&name),
                    decay: decays(&name),
                    m: zeros.clone(),
                    v: zeros,
                    name,
                    var,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            slots,
            cfg,
            step: 0,
        })
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// (name, group, decays) of every parameter, for inspection and tests.
    pub fn param_groups(&self) -> Vec<(&str, Group, bool)> {
        self.slots
            .iter()
            .map(|s| (s.name.as_str(), s.group, s.decay))
            .collect()
    }

    /// Global L2 norm over the gradients of this optimizer's parameters (those without one
    /// count as zero).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0f64;
        for s in &self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            sq += g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
        Ok(sq.sqrt())
    }

    /// Clips the gradients to `max_grad_norm` (global), then takes one AdamW step with the
    /// learning rate of each group (`lrs`; a group missing from it is an error).
    pub fn step(&mut self, grads: &GradStore, lrs: &BTreeMap<Group, f64>) -> Result<UpdateStats> {
        let norm = self.grad_norm(grads)?;
        if !norm.is_finite() {
            return Err(Error::Input(format!(
                "gradient norm is {norm}: the loss diverged (no update taken)"
            )));
        }
        // torch.nn.utils.clip_grad_norm_: coef = max / (norm + 1e-6), applied when < 1.
        let coef = self.cfg.max_grad_norm / (norm + 1e-6);
        let clipped = coef < 1.0;
        let coef = coef.min(1.0);
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        let mut without_grad = 0;
        for s in &mut self.slots {
            let lr = *lrs.get(&s.group).ok_or_else(|| {
                Error::Config(format!("no learning rate for group {}", s.group.name()))
            })?;
            let Some(g) = grads.get(s.var.as_tensor()) else {
                without_grad += 1;
                continue;
            };
            let g = if clipped { (g * coef)? } else { g.clone() };
            s.m = ((&s.m * b1)? + (&g * (1.0 - b1))?)?;
            s.v = ((&s.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let p = s.var.as_tensor().detach();
            let p = if s.decay && self.cfg.weight_decay != 0.0 {
                (&p * (1.0 - lr * self.cfg.weight_decay))?
            } else {
                p
            };
            // p − lr · (m / bc1) / (sqrt(v / bc2) + eps), grouped as torch does.
            let denom = ((&s.v / bc2)?.sqrt()? + self.cfg.eps)?;
            let update = ((&s.m / denom)? * (lr / bc1))?;
            s.var.set(&(p - update)?)?;
        }
        Ok(UpdateStats {
            grad_norm: norm,
            clipped,
            without_grad,
        })
    }

    /// Moments under `adam.m.<name>` / `adam.v.<name>`.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for s in &self.slots {
            out.insert(format!("adam.m.{}", s.name), s.m.clone());
            out.insert(format!("adam.v.{}", s.name), s.v.clone());
        }
        out
    }

    /// Restores moments saved by [`Self::state_tensors`] (from any device: they move to their
    /// parameter's) and the step count.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for s in &mut self.slots {
            let device = s.var.device().clone();
            for (kind, slot) in [("m", &mut s.m), ("v", &mut s.v)] {
                let key = format!("adam.{kind}.{}", s.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| Error::Input(format!("optimizer state has no tensor {key}")))?;
                if t.dims() != slot.dims() {
                    return Err(Error::Input(format!(
                        "optimizer state {key}: shape {:?}, expected {:?}",
                        t.dims(),
                        slot.dims()
                    )));
                }
                *slot = t.to_dtype(DType::F32)?.to_device(&device)?;
            }
        }
        let expected = 2 * self.slots.len();
        if tensors.len() != expected {
            return Err(Error::Input(format!(
                "optimizer state holds {} tensors, this stage trains {} parameters ({} expected)",
                tensors.len(),
                self.slots.len(),
                expected
            )));
        }
        self.step = step;
        Ok(())
    }
}
