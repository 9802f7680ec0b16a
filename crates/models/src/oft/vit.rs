//! timm's `VisionTransformer` (0.9.10, `timm/models/vision_transformer.py`) as Prismatic's
//! fused backbone calls it: `get_intermediate_layers(x, n={depth - 2})` — patch conv, position
//! embedding, the blocks up to the second-to-last, prefix tokens dropped, no final norm.
//!
//! Block: `x += ls1(attn(norm1(x)))`, `x += ls2(mlp(norm2(x)))`, fused qkv with bias, exact-erf
//! GELU MLP; LayerScale only for DINOv2. The last block, the final `norm` and SigLIP's
//! `attn_pool` are in the checkpoint but cannot change OFT's outputs: they are checked by name
//! and shape ([`Vit::unused_params`]) and not loaded.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use super::config::VitConfig;
use crate::checkpoint::ParamSpec;
use crate::nn::{gelu_erf, patch_embed, sdpa, LayerNorm, Linear};

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Tensor>,
    num_heads: usize,
}

impl Block {
    fn load(cfg: &VitConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = cfg.embed_dim;
        let ls = |name: &str| -> candle_core::Result<Option<Tensor>> {
            cfg.layer_scale
                .then(|| vb.get(d, &format!("{name}.scale_factor")))
                .transpose()
        };
        Ok(Self {
            norm1: LayerNorm::load(d, cfg.layer_norm_eps, vb.pp("norm1"))?,
            qkv: Linear::load(d, 3 * d, true, vb.pp("attn.qkv"))?,
            proj: Linear::load(d, d, true, vb.pp("attn.proj"))?,
            ls1: ls("ls1")?,
            norm2: LayerNorm::load(d, cfg.layer_norm_eps, vb.pp("norm2"))?,
            fc1: Linear::load(d, cfg.mlp_hidden, true, vb.pp("mlp.fc1"))?,
            fc2: Linear::load(cfg.mlp_hidden, d, true, vb.pp("mlp.fc2"))?,
            ls2: ls("ls2")?,
            num_heads: cfg.num_heads,
        })
    }

    /// timm `Attention.forward`: qkv → `[3, B, H, N, hd]`, SDPA with scale `hd^-0.5`, proj.
    fn attention(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let hd = d / self.num_heads;
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.num_heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let part = |i: usize| qkv.get(i)?.contiguous();
        let out = sdpa(&part(0)?, &part(1)?, &part(2)?, (hd as f64).powf(-0.5))?;
        self.proj.forward(&out.transpose(1, 2)?.reshape((b, n, d))?)
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let scaled = |t: Tensor, ls: &Option<Tensor>| match ls {
            Some(g) => t.broadcast_mul(g),
            None => Ok(t),
        };
        let a = scaled(self.attention(&self.norm1.forward(x)?)?, &self.ls1)?;
        let x = (x + a)?;
        let m = self
            .fc2
            .forward(&gelu_erf(&self.fc1.forward(&self.norm2.forward(&x)?)?)?)?;
        x + scaled(m, &self.ls2)?
    }
}

/// One backbone of `vision_backbone` (`featurizer` or `fused_featurizer`), up to its output
/// block.
#[derive(Debug, Clone)]
pub struct Vit {
    patch_weight: Tensor,
    patch_bias: Tensor,
    /// `[1, num_patches, D]`, added to the patch tokens only (DINOv2 reg4 has
    /// `no_embed_class=True`; SigLIP has no prefix tokens).
    pos_embed: Tensor,
    /// `cls_token` `[1, 1, D]` and / or `reg_token` `[1, R, D]`, prepended after the position
    /// embedding. Kept as loaded (joined per forward): a join at load would be a copy that
    /// training's in-place updates of the variables never reach.
    prefix_tokens: Vec<Tensor>,
    blocks: Vec<Block>,
    num_prefix: usize,
}

impl Vit {
    /// `vb` is scoped at the backbone (`vision_backbone.featurizer`).
    pub fn load(cfg: &VitConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, p) = (cfg.embed_dim, cfg.patch_size);
        let mut prefix = Vec::new();
        if cfg.class_token {
            prefix.push(vb.get((1, 1, d), "cls_token")?);
        }
        if cfg.reg_tokens > 0 {
            prefix.push(vb.get((1, cfg.reg_tokens, d), "reg_token")?);
        }
        let blocks = (0..=cfg.output_block())
            .map(|i| Block::load(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            patch_weight: vb.get((d, 3, p, p), "patch_embed.proj.weight")?,
            patch_bias: vb.get(d, "patch_embed.proj.bias")?,
            pos_embed: vb.get((1, cfg.num_patches(), d), "pos_embed")?,
            prefix_tokens: prefix,
            blocks,
            num_prefix: usize::from(cfg.class_token) + cfg.reg_tokens,
        })
    }

    /// The checkpoint tensors that cannot change the output block's result: the blocks after
    /// it, the final `norm` and SigLIP's `attn_pool` (`prefix` ends with a dot; the pooling head
    /// is listed by hand, as strata has no module for it).
    pub fn unused_params(cfg: &VitConfig, prefix: &str) -> crate::Result<ParamSpec> {
        let (d, h) = (cfg.embed_dim, cfg.mlp_hidden);
        // The blocks after the output block and the final norm: the modules OFT does not run,
        // recorded as they would load.
        let mut spec = crate::checkpoint::record_params(|vb| {
            let vb = vb.pp(prefix.trim_end_matches('.'));
            for i in cfg.output_block() + 1..cfg.depth {
                Block::load(cfg, vb.pp(format!("blocks.{i}")))?;
            }
            LayerNorm::load(d, cfg.layer_norm_eps, vb.pp("norm"))
        })?;
        let mut put = |name: String, shape: Vec<usize>| {
            spec.insert(format!("{prefix}{name}"), shape);
        };
        if cfg.attn_pool {
            for (n, s) in [
                ("latent", vec![1, 1, d]),
                ("q.weight", vec![d, d]),
                ("q.bias", vec![d]),
                ("kv.weight", vec![2 * d, d]),
                ("kv.bias", vec![2 * d]),
                ("proj.weight", vec![d, d]),
                ("proj.bias", vec![d]),
                ("norm.weight", vec![d]),
                ("norm.bias", vec![d]),
                ("mlp.fc1.weight", vec![h, d]),
                ("mlp.fc1.bias", vec![h]),
                ("mlp.fc2.weight", vec![d, h]),
                ("mlp.fc2.bias", vec![d]),
            ] {
                put(format!("attn_pool.{n}"), s);
            }
        }
        Ok(spec)
    }

    /// `pixels` `[N, 3, H, W]` (normalised for this backbone) → the output block's patch
    /// tokens `[N, num_patches, D]`.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let x = patch_embed(pixels, &self.patch_weight, &self.patch_bias)?;
        let x = x.broadcast_add(&self.pos_embed)?;
        let n = x.dim(0)?;
        let mut x = if self.prefix_tokens.is_empty() {
            x
        } else {
            let mut parts = Vec::with_capacity(self.prefix_tokens.len() + 1);
            for t in &self.prefix_tokens {
                let (_, p, d) = t.dims3()?;
                parts.push(t.broadcast_as((n, p, d))?);
            }
            parts.push(x);
            Tensor::cat(&parts, 1)?
        };
        for block in &self.blocks {
            x = block.forward(&x)?;
        }
        let len = x.dim(1)? - self.num_prefix;
        x.narrow(1, self.num_prefix, len)
    }
}
