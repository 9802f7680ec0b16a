//! The two-stream Gemma of π0 (openpi `models/gemma.py`): per layer, the PaliGemma prefix and
//! the action expert keep their own weights (norms, projections, MLP) but attend jointly over
//! their concatenated sequence with grouped kv heads and RoPE; the prefix hook is where
//! StrataVLA's adapters enter.

use candle_core::{DType, Module, Tensor, D};
use candle_nn::VarBuilder;

use super::{GemmaConfig, Pi0};
use crate::nn::Linear;
use crate::Result;

/// Gemma RMSNorm: `x · rsqrt(mean(x²) + eps) · (1 + w)`, in f32. `1 + w` is formed per call
/// (a width-long add) so that a trained `w` is always the live value.
#[derive(Debug, Clone)]
pub(super) struct GemmaRmsNorm {
    weight: Tensor,
    eps: f32,
}

impl GemmaRmsNorm {
    pub(super) fn load(dim: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            eps: eps as f32,
        })
    }

    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let scale = (self.weight.to_dtype(DType::F32)? + 1.0)?;
        crate::nn::rms_norm(&x.to_dtype(DType::F32)?, &scale, self.eps)?.to_dtype(dtype)
    }
}

/// One Gemma decoder layer's weights (`layers.N`): the attention projections are used by the
/// shared attention, the rest per stream.
#[derive(Debug, Clone)]
pub(super) struct StreamLayer {
    input_layernorm: GemmaRmsNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    post_attention_layernorm: GemmaRmsNorm,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl StreamLayer {
    pub(super) fn load(g: &GemmaConfig, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        let (w, hd) = (g.width, g.head_dim);
        let attn = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Ok(Self {
            input_layernorm: GemmaRmsNorm::load(w, eps, vb.pp("input_layernorm"))?,
            q_proj: Linear::load(w, g.num_heads * hd, false, attn.pp("q_proj"))?,
            k_proj: Linear::load(w, g.num_kv_heads * hd, false, attn.pp("k_proj"))?,
            v_proj: Linear::load(w, g.num_kv_heads * hd, false, attn.pp("v_proj"))?,
            o_proj: Linear::load(g.num_heads * hd, w, false, attn.pp("o_proj"))?,
            post_attention_layernorm: GemmaRmsNorm::load(
                w,
                eps,
                vb.pp("post_attention_layernorm"),
            )?,
            gate_proj: Linear::load(w, g.mlp_dim, false, mlp.pp("gate_proj"))?,
            up_proj: Linear::load(w, g.mlp_dim, false, mlp.pp("up_proj"))?,
            down_proj: Linear::load(g.mlp_dim, w, false, mlp.pp("down_proj"))?,
        })
    }

    fn mlp(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let gate = crate::nn::gelu_tanh(&self.gate_proj.forward(x)?)?;
        self.down_proj.forward(&(gate * self.up_proj.forward(x)?)?)
    }
}

/// The one place where something outside π0 can change the backbone: called with the prefix
/// stream's output after every layer, it returns replacement hidden states or `None` to leave
/// them. StrataVLA's Geometry Adapters are implemented through it (`strata_vla`); the suffix
/// (state and action tokens) is never passed, and language positions are the hook's to keep.
/// Used alike by the training forward and the inference prefix pass, so the KV cache holds the
/// hooked prefix and the denoising steps never call it.
pub trait PrefixHook {
    fn after_prefix_layer(&self, layer: usize, hidden: &Tensor) -> Result<Option<Tensor>>;
}

/// What one pass through the layers attends with: query positions `[B, Lq]`, the additive mask
/// `[B, Lq, Lk]`, earlier keys/values to attend to, whether to record this pass's keys/values,
/// and the prefix hook.
pub(super) struct PassInputs<'a> {
    pub(super) positions: &'a Tensor,
    pub(super) mask: &'a Tensor,
    pub(super) cache: Option<&'a KvCache>,
    pub(super) record: bool,
    pub(super) hook: Option<&'a dyn PrefixHook>,
}

/// What every layer of one pass shares (see [`Pi0::layer_context`]).
#[derive(Debug, Clone)]
pub(super) struct LayerContext {
    cos: Tensor,
    sin: Tensor,
    mask: Tensor,
}

/// One joint layer's outputs per present stream and its own keys/values.
pub(super) struct LayerOutput {
    pub(super) prefix: Option<Tensor>,
    pub(super) suffix: Option<Tensor>,
    kv: (Tensor, Tensor),
}

/// Per-layer keys (after RoPE) and values of the prefix: `[B, kv_heads, Lp, head_dim]` each.
#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<(Tensor, Tensor)>,
}

