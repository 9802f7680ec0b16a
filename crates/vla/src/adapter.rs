//! Geometry Adapter (paper §Hierarchical Geometric Injection): image tokens of a backbone layer
//! cross-attend to the geometry memory and add a gated, zero-initialised update.
//!
//! `Q = LN_2d(X)·Wq`, `K = LN_3d(V3d)·Wk`, `U = LN_3d(V3d)·Wv` (no biases), multi-head
//! `softmax(QKᵀ/√d_h)·U`, concat, `·Wo`; `Δ = γ·(Z·W_up + b_up)`; `x = X + α·Scatter(Δ, M_img)`.
//! With `W_up = 0, b_up = 0` (the initialisation) Δ is exactly zero, so an untrained adapter
//! leaves the base policy unchanged bit for bit.

use std::cell::RefCell;
use std::collections::BTreeMap;

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use strata_models::nn::{sdpa, LayerNorm, Linear};
use strata_models::pi0::PrefixHook;
use strata_models::{Error, Result};

/// Sizes of one adapter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometryAdapterConfig {
    /// Backbone width D (2048 for π0's PaliGemma).
    pub hidden_size: usize,
    /// Geometry memory width Dg (2048 for VGGT-1B: frame ‖ global).
    pub geometry_dim: usize,
    /// Interaction width D_s.
    pub interaction_dim: usize,
    pub num_heads: usize,
    pub layer_norm_eps: f64,
}

impl GeometryAdapterConfig {
    /// The paper's defaults for a backbone of width `hidden_size`: D_s = 512, 8 heads.
    pub fn new(hidden_size: usize, geometry_dim: usize) -> Self {
        Self {
            hidden_size,
            geometry_dim,
            interaction_dim: 512,
            num_heads: 8,
            layer_norm_eps: 1e-5,
        }
    }
}

/// One Geometry Adapter (`geometry_adapters.L.*`).
#[derive(Debug, Clone)]
pub struct GeometryAdapter {
    norm_2d: LayerNorm,
    norm_3d: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    up_proj: Linear,
    gamma: Tensor,
    num_heads: usize,
}

impl GeometryAdapter {
    pub fn new(cfg: &GeometryAdapterConfig, vb: VarBuilder) -> Result<Self> {
        let (d, dg, ds) = (cfg.hidden_size, cfg.geometry_dim, cfg.interaction_dim);
        if cfg.num_heads == 0 || !ds.is_multiple_of(cfg.num_heads) {
            return Err(Error::Config(format!(
                "geometry adapter: interaction_dim {ds} is not divisible by num_heads {}",
                cfg.num_heads
            )));
        }
        let eps = cfg.layer_norm_eps;
        Ok(Self {
            norm_2d: LayerNorm::load(d, eps, vb.pp("norm_2d"))?,
            norm_3d: LayerNorm::load(dg, eps, vb.pp("norm_3d"))?,
            q_proj: Linear::load(d, ds, false, vb.pp("q_proj"))?,
            k_proj: Linear::load(dg, ds, false, vb.pp("k_proj"))?,
            v_proj: Linear::load(dg, ds, false, vb.pp("v_proj"))?,
            o_proj: Linear::load(ds, ds, false, vb.pp("o_proj"))?,
            up_proj: Linear::load(ds, d, true, vb.pp("up_proj"))?,
            gamma: vb.get(1, "gamma")?,
            num_heads: cfg.num_heads,
        })
    }

    /// The update Δ `[B, N, D]` for every position of `x` (queries are independent, so computing
    /// all positions and masking equals gathering the image tokens first).
    pub fn delta(&self, x: &Tensor, memory: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let ng = memory.dim(1)?;
        let h = self.num_heads;
        let q = self.q_proj.forward(&self.norm_2d.forward(x)?)?;
        let m = self.norm_3d.forward(&memory.to_dtype(x.dtype())?)?;
        let k = self.k_proj.forward(&m)?;
        let v = self.v_proj.forward(&m)?;
        let ds = q.dim(2)?;
        let hd = ds / h;
        let heads = |t: Tensor, len: usize| -> candle_core::Result<Tensor> {
            t.reshape((b, len, h, hd))?.transpose(1, 2)?.contiguous()
        };
        let z = sdpa(
            &heads(q, n)?,
            &heads(k, ng)?,
            &heads(v, ng)?,
            (hd as f64).powf(-0.5),
        )?
        .transpose(1, 2)?
        .reshape((b, n, ds))?;
        let z = self.o_proj.forward(&z)?;
        Ok(self.up_proj.forward(&z)?.broadcast_mul(&self.gamma)?)
    }

