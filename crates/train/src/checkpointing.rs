//! Gradient checkpointing over π0's joint-attention layers (paper appendix, implementation
//! notes: "gradient checkpointing over the 18 joint-attention layers").
//!
//! The forward runs the layers one at a time on detached inputs and keeps only each layer's
//! input (the prefix and suffix streams, `[B, L, width]` each) instead of every activation inside
//! it. The backward walks the layers from last to first: it recomputes layer `l` from its stored
//! input, made a variable, and back-propagates the surrogate `Σ out · ∂L/∂out`, which yields the
//! layer's parameter gradients and `∂L/∂input`. The gradients at the first layer's inputs, and at
//! α (which every adapter reads), finally flow back through the embeddings and the router the
//! same way. This is `torch.utils.checkpoint` per layer; candle has no such hook, so the loop is
//! explicit. The result equals plain backward up to float summation order
//! (`tests/checkpointing.rs`).

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use strata_models::pi0::PrefixHook;
use strata_vla::adapter::GeometryInjection;
use strata_vla::router::HeadDropout;

use crate::forward::{condition, loss, objective, Batch, BatchPass, Gate, LossOut};
use crate::params::StageModel;
use crate::Result;

fn as_hook<'a>(h: &'a Option<GeometryInjection<'_>>) -> Option<&'a dyn PrefixHook> {
    h.as_ref().map(|h| h as &dyn PrefixHook)
}

/// The loss of `batch` and the gradients of its total, through plain backward or with the
/// joint-attention layers checkpointed. Arguments as [`crate::forward::loss`].
#[allow(clippy::too_many_arguments)]
pub fn loss_and_grads(
    model: &StageModel,
    batch: &Batch,
    gate: Gate,
    noise: &Tensor,
    time: &Tensor,
    gate_weight: f64,
    dropout: Option<HeadDropout>,
    checkpointing: bool,
) -> Result<(LossOut, GradStore)> {
    if !checkpointing {
        let out = loss(model, batch, gate, noise, time, gate_weight, dropout)?;
        let grads = out.total.backward()?;
        return Ok((out, grads));
    }
    let c = condition(model, batch, gate, dropout)?;
    let stack =
        model
            .pi0
            .train_stack(&c.prefix, &batch.inputs.state, &batch.actions, noise, time)?;
    let alpha = c.alpha.detach();

    // Forward: each layer on detached inputs; only the inputs are kept.
    let n = stack.num_layers();
    let mut inputs = Vec::with_capacity(n);
    let (mut p, mut s) = (c.prefix.embs.detach(), stack.suffix.embs.detach());
    let hook = c.hook(model, &alpha);
    for l in 0..n {
        let (np, ns) = stack.layer(l, &p, &s, as_hook(&hook))?;
        inputs.push((p, s));
        (p, s) = (np.detach(), ns.detach());
    }

    // Head and loss from the last suffix output, made a variable. The last prefix output feeds
    // nothing (the suffix read the prefix's keys and values inside the last layer).
    let last = Var::from_tensor(&s)?;
    let (_, sq) = stack.head(last.as_tensor())?;
    let pass = BatchPass {
        sq_err: sq.narrow(2, 0, batch.actions.dim(2)?)?,
        router_alpha: c.router_alpha.clone(),
        alpha: c.alpha.clone(),
    };
    let out = objective(model, batch, pass, gate_weight)?;
    let mut grads = out.total.backward()?;
    let mut g_suffix = grads.remove(last.as_tensor());
    let mut g_prefix: Option<Tensor> = None;
    let mut g_alpha: Option<Tensor> = None;

    // Backward, last layer first: recompute, then back-propagate the surrogate.
    for l in (0..n).rev() {
        let (p, s) = inputs.pop().expect("one input per layer");
        let (vp, vs, va) = (
            Var::from_tensor(&p)?,
            Var::from_tensor(&s)?,
            Var::from_tensor(&alpha)?,
        );
        let hook = c.hook(model, va.as_tensor());
        let (op, os) = stack.layer(l, vp.as_tensor(), vs.as_tensor(), as_hook(&hook))?;
        let Some(surrogate) = surrogate(&[(&op, g_prefix.as_ref()), (&os, g_suffix.as_ref())])?
        else {
            break;
        };
        let mut layer_grads = surrogate.backward()?;
        g_prefix = layer_grads.remove(vp.as_tensor());
        g_suffix = layer_grads.remove(vs.as_tensor());
        if let Some(ga) = layer_grads.remove(va.as_tensor()) {
            g_alpha = Some(match g_alpha {
                Some(acc) => (acc + ga)?,
                None => ga,
            });
        }
        grads.extend(layer_grads)?;
    }

    // Through the embeddings, the router (via α) and the suffix projections.
    if let Some(surrogate) = surrogate(&[
        (&c.prefix.embs, g_prefix.as_ref()),
        (&stack.suffix.embs, g_suffix.as_ref()),
        (&c.alpha, g_alpha.as_ref()),
    ])? {
        grads.extend(surrogate.backward()?)?;
    }
    Ok((out, grads))
}

/// `Σ_i sum(x_i · g_i)` over the pairs that have a gradient: its gradient with respect to each
/// `x_i` is `g_i`. `None` when no pair has one.
fn surrogate(pairs: &[(&Tensor, Option<&Tensor>)]) -> Result<Option<Tensor>> {
    let mut total: Option<Tensor> = None;
    for (x, g) in pairs {
        let Some(g) = g else { continue };
        let term = (*x * *g)?.sum_all()?;
        total = Some(match total {
            Some(t) => (t + term)?,
            None => term,
        });
    }
    Ok(total)
}
