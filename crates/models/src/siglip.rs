//! SigLIP vision tower as PaliGemma uses it (transformers `models/siglip/modeling_siglip.py`,
//! `SiglipVisionTransformer` without the pooling head), inference only.
//!
//! Patch conv → + learned position embedding (no class token) → pre-LN encoder layers
//! (`x += attn(ln1(x))`, `x += mlp(ln2(x))`, tanh-GELU MLP) → post LayerNorm.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::nn::{patch_embed, sdpa, LayerNorm, Linear};

/// `SiglipVisionConfig` fields (transformers names); defaults are So400m/14 at 224 px, as in
/// PaliGemma-3B / π0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SiglipVisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_channels: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub layer_norm_eps: f64,
}

impl Default for SiglipVisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            num_channels: 3,
            image_size: 224,
            patch_size: 14,
            layer_norm_eps: 1e-6,
        }
    }
}

impl SiglipVisionConfig {
    /// Image tokens per camera (256 at 224 px).
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    num_heads: usize,
}

impl EncoderLayer {
    fn load(cfg: &SiglipVisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = cfg.hidden_size;
        let attn = vb.pp("self_attn");
        Ok(Self {
            layer_norm1: LayerNorm::load(d, cfg.layer_norm_eps, vb.pp("layer_norm1"))?,
            q_proj: Linear::load(d, d, true, attn.pp("q_proj"))?,
            k_proj: Linear::load(d, d, true, attn.pp("k_proj"))?,
            v_proj: Linear::load(d, d, true, attn.pp("v_proj"))?,
            out_proj: Linear::load(d, d, true, attn.pp("out_proj"))?,
            layer_norm2: LayerNorm::load(d, cfg.layer_norm_eps, vb.pp("layer_norm2"))?,
            fc1: Linear::load(d, cfg.intermediate_size, true, vb.pp("mlp.fc1"))?,
            fc2: Linear::load(cfg.intermediate_size, d, true, vb.pp("mlp.fc2"))?,
            num_heads: cfg.num_attention_heads,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let hd = d / self.num_heads;
        let h = self.layer_norm1.forward(x)?;
        let heads = |t: Tensor| -> candle_core::Result<Tensor> {
            t.reshape((b, n, self.num_heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = heads(self.q_proj.forward(&h)?)?;
        let k = heads(self.k_proj.forward(&h)?)?;
        let v = heads(self.v_proj.forward(&h)?)?;
        let a = sdpa(&q, &k, &v, (hd as f64).powf(-0.5))?
            .transpose(1, 2)?
            .reshape((b, n, d))?;
        let x = (x + self.out_proj.forward(&a)?)?;
        let m = self.fc2.forward(&crate::nn::gelu_tanh(
            &self.fc1.forward(&self.layer_norm2.forward(&x)?)?,
        )?)?;
        x + m
    }
}

/// `SiglipVisionTransformer` (`vision_tower.vision_model`).
#[derive(Debug, Clone)]
pub struct SiglipVision {
    patch_weight: Tensor,
    patch_bias: Tensor,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

impl SiglipVision {
    /// `vb` is scoped at `vision_model`.
    pub fn load(cfg: &SiglipVisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = cfg.hidden_size;
        let p = cfg.patch_size;
        let emb = vb.pp("embeddings");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| EncoderLayer::load(cfg, vb.pp(format!("encoder.layers.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            patch_weight: emb.get((d, cfg.num_channels, p, p), "patch_embedding.weight")?,
            patch_bias: emb.get(d, "patch_embedding.bias")?,
            position_embedding: emb.get((cfg.num_patches(), d), "position_embedding.weight")?,
            layers,
            post_layernorm: LayerNorm::load(d, cfg.layer_norm_eps, vb.pp("post_layernorm"))?,
        })
    }

    /// `pixels` [B, 3, H, W] in [-1, 1] → image features [B, num_patches, hidden].
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let x = patch_embed(pixels, &self.patch_weight, &self.patch_bias)?;
        let mut x = x.broadcast_add(&self.position_embedding)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        self.post_layernorm.forward(&x)
    }
}