    /// `x + α·Scatter(Δ, M_img)`: x `[B, N, D]`, image-token mask `[B, N]` (non-zero = image
    /// token), memory `[B, Ng, Dg]`, α `[B]`. Returns the new hidden states and Δ as applied.
    pub fn forward(
        &self,
        x: &Tensor,
        image_mask: &Tensor,
        memory: &Tensor,
        alpha: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (b, n, _) = x.dims3()?;
        if image_mask.dims() != [b, n] {
            return Err(Error::Input(format!(
                "image-token mask {:?} does not match hidden states [{b}, {n}, _]",
                image_mask.dims()
            )));
        }
        if memory.rank() != 3 || memory.dim(0)? != b {
            return Err(Error::Input(format!(
                "geometry memory must be [{b}, Ng, Dg], got {:?}",
                memory.dims()
            )));
        }
        if alpha.dims() != [b] {
            return Err(Error::Input(format!(
                "alpha must be [{b}], got {:?}",
                alpha.dims()
            )));
        }
        let gate = image_mask
            .ne(0u8)?
            .to_dtype(x.dtype())?
            .broadcast_mul(&alpha.to_dtype(x.dtype())?.unsqueeze(1)?)?
            .unsqueeze(2)?;
        let applied = self.delta(x, memory)?.broadcast_mul(&gate)?;
        Ok(((x + &applied)?, applied))
    }

    /// Parameter count of one adapter.
    pub fn num_params(cfg: &GeometryAdapterConfig) -> usize {
        let (d, dg, ds) = (cfg.hidden_size, cfg.geometry_dim, cfg.interaction_dim);
        2 * d + 2 * dg + ds * d + 2 * ds * dg + ds * ds + d * ds + d + 1
    }
}

/// ‖Δ‖₂ / ‖H‖₂ over the whole tensor (the paper's per-layer injection ratio).
pub fn injection_ratio(delta: &Tensor, hidden_before: &Tensor) -> Result<f64> {
    let num = delta
        .to_dtype(DType::F64)?
        .sqr()?
        .sum_all()?
        .to_scalar::<f64>()?
        .sqrt();
    let den = hidden_before
        .to_dtype(DType::F64)?
        .sqr()?
        .sum_all()?
        .to_scalar::<f64>()?
        .sqrt();
    Ok(if den > 0.0 { num / den } else { 0.0 })
}

/// The prefix hook that runs the adapters: after each adapted layer, image tokens attend to the
/// geometry memory; the injection ratio ‖ΔH‖/‖H‖ of each layer is recorded.
pub struct GeometryInjection<'a> {
    adapters: &'a BTreeMap<usize, GeometryAdapter>,
    image_mask: Tensor,
    memory: Tensor,
    alpha: Tensor,
    ratios: RefCell<Vec<(usize, f64)>>,
}

impl<'a> GeometryInjection<'a> {
    /// `image_mask` `[B, Lp]` marks image-token positions of the prefix; `alpha` `[B]`.
    pub fn new(
        adapters: &'a BTreeMap<usize, GeometryAdapter>,
        image_mask: Tensor,
        memory: Tensor,
        alpha: Tensor,
    ) -> Self {
        Self {
            adapters,
            image_mask,
            memory,
            alpha,
            ratios: RefCell::new(Vec::new()),
        }
    }

    /// (layer, ‖ΔH_l‖₂ / ‖H_l‖₂) of every adapter that ran.
    pub fn ratios(&self) -> Vec<(usize, f64)> {
        self.ratios.borrow().clone()
    }
}

impl PrefixHook for GeometryInjection<'_> {
    fn after_prefix_layer(&self, layer: usize, hidden: &Tensor) -> Result<Option<Tensor>> {
        let Some(ga) = self.adapters.get(&layer) else {
            return Ok(None);
        };
        let (out, delta) = ga.forward(hidden, &self.image_mask, &self.memory, &self.alpha)?;
        self.ratios
            .borrow_mut()
            .push((layer, injection_ratio(&delta, hidden)?));
        Ok(Some(out))
    }
}