impl Pi0 {
    /// RoPE cos/sin `[B, L, head_dim/2]` for f32 positions `[B, L]` (angles in f32, as the
    /// official code computes them), kept in f32 for half-precision models
    /// ([`crate::nn::rope`] rotates those in f32).
    fn rope_tables(&self, positions: &Tensor) -> Result<(Tensor, Tensor)> {
        let hd = self.cfg.paligemma.head_dim;
        let inv: Vec<f32> = (0..hd / 2)
            .map(|i| 1.0 / (self.cfg.rope_theta as f32).powf((2 * i) as f32 / hd as f32))
            .collect();
        let inv = Tensor::from_vec(inv, (1, 1, hd / 2), self.device())?;
        let angles = positions.unsqueeze(D::Minus1)?.broadcast_mul(&inv)?;
        let dtype = crate::nn::compute_dtype(self.dtype());
        Ok((
            angles.cos()?.to_dtype(dtype)?,
            angles.sin()?.to_dtype(dtype)?,
        ))
    }

    /// What every layer of one pass shares: the RoPE tables of the query positions and the
    /// additive mask `[B, 1, Lq, Lk]` in the compute dtype.
    pub(super) fn layer_context(&self, positions: &Tensor, mask: &Tensor) -> Result<LayerContext> {
        let (cos, sin) = self.rope_tables(positions)?;
        // Added to the scores after they are upcast (see `grouped_attention`).
        let mask = mask
            .to_dtype(crate::nn::compute_dtype(self.dtype()))?
            .unsqueeze(1)?;
        Ok(LayerContext { cos, sin, mask })
    }

