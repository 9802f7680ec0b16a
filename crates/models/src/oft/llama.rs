//! The Llama-2 decoder of OpenVLA-OFT (transformers 4.40.1 `modeling_llama.py` as changed by
//! the fork moojink/transformers-openvla-oft): pre-RMSNorm layers with rotate-half RoPE over the
//! whole head and a SiLU-gated MLP, but **bidirectional** attention — every query sees every
//! non-pad key (the fork replaces the causal mask by its last row), which is what lets OFT
//! decode the whole action chunk in one pass. Positions are `arange(S)` whatever the padding.

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;

use super::config::LlamaConfig;
use crate::nn::Linear;
use crate::pi0::PrefixHook;
use crate::Result;

/// Llama RMSNorm: `w · x · rsqrt(mean(x²) + eps)`, the normalisation in at least f32
/// (`LlamaRMSNorm.forward` computes it in f32; an f64 model keeps f64, so its gradients can be
/// checked against finite differences).
#[derive(Debug, Clone)]
struct RmsNorm {
    weight: Tensor,
    eps: f32,
}

impl RmsNorm {
    fn load(dim: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            eps: eps as f32,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let up = crate::nn::compute_dtype(dtype);
        let w = self.weight.to_dtype(up)?;
        crate::nn::rms_norm(&x.to_dtype(up)?, &w, self.eps)?.to_dtype(dtype)
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    input_layernorm: RmsNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    post_attention_layernorm: RmsNorm,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl DecoderLayer {
    fn load(c: &LlamaConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (w, hd) = (c.hidden_size, c.head_dim());
        let (h, kv) = (c.num_attention_heads, c.kv_heads());
        let attn = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Ok(Self {
            input_layernorm: RmsNorm::load(w, c.rms_norm_eps, vb.pp("input_layernorm"))?,
            q_proj: Linear::load(w, h * hd, false, attn.pp("q_proj"))?,
            k_proj: Linear::load(w, kv * hd, false, attn.pp("k_proj"))?,
            v_proj: Linear::load(w, kv * hd, false, attn.pp("v_proj"))?,
            o_proj: Linear::load(h * hd, w, false, attn.pp("o_proj"))?,
            post_attention_layernorm: RmsNorm::load(
                w,
                c.rms_norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
            gate_proj: Linear::load(w, c.intermediate_size, false, mlp.pp("gate_proj"))?,
            up_proj: Linear::load(w, c.intermediate_size, false, mlp.pp("up_proj"))?,
            down_proj: Linear::load(c.intermediate_size, w, false, mlp.pp("down_proj"))?,
        })
    }

    fn forward(&self, x: &Tensor, ctx: &LayerContext) -> candle_core::Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let hd = ctx.head_dim;
        let h = self.input_layernorm.forward(x)?;
        let heads = |t: Tensor, nh: usize| -> candle_core::Result<Tensor> {
            t.reshape((b, n, nh, hd))?.transpose(1, 2)?.contiguous()
        };
        let q = heads(self.q_proj.forward(&h)?, ctx.heads)?;
        let k = heads(self.k_proj.forward(&h)?, ctx.kv_heads)?;
        let v = heads(self.v_proj.forward(&h)?, ctx.kv_heads)?;
        let q = crate::nn::rope(&q, &ctx.cos, &ctx.sin)?;
        let k = crate::nn::rope(&k, &ctx.cos, &ctx.sin)?;
        let a = crate::pi0::grouped_attention(&q, &k, &v, &ctx.mask, (hd as f64).powf(-0.5))?;
        let x = (x + self.o_proj.forward(&a)?)?;
        let hx = self.post_attention_layernorm.forward(&x)?;
        let gate = self.gate_proj.forward(&hx)?.silu()?;
        let m = self
            .down_proj
            .forward(&(gate * self.up_proj.forward(&hx)?)?)?;
        x + m
    }
}

/// What every layer of one pass shares: RoPE tables `[B, S, hd/2]` and the additive key mask
/// `[B, 1, S, S]`.
struct LayerContext {
    cos: Tensor,
    sin: Tensor,
    mask: Tensor,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

/// `language_model.model` (`LlamaModel`) of the OFT VLA, without `lm_head` (the L1 path never
/// reads logits).
#[derive(Debug, Clone)]
pub struct Llama {
    embed_tokens: candle_nn::Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    cfg: LlamaConfig,
}

impl Llama {
    /// `vb` is scoped at `language_model.model`.
    pub fn load(cfg: &LlamaConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let w = cfg.hidden_size;
        let embed = vb.get((cfg.vocab_size, w), "embed_tokens.weight")?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::load(cfg, vb.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            embed_tokens: candle_nn::Embedding::new(embed, w),
            layers,
            norm: RmsNorm::load(w, cfg.rms_norm_eps, vb.pp("norm"))?,
            cfg: cfg.clone(),
        })
    }

    /// `embed_tokens(ids)`: `[B, L]` u32 → `[B, L, D]` (no scaling, unlike Gemma).
    pub fn embed(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        self.embed_tokens.forward(ids)
    }

    /// The last hidden states (after the final norm) `[B, S, D]` of `embeds` `[B, S, D]` with
    /// `attention_mask` `[B, S]` (1 = attend, 0 = pad key), bidirectionally. `hook` sees the
    /// hidden states after every layer (StrataVLA's adapters), as π0's prefix does.
    pub fn forward(
        &self,
        embeds: &Tensor,
        attention_mask: &Tensor,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<Tensor> {
        let ctx = self.layer_context(embeds, attention_mask)?;
        let mut x = embeds.clone();
        for (l, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x, &ctx)?;
            if let Some(h) = hook {
                if let Some(changed) = h.after_prefix_layer(l, &x)? {
                    x = changed;
                }
            }
        }
        Ok(self.norm.forward(&x)?)
    }

    pub fn device(&self) -> &candle_core::Device {
        self.embed_tokens.embeddings().device()
    }

    pub fn dtype(&self) -> DType {
        self.embed_tokens.embeddings().dtype()
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// RoPE tables for positions `0..S` (angles in f32, as transformers computes them) and the
    /// pad-key mask: `f32::MIN` (transformers' `finfo.min`) on keys whose mask is 0, for every
    /// query row.
    fn layer_context(&self, embeds: &Tensor, attention_mask: &Tensor) -> Result<LayerContext> {
        let (b, s, _) = embeds.dims3()?;
        if attention_mask.dims() != [b, s] {
            crate::error::bail_input!(
                "attention mask {:?} does not fit the embeddings [{b}, {s}, _]",
                attention_mask.dims()
            );
        }
        let hd = self.cfg.head_dim();
        let dev = embeds.device();
        let inv: Vec<f32> = (0..hd / 2)
            .map(|i| 1.0 / (self.cfg.rope_theta as f32).powf((2 * i) as f32 / hd as f32))
            .collect();
        let inv = Tensor::from_vec(inv, (1, hd / 2), dev)?;
        let pos = Tensor::arange(0u32, s as u32, dev)?
            .to_dtype(DType::F32)?
            .unsqueeze(1)?;
        let angles = pos.broadcast_mul(&inv)?;
        let dtype = crate::nn::compute_dtype(embeds.dtype());
        let keep = attention_mask.to_dtype(DType::F32)?;
        // 0 where the key is attended, f32::MIN where it is a pad key.
        let mask = ((1.0 - keep)? * f32::MIN as f64)?
            .reshape((b, 1, 1, s))?
            .broadcast_as((b, 1, s, s))?
            .contiguous()?
            .to_dtype(dtype)?;
        Ok(LayerContext {
            cos: angles.cos()?.to_dtype(dtype)?,
            sin: angles.sin()?.to_dtype(dtype)?,
            mask,
            heads: self.cfg.num_attention_heads,
            kv_heads: self.cfg.kv_heads(),
            head_dim: hd,
        })
    }
}
