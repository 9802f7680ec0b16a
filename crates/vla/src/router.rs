//! Task-aware geometry router (paper §Task-Aware Geometry Routing): decides per observation how
//! much geometry to inject, and whether to compute it at all.
//!
//! `s_text = σ(text_out(GELU(text_proj(MeanPool T0))))` over the valid language tokens of the
//! prefix embedding; `h = GELU(vis_proj(MeanPool V0))` over the image tokens of valid cameras,
//! `p_occ = σ(occ_out h)`, `p_crowd = σ(crowd_out h)`, `s_vis = max(p_occ, p_crowd)`. A
//! parameter-free quality score per view on the channel-mean image in [0, 1],
//! `q = 0.6·clip(Var_HW/0.1, 0, 1) + 0.4·clip(1 − frac(>0.95) − frac(<0.05), 0, 1)`, averaged over
//! views, gates the result: `α = 1[q ≥ τ_q]·q·σ(w_text·s_text + w_vis·s_vis + b)`. At inference
//! `α < τ_route` becomes 0 and the model skips VGGT and every adapter. GELU is the exact erf form.

use candle_core::{DType, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use strata_models::nn::Linear;
use strata_models::pi0::{Embedded, Pi0, Pi0Inputs};
use strata_models::{Error, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterConfig {
    /// Width of the prefix embeddings (π0: 2048).
    pub hidden_size: usize,
    pub router_hidden: usize,
    /// Quality threshold τ_q below which geometry is off.
    pub tau_q: f64,
    /// Inference threshold τ_route below which VGGT and the adapters are skipped.
    pub tau_route: f64,
}

impl RouterConfig {
    /// The paper's defaults: hidden 256, τ_q = 0.25, τ_route = 0.10.
    pub fn new(hidden_size: usize) -> Self {
        Self {
            hidden_size,
            router_hidden: 256,
            tau_q: 0.25,
            tau_route: 0.10,
        }
    }
}

/// Every quantity the router computes, each `[B]`.
#[derive(Debug, Clone)]
pub struct RouterOutput {
    pub s_text: Tensor,
    pub p_occ: Tensor,
    pub p_crowd: Tensor,
    pub s_vis: Tensor,
    pub quality: Tensor,
    /// The continuous gate (what training uses).
    pub alpha: Tensor,
    /// The gate with values below τ_route set to 0 (inference).
    pub alpha_inference: Tensor,
}

/// Training-time dropout inside both routing heads (paper line 922: "a dropout rate of 0.1
/// inside both routing heads"): on each head's hidden activation, between its GELU and its output
/// layer — the one place a two-layer head has for it (the paper does not say where). The masks
/// come from `seed` (the trainer derives it from the run seed and the update), so a resumed
/// run draws the same ones; kept units are scaled by 1 / (1 − p), so inference (no dropout)
/// needs no rescaling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadDropout {
    pub p: f64,
    pub seed: u64,
}

impl HeadDropout {
    /// Two `[b, h]` masks (text head, visual head) of 0 and 1 / (1 − p).
    fn masks(&self, b: usize, h: usize, device: &candle_core::Device) -> Result<[Tensor; 2]> {
        let mut rng = strata_models::rng::SplitMix64::new(self.seed);
        let keep = (1.0 / (1.0 - self.p)) as f32;
        let mut draw = || -> Result<Tensor> {
            let m: Vec<f32> = (0..b * h)
                .map(|_| if rng.uniform() < self.p { 0.0 } else { keep })
                .collect();
            Ok(Tensor::from_vec(m, (b, h), device)?)
        };
        Ok([draw()?, draw()?])
    }
}

/// `geometry_router.*`.
#[derive(Debug, Clone)]
pub struct GeometryRouter {
    text_proj: Linear,
    text_out: Linear,
    vis_proj: Linear,
    occ_out: Linear,
    crowd_out: Linear,
    w_text: Tensor,
    w_vis: Tensor,
    b: Tensor,
    cfg: RouterConfig,
}

/// Mean over the positions where `mask` is non-zero: x `[B, N, D]`, mask `[B, N]` → `[B, D]`
/// (zeros when a row has no valid position).
fn masked_mean(x: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let m = mask.ne(0u8)?.to_dtype(x.dtype())?;
    let sum = x.broadcast_mul(&m.unsqueeze(2)?)?.sum(1)?;
    let count = m.sum_keepdim(1)?.clamp(1f32, f32::MAX)?;
    Ok(sum.broadcast_div(&count)?)
}

impl GeometryRouter {
    pub fn new(cfg: &RouterConfig, vb: VarBuilder) -> Result<Self> {
        let (d, h) = (cfg.hidden_size, cfg.router_hidden);
        Ok(Self {
            text_proj: Linear::load(d, h, true, vb.pp("text_proj"))?,
            text_out: Linear::load(h, 1, true, vb.pp("text_out"))?,
            vis_proj: Linear::load(d, h, true, vb.pp("vis_proj"))?,
            occ_out: Linear::load(h, 1, true, vb.pp("occ_out"))?,
            crowd_out: Linear::load(h, 1, true, vb.pp("crowd_out"))?,
            w_text: vb.get(1, "w_text")?,
            w_vis: vb.get(1, "w_vis")?,
            b: vb.get(1, "b")?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &RouterConfig {
        &self.cfg
    }

    /// Parameter count.
    pub fn num_params(cfg: &RouterConfig) -> usize {
        let (d, h) = (cfg.hidden_size, cfg.router_hidden);
        2 * (d * h + h) + 3 * (h + 1) + 3
    }

    /// Routes a batch. `lang` `[B, L, D]` with `lang_mask` `[B, L]`; `visual` `[B, Nv, D]` with
    /// `visual_mask` `[B, Nv]` (image tokens of valid cameras); `quality` `[B]` from
    /// [`quality_score`] on the views geometry would use. Inference: no dropout.
    pub fn forward(
        &self,
        lang: &Tensor,
        lang_mask: &Tensor,
        visual: &Tensor,
        visual_mask: &Tensor,
        quality: &Tensor,
    ) -> Result<RouterOutput> {
        self.forward_t(lang, lang_mask, visual, visual_mask, quality, None)
    }

    /// [`Self::forward`] with the heads' training dropout when `dropout` is given.
    pub fn forward_t(
        &self,
        lang: &Tensor,
        lang_mask: &Tensor,
        visual: &Tensor,
        visual_mask: &Tensor,
        quality: &Tensor,
        dropout: Option<HeadDropout>,
    ) -> Result<RouterOutput> {
        let b = lang.dim(0)?;
        if quality.dims() != [b] {
            return Err(Error::Input(format!(
                "router quality must be [{b}], got {:?}",
                quality.dims()
            )));
        }
        let sig =
            |t: Tensor| -> Result<Tensor> { Ok(candle_nn::ops::sigmoid(&t.squeeze(D::Minus1)?)?) };
        let t = masked_mean(lang, lang_mask)?;
        let mut ht = self.text_proj.forward(&t)?.gelu_erf()?;
        let v = masked_mean(visual, visual_mask)?;
        let mut hv = self.vis_proj.forward(&v)?.gelu_erf()?;
        if let Some(d) = dropout.filter(|d| d.p > 0.0) {
            let [mt, mv] = d.masks(b, self.cfg.router_hidden, ht.device())?;
            ht = ht.mul(&mt.to_dtype(ht.dtype())?)?;
            hv = hv.mul(&mv.to_dtype(hv.dtype())?)?;
        }
        let s_text = sig(self.text_out.forward(&ht)?)?;
        let p_occ = sig(self.occ_out.forward(&hv)?)?;
        let p_crowd = sig(self.crowd_out.forward(&hv)?)?;
        let s_vis = p_occ.maximum(&p_crowd)?;
        let quality = quality.to_dtype(s_text.dtype())?;
        let logit = ((s_text.broadcast_mul(&self.w_text)? + s_vis.broadcast_mul(&self.w_vis)?)?
            .broadcast_add(&self.b))?;
        let on = quality.ge(self.cfg.tau_q)?.to_dtype(quality.dtype())?;
        let alpha = (on * &quality)?.mul(&candle_nn::ops::sigmoid(&logit)?)?;
        let keep = alpha.ge(self.cfg.tau_route)?.to_dtype(alpha.dtype())?;
        let alpha_inference = (&alpha * keep)?;
        Ok(RouterOutput {
            s_text,
            p_occ,
            p_crowd,
            s_vis,
            quality,
            alpha,
            alpha_inference,
        })
    }
}

/// The parameter-free image-quality score `[B]` of views `[B, S, 3, H, W]` in [0, 1]: contrast
/// (population variance of the channel-mean image) and exposure (share of pixels neither above
/// 0.95 nor below 0.05), averaged over views.
pub fn quality_score(views: &Tensor) -> Result<Tensor> {
    if views.rank() != 5 || views.dim(2)? != 3 {
        return Err(Error::Input(format!(
            "quality score needs views [B, S, 3, H, W] in [0, 1], got {:?}",
            views.dims()
        )));
    }
    let x = views.to_dtype(DType::F32)?.mean(2)?; // [B, S, H, W]
    let (b, s, h, w) = x.dims4()?;
    let x = x.reshape((b, s, h * w))?;
    let mean = x.mean_keepdim(2)?;
    let var = x.broadcast_sub(&mean)?.sqr()?.mean(2)?;
    let bright = x.gt(0.95f32)?.to_dtype(DType::F32)?.mean(2)?;
    let dark = x.lt(0.05f32)?.to_dtype(DType::F32)?.mean(2)?;
    let contrast = (var / 0.1)?.clamp(0f32, 1f32)?;
    let exposure = ((1.0 - bright)? - dark)?.clamp(0f32, 1f32)?;
    let q = ((contrast * 0.6)? + (exposure * 0.4)?)?;
    Ok(q.mean(1)?)
}

/// What the router reads of π0's prefix embedding, and where the adapters write: `embed_prefix`
/// puts every camera's image tokens first and the language tokens after them (openpi `pi0.py`
/// `embed_prefix`). One function for serving (`StrataPolicy::step`) and training
/// (`strata_train::forward`), so the two cannot disagree on the split.
#[derive(Debug, Clone)]
pub struct PrefixTokens {
    /// Image-token embeddings `[B, n_img, D]`.
    pub visual: Tensor,
    /// Which image tokens are real (their camera is present) `[B, n_img]`.
    pub visual_mask: Tensor,
    /// Language-token embeddings `[B, Lp − n_img, D]` (their mask is the inputs' `lang_masks`).
    pub lang: Tensor,
    n_img: usize,
    len: usize,
}

impl PrefixTokens {
    /// Splits `prefix`, π0's embedding of `inputs`.
    pub fn split(pi0: &Pi0, inputs: &Pi0Inputs, prefix: &Embedded) -> Result<Self> {
        let n_img = inputs.images.len() * pi0.config().vision.num_patches();
        let len = prefix.embs.dim(1)?;
        Ok(Self {
            visual: prefix.embs.narrow(1, 0, n_img)?,
            visual_mask: prefix.pad_masks.narrow(1, 0, n_img)?.ne(0f32)?,
            lang: prefix.embs.narrow(1, n_img, len - n_img)?,
            n_img,
            len,
        })
    }

    /// The adapters' query mask `M_img`, `[batch, Lp]` u8: 1 at every image-token position.
    pub fn image_mask(&self, batch: usize) -> Result<Tensor> {
        let mut m = vec![0u8; self.len];
        m[..self.n_img].fill(1);
        let mask = Tensor::from_vec(m, (1, self.len), self.visual.device())?;
        Ok(if batch == 1 {
            mask
        } else {
            mask.broadcast_as((batch, self.len))?.contiguous()?
        })
    }
}