    /// Joint-attention layer `l` over the present streams (openpi `gemma.py`'s `Block`: each
    /// stream with its own weights, one attention over the concatenated sequence), then the
    /// prefix hook. `cache` supplies earlier keys/values the queries also attend to; the layer's
    /// own keys/values (after RoPE) are returned for recording.
    pub(super) fn joint_layer(
        &self,
        l: usize,
        prefix: Option<&Tensor>,
        suffix: Option<&Tensor>,
        ctx: &LayerContext,
        cache: Option<&KvCache>,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<LayerOutput> {
        let g = &self.cfg.paligemma;
        let (h, kvh, hd) = (g.num_heads, g.num_kv_heads, g.head_dim);
        let (pl, el) = (&self.prefix_layers[l], &self.expert_layers[l]);
        let streams: Vec<(&StreamLayer, &Tensor)> = [(pl, prefix), (el, suffix)]
            .into_iter()
            .filter_map(|(layer, x)| x.map(|x| (layer, x)))
            .collect();
        let mut qs = Vec::new();
        let mut ks = Vec::new();
        let mut vs = Vec::new();
        let mut lens = Vec::new();
        for (layer, x) in &streams {
            let (b, n, _) = x.dims3()?;
            let hx = layer.input_layernorm.forward(x)?;
            let heads = |t: Tensor, nh: usize| -> candle_core::Result<Tensor> {
                t.reshape((b, n, nh, hd))?.transpose(1, 2)?.contiguous()
            };
            qs.push(heads(layer.q_proj.forward(&hx)?, h)?);
            ks.push(heads(layer.k_proj.forward(&hx)?, kvh)?);
            vs.push(heads(layer.v_proj.forward(&hx)?, kvh)?);
            lens.push(n);
        }
        let q = crate::nn::rope(&Tensor::cat(&qs, 2)?, &ctx.cos, &ctx.sin)?;
        let k_own = crate::nn::rope(&Tensor::cat(&ks, 2)?, &ctx.cos, &ctx.sin)?;
        let v_own = Tensor::cat(&vs, 2)?;
        let (k, v) = match cache {
            Some(c) => {
                let (ck, cv) = &c.layers[l];
                (
                    Tensor::cat(&[ck, &k_own], 2)?,
                    Tensor::cat(&[cv, &v_own], 2)?,
                )
            }
            None => (k_own.clone(), v_own.clone()),
        };
        let att = grouped_attention(&q, &k, &v, &ctx.mask, (hd as f64).powf(-0.5))?;
        // Split back per stream, then o_proj, residual and MLP with each stream's weights.
        let mut start = 0;
        let mut outs = Vec::new();
        for ((layer, x), n) in streams.iter().zip(&lens) {
            let a = att.narrow(1, start, *n)?;
            start += n;
            let x = (*x + layer.o_proj.forward(&a)?)?;
            let m = layer.mlp(&layer.post_attention_layernorm.forward(&x)?)?;
            outs.push((x + m)?);
        }
        let mut outs = outs.into_iter();
        // Outputs come in stream order; an absent stream takes none.
        let mut prefix = if prefix.is_some() { outs.next() } else { None };
        if let (Some(h), Some(x)) = (hook, prefix.as_ref()) {
            if let Some(changed) = h.after_prefix_layer(l, x)? {
                prefix = Some(changed);
            }
        }
        let suffix = if suffix.is_some() { outs.next() } else { None };
        Ok(LayerOutput {
            prefix,
            suffix,
            kv: (k_own, v_own),
        })
    }

    /// Runs the layers over the present streams. `positions` `[B, Lq]` and `mask` `[B, Lq, Lk]`
    /// (additive) cover the queries of this pass; `cache` supplies earlier keys/values (the
    /// prefix) that the queries also attend to; with `record`, this pass's keys/values are
    /// returned as a new cache.
    pub(super) fn run_layers(
        &self,
        mut prefix: Option<Tensor>,
        mut suffix: Option<Tensor>,
        pass: PassInputs<'_>,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<KvCache>)> {
        let PassInputs {
            positions,
            mask,
            cache,
            record,
            hook,
        } = pass;
        let ctx = self.layer_context(positions, mask)?;
        let mut recorded = Vec::new();
        for l in 0..self.prefix_layers.len() {
            let out = self.joint_layer(l, prefix.as_ref(), suffix.as_ref(), &ctx, cache, hook)?;
            if record {
                recorded.push(out.kv);
            }
            (prefix, suffix) = (out.prefix, out.suffix);
        }
        let prefix = prefix.map(|x| self.prefix_norm.forward(&x)).transpose()?;
        let suffix = suffix.map(|x| self.expert_norm.forward(&x)).transpose()?;
        let cache = record.then_some(KvCache { layers: recorded });
        Ok((prefix, suffix, cache))
    }
}

/// Eager attention with grouped kv heads: q `[B, H, Lq, hd]`, k/v `[B, KV, Lk, hd]`, additive
/// mask `[B, 1, Lq, Lk]` (in [`crate::nn::compute_dtype`] of q's dtype), scale applied to the
/// scores, softmax in f32. Returns `[B, Lq, H·hd]`. OFT's Llama uses it too (`oft::llama`).
pub(crate) fn grouped_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: &Tensor,
    scale: f64,
) -> candle_core::Result<Tensor> {
    let (b, h, lq, hd) = q.dims4()?;
    let kvh = k.dim(1)?;
    let lk = k.dim(2)?;
    let g = h / kvh;
    // Heads j·g .. (j+1)·g share kv head j (repeat_kv): fold them into the row dim.
    let qg = q.reshape((b, kvh, g * lq, hd))?;
    if !crate::nn::tracked(&[q, k, v]) && [q, k, v, mask].into_iter().all(crate::nn::is_cpu_f32) {
        // Inference on the CPU: blocked products with scale, mask and softmax in between.
        let mask = crate::nn::CpuMask {
            mask,
            scale: scale as f32,
        };
        let out = crate::nn::attention_cpu(&qg, k, v, Some(mask))?;
        return out
            .reshape((b, h, lq, hd))?
            .transpose(1, 2)?
            .reshape((b, lq, h * hd));
    }
    let scores = qg.matmul(&k.t()?)?.reshape((b, h, lq, lk))?;
    if scores.dtype() == DType::F32 {
        let probs = crate::nn::masked_softmax(&scores, mask, scale)?;
        return attend_values(&probs, v, (b, kvh, g, lq, lk, hd));
    }
    let scores = (scores * scale)?;
    // Half-precision scores are upcast before the mask is added (as openpi's f32 logits are):
    // f16 cannot hold the mask value (it would become −inf, and fully masked pad rows NaN).
    let scores = scores
        .to_dtype(crate::nn::compute_dtype(scores.dtype()))?
        .broadcast_add(mask)?
        .to_dtype(crate::nn::softmax_dtype(scores.dtype()))?;
    let probs = crate::nn::softmax_last_dim(&scores)?.to_dtype(v.dtype())?;
    attend_values(&probs, v, (b, kvh, g, lq, lk, hd))
}

/// `probs · v` with heads grouped over their kv head, back to `[B, Lq, H·hd]`.
fn attend_values(
    probs: &Tensor,
    v: &Tensor,
    (b, kvh, g, lq, lk, hd): (usize, usize, usize, usize, usize, usize),
) -> candle_core::Result<Tensor> {
    let out = probs
        .reshape((b, kvh, g * lq, lk))?
        .matmul(v)?
        .reshape((b, kvh * g, lq, hd))?;
    out.transpose(1, 2)?.reshape((b, lq, kvh * g * hd))
}
