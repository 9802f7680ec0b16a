//! AdamW with per-group learning rates and decoupled weight decay, global gradient-norm
//! clipping, and a warm-up + cosine schedule (paper Appendix, optimization details).
//!
//! The update is PyTorch's `torch.optim.AdamW` (decoupled decay `p ← p − lr·λ·p`, then Adam with
//! bias correction) after `clip_grad_norm_(params, max_norm)` over every trainable tensor.

use std::collections::{BTreeMap, HashMap};

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::params::{decays, Group};
use crate::{Error, Result};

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
                // Two buffers: the CPU step updates both moments in place.
                let (m, v) = (var.as_tensor().zeros_like()?, var.as_tensor().zeros_like()?);
                Ok(Slot {
                    group: Group::of(&name),
                    decay: decays(&name),
                    m,
                    v,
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
            sq += match cpu::sum_of_squares(g) {
                Some(v) => v,
                None => g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?,
            };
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
            let decay = if s.decay && self.cfg.weight_decay != 0.0 {
                Some(1.0 - lr * self.cfg.weight_decay)
            } else {
                None
            };
            let consts = cpu::StepConsts {
                coef: clipped.then_some(coef),
                b1,
                b2,
                decay,
                inv_bc2: 1.0 / bc2,
                eps: self.cfg.eps,
                lr_over_bc1: lr / bc1,
            };
            if cpu::step(s.var.as_tensor(), &s.m, &s.v, g, &consts)? {
                continue;
            }
            let g = if clipped { (g * coef)? } else { g.clone() };
            s.m = ((&s.m * b1)? + (&g * (1.0 - b1))?)?;
            s.v = ((&s.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let p = s.var.as_tensor().detach();
            let p = match decay {
                Some(d) => (&p * d)?,
                None => p,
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

    /// Moments under `adam.m.<name>` / `adam.v.<name>`: copies, since the CPU step updates the
    /// live moments in place.
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for s in &self.slots {
            out.insert(format!("adam.m.{}", s.name), s.m.copy()?);
            out.insert(format!("adam.v.{}", s.name), s.v.copy()?);
        }
        Ok(out)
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

/// The AdamW update on the CPU in one pass per parameter, in place (parameter and moments):
/// the composed form in [`AdamW::step`] runs about fourteen single-threaded tensor ops per
/// parameter, each writing a fresh parameter-sized buffer, which was the largest non-GEMM cost
/// of a π0 training step (issue 16). Every element goes through the same f32 operations in the
/// same order as the composed form (each constant rounded to f32 as candle's `affine` does), so
/// both give the same bits (tested).
mod cpu {
    use std::cell::RefCell;

    use candle_core::{CpuStorage, DType, InplaceOp1, Layout, Storage, Tensor};
    use rayon::prelude::*;

    use crate::Result;

    /// The step's scalars, in f64 as the composed form passes them to candle.
    pub(super) struct StepConsts {
        /// Clipping coefficient, when the gradients are clipped.
        pub coef: Option<f64>,
        pub b1: f64,
        pub b2: f64,
        /// `1 − lr·λ` for a decayed parameter.
        pub decay: Option<f64>,
        pub inv_bc2: f64,
        pub eps: f64,
        pub lr_over_bc1: f64,
    }

    const CHUNK: usize = 1 << 14;

    /// Whether `t` is a contiguous f32 CPU tensor.
    fn eligible(t: &Tensor) -> bool {
        t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous()
    }

    /// Σ x² in f64 over a contiguous f32 CPU tensor, summed in order as candle's `sum_all`
    /// does; `None` for other tensors.
    pub(super) fn sum_of_squares(g: &Tensor) -> Option<f64> {
        with_f32(g, |data| {
            data.iter().fold(0f64, |acc, &x| {
                let x = x as f64;
                acc + x * x
            })
        })
    }

    /// `f` on the data of `t` if it is a contiguous f32 CPU tensor (its storage read-locked
    /// meanwhile), else `None`.
    fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
        if !eligible(t) {
            return None;
        }
        let (storage, layout) = t.storage_and_layout();
        let Storage::Cpu(CpuStorage::F32(data)) = &*storage else {
            return None;
        };
        let (a, b) = layout.contiguous_offsets()?;
        Some(f(&data[a..b]))
    }

    /// One AdamW step of parameter `p` with moments `m`, `v` and gradient `g`, in place; false
    /// (nothing done) unless all four are contiguous f32 CPU tensors.
    pub(super) fn step(
        p: &Tensor,
        m: &Tensor,
        v: &Tensor,
        g: &Tensor,
        c: &StepConsts,
    ) -> Result<bool> {
        if ![p, m, v].into_iter().all(eligible) {
            return Ok(false);
        }
        let done = with_f32(g, |g| {
            with_f32_mut(m, |m| {
                with_f32_mut(v, |v| {
                    with_f32_mut(p, |p| {
                        update(p, m, v, g, c);
                        Ok(())
                    })
                })
            })
        });
        match done {
            Some(r) => r.map(|()| true),
            None => Ok(false),
        }
    }

    /// The composed form element by element: `x * f32(c) + 0` is candle's `affine(c, 0)`.
    fn update(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], c: &StepConsts) {
        let f = |x: f64| x as f32;
        let coef = c.coef.map(f);
        let (b1, nb1, b2, nb2) = (f(c.b1), f(1.0 - c.b1), f(c.b2), f(1.0 - c.b2));
        let decay = c.decay.map(f);
        let (inv_bc2, eps, step) = (f(c.inv_bc2), f(c.eps), f(c.lr_over_bc1));
        p.par_chunks_mut(CHUNK)
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)))
            .for_each(|((p, m), (v, g))| {
                for (((p, m), v), &g) in p.iter_mut().zip(m).zip(v).zip(g) {
                    let g = match coef {
                        Some(k) => g * k + 0.0,
                        None => g,
                    };
                    *m = (*m * b1 + 0.0) + (g * nb1 + 0.0);
                    *v = (*v * b2 + 0.0) + (g * g * nb2 + 0.0);
                    let pd = match decay {
                        Some(d) => *p * d + 0.0,
                        None => *p,
                    };
                    let denom = (*v * inv_bc2 + 0.0).sqrt() * 1.0 + eps;
                    *p = pd - ((*m / denom) * step + 0.0);
                }
            });
    }

    /// Runs `f` on the f32 data of the contiguous CPU tensor `t`, mutably (candle's in-place op
    /// hook, which holds `t`'s storage lock meanwhile).
    fn with_f32_mut(t: &Tensor, f: impl FnOnce(&mut [f32]) -> Result<()>) -> Result<()> {
        struct Mutate<F>(RefCell<Option<F>>, RefCell<Option<Result<()>>>);
        impl<F: FnOnce(&mut [f32]) -> Result<()>> InplaceOp1 for Mutate<F> {
            fn name(&self) -> &'static str {
                "adamw-cpu-step"
            }
            fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
                let CpuStorage::F32(data) = s else {
                    candle_core::bail!("adamw-cpu-step: f32 only");
                };
                let Some((a, b)) = l.contiguous_offsets() else {
                    candle_core::bail!("adamw-cpu-step: tensor must be contiguous");
                };
                if let Some(f) = self.0.borrow_mut().take() {
                    *self.1.borrow_mut() = Some(f(&mut data[a..b]));
                }
                Ok(())
            }
        }
        let op = Mutate(RefCell::new(Some(f)), RefCell::new(None));
        t.inplace_op1(&op)?;
        op.1.into_inner().unwrap_or(Ok(()))
    }
}
