//! VGGT aggregator (facebookresearch/vggt `vggt/models/aggregator.py`), inference only.
//!
//! Images `[B, S, 3, H, W]` in [0, 1] are normalised with the ResNet mean/std, embedded by a
//! DINOv2-with-registers ViT (`vggt/layers/vision_transformer.py`, `x_norm_patchtokens`), given a
//! camera token and register tokens per view (index 0 for the first view of each sequence, 1 for
//! the rest), and passed through `depth` pairs of blocks that alternate frame attention (tokens of
//! one view) and global attention (tokens of all views of a sequence). Attention uses per-head q/k
//! LayerNorm and 2D RoPE (`vggt/layers/rope.py`). Layer `i` outputs `frame_i ‖ global_i` along
//! channels, `[B, S, P, 2C]` with `P = 1 + R + h·w`.
//!
//! StrataVLA keeps only the last layer (paper Eq. 1), so by default no intermediate output is held;
//! [`Aggregator::forward_layers`] keeps any chosen layers.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{record_params, Checkpoint, ParamSpec};
use crate::error::{bail_config, bail_input};
use crate::nn::{patch_embed, sdpa, LayerNorm, Linear};
use crate::{Error, Result};

/// ImageNet statistics the official aggregator normalises with (`_RESNET_MEAN` / `_RESNET_STD`).
pub const RESNET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const RESNET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Heads of the full VGGT model that may sit beside `aggregator.*` in a checkpoint; StrataVLA uses
/// none of them, so loading skips them.
pub const VGGT_HEAD_PREFIXES: [&str; 4] =
    ["camera_head.", "depth_head.", "point_head.", "track_head."];

/// File name of a strata [`AggregatorConfig`] beside VGGT weights.
pub const AGGREGATOR_CONFIG_FILE: &str = "aggregator_config.json";

/// LayerNorm eps of the trunk blocks (`Block` default `nn.LayerNorm`).
const TRUNK_LN_EPS: f64 = 1e-5;

/// `Aggregator.__init__` arguments, with the official names and VGGT-1B defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AggregatorConfig {
    pub img_size: usize,
    pub patch_size: usize,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub num_register_tokens: usize,
    pub qkv_bias: bool,
    pub proj_bias: bool,
    pub ffn_bias: bool,
    /// DINOv2 variant used as patch embed (`dinov2_vitl14_reg`, `dinov2_vitb14_reg`,
    /// `dinov2_vits14_reg`).
    pub patch_embed: String,
    pub aa_order: Vec<String>,
    pub aa_block_size: usize,
    pub qk_norm: bool,
    pub rope_freq: f64,
    /// LayerScale init (training only; kept so official configs parse).
    pub init_values: f64,
    /// Not an official field: explicit DINO sizes overriding those implied by `patch_embed`
    /// (the golden fixtures use reduced ones).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dino: Option<DinoConfig>,
}

impl Default for AggregatorConfig {
    fn default() -> Self {
        Self {
            img_size: 518,
            patch_size: 14,
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            mlp_ratio: 4.0,
            num_register_tokens: 4,
            qkv_bias: true,
            proj_bias: true,
            ffn_bias: true,
            patch_embed: "dinov2_vitl14_reg".into(),
            aa_order: vec!["frame".into(), "global".into()],
            aa_block_size: 1,
            qk_norm: true,
            rope_freq: 100.0,
            init_values: 0.01,
            dino: None,
        }
    }
}

/// Sizes of the DINOv2 patch-embed ViT (`DinoVisionTransformer`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DinoConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub qkv_bias: bool,
    pub proj_bias: bool,
    pub ffn_bias: bool,
    /// DINOv2 builds its norms with `partial(nn.LayerNorm, eps=1e-6)`.
    pub layer_norm_eps: f64,
}

impl Default for DinoConfig {
    fn default() -> Self {
        Self::vit(1024, 24, 16)
    }
}

impl DinoConfig {
    fn vit(embed_dim: usize, depth: usize, num_heads: usize) -> Self {
        Self {
            embed_dim,
            depth,
            num_heads,
            mlp_ratio: 4.0,
            qkv_bias: true,
            proj_bias: true,
            ffn_bias: true,
            layer_norm_eps: 1e-6,
        }
    }
}

impl AggregatorConfig {
    /// A VGGT-1B-shaped config at reduced sizes (tests, benchmarks, demo checkpoints): DINO
    /// shares the trunk's width and head count and has its own depth.
    pub fn reduced(
        img_size: usize,
        embed_dim: usize,
        num_heads: usize,
        dino_depth: usize,
        depth: usize,
    ) -> Self {
        Self {
            img_size,
            embed_dim,
            depth,
            num_heads,
            dino: Some(DinoConfig {
                embed_dim,
                depth: dino_depth,
                num_heads,
                ..DinoConfig::default()
            }),
            ..Self::default()
        }
    }

    /// The benchmarks' mid aggregator (issue 16's VGGT row): 518 px, embed 384, 6 heads, DINO 4
    /// and trunk 4 layers.
    pub fn mid() -> Self {
        Self::reduced(518, 384, 6, 4, 4)
    }

    /// The demo checkpoints' tiny aggregator: 112 px, embed 64, 4 heads, DINO 2 and trunk 2.
    pub fn tiny() -> Self {
        Self::reduced(112, 64, 4, 2, 2)
    }

    /// The DINO sizes in effect: the explicit override, else those of the named variant.
    pub fn dino_config(&self) -> Result<DinoConfig> {
        if let Some(d) = &self.dino {
            return Ok(d.clone());
        }
        Ok(match self.patch_embed.as_str() {
            "dinov2_vitl14_reg" => DinoConfig::vit(1024, 24, 16),
            "dinov2_vitb14_reg" => DinoConfig::vit(768, 12, 12),
            "dinov2_vits14_reg" => DinoConfig::vit(384, 12, 6),
            other => bail_config!(
                "patch_embed {other:?} is not supported (supported: dinov2_vitl14_reg, dinov2_vitb14_reg, dinov2_vits14_reg; dinov2_vitg2_reg needs SwiGLU and conv-only embeds have no DINO)"
            ),
        })
    }

    /// Patch grid side (`img_size / patch_size`).
    pub fn grid(&self) -> usize {
        self.img_size / self.patch_size
    }

    /// Index of the first patch token per view: camera + registers.
    pub fn patch_start_idx(&self) -> usize {
        1 + self.num_register_tokens
    }

    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads.max(1)
    }

    /// Checks the combinations the official code asserts or silently requires.
    pub fn validate(&self) -> Result<()> {
        let dino = self.dino_config()?;
        if self.patch_size == 0 || !self.img_size.is_multiple_of(self.patch_size) {
            bail_config!(
                "img_size {} is not a multiple of patch_size {}",
                self.img_size,
                self.patch_size
            );
        }
        if self.num_heads == 0 || !self.embed_dim.is_multiple_of(self.num_heads) {
            bail_config!(
                "embed_dim {} is not divisible by num_heads {}",
                self.embed_dim,
                self.num_heads
            );
        }
        if self.rope_freq > 0.0 && !self.head_dim().is_multiple_of(4) {
            bail_config!(
                "2D RoPE needs head_dim divisible by 4 (two halves of even size), got {}",
                self.head_dim()
            );
        }
        if self.depth == 0
            || self.aa_block_size == 0
            || !self.depth.is_multiple_of(self.aa_block_size)
        {
            bail_config!(
                "depth {} must be a positive multiple of aa_block_size {}",
                self.depth,
                self.aa_block_size
            );
        }
        let mut order = self.aa_order.clone();
        order.sort();
        if order != ["frame", "global"] {
            bail_config!(
                "aa_order must hold \"frame\" and \"global\" once each, got {:?}",
                self.aa_order
            );
        }
        if dino.embed_dim != self.embed_dim {
            bail_config!(
                "DINO embed_dim {} differs from the trunk embed_dim {}",
                dino.embed_dim,
                self.embed_dim
            );
        }
        if dino.num_heads == 0 || dino.embed_dim % dino.num_heads != 0 {
            bail_config!(
                "DINO embed_dim {} is not divisible by its num_heads {}",
                dino.embed_dim,
                dino.num_heads
            );
        }
        Ok(())
    }
}

/// `VGGT.__init__` arguments (`vggt/models/vggt.py`), as `PyTorchModelHubMixin` writes them to
/// the `config.json` beside `model.safetensors`. Only the aggregator part matters here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VggtConfig {
    pub img_size: usize,
    pub patch_size: usize,
    pub embed_dim: usize,
    pub enable_camera: bool,
    pub enable_point: bool,
    pub enable_depth: bool,
    pub enable_track: bool,
}

impl Default for VggtConfig {
    fn default() -> Self {
        Self {
            img_size: 518,
            patch_size: 14,
            embed_dim: 1024,
            enable_camera: true,
            enable_point: true,
            enable_depth: true,
            enable_track: true,
        }
    }
}

impl VggtConfig {
    /// Reads a VGGT `config.json`; unknown fields are an error that names them.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))
    }

    /// The aggregator VGGT builds: `Aggregator(img_size, patch_size, embed_dim)` with the
    /// remaining defaults.
    pub fn aggregator(&self) -> AggregatorConfig {
        AggregatorConfig {
            img_size: self.img_size,
            patch_size: self.patch_size,
            embed_dim: self.embed_dim,
            ..AggregatorConfig::default()
        }
    }
}

fn mlp_hidden(dim: usize, ratio: f64) -> usize {
    (dim as f64 * ratio) as usize
}

/// `vggt/layers/mlp.py` `Mlp`: fc1 → exact GELU → fc2.
#[derive(Debug, Clone)]
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(dim: usize, hidden: usize, bias: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            fc1: Linear::load(dim, hidden, bias, vb.pp("fc1"))?,
            fc2: Linear::load(hidden, dim, bias, vb.pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.fc2
            .forward(&crate::nn::gelu_erf(&self.fc1.forward(x)?)?)
    }
}

/// Cos/sin tables of VGGT's `RotaryPositionEmbedding2D` for one token sequence: the head dim is
/// split in halves, the first rotated by the row (y) position and the second by the column (x)
/// position, each with rotate-half RoPE of base `rope_freq`.
#[derive(Debug, Clone)]
struct Rope2d {
    cos_y: Tensor,
    sin_y: Tensor,
    cos_x: Tensor,
    sin_x: Tensor,
}

impl Rope2d {
    /// `positions`: (y, x) per token; `half_dim`: the size of each half of the head dim.
    fn new(
        positions: &[(u32, u32)],
        half_dim: usize,
        base: f64,
        dev: &Device,
    ) -> candle_core::Result<Self> {
        // inv_freq = 1 / base^(arange(0, d, 2) / d), computed in f32 as the official code does.
        let inv_freq: Vec<f32> = (0..half_dim / 2)
            .map(|j| 1.0 / (base as f32).powf((2 * j) as f32 / half_dim as f32))
            .collect();
        let table = |axis: usize| -> candle_core::Result<(Tensor, Tensor)> {
            let n = positions.len();
            let mut cos = Vec::with_capacity(n * inv_freq.len());
            let mut sin = Vec::with_capacity(n * inv_freq.len());
            for p in positions {
                let pos = if axis == 0 { p.0 } else { p.1 } as f32;
                for f in &inv_freq {
                    let angle = (pos * f) as f64;
                    cos.push(angle.cos() as f32);
                    sin.push(angle.sin() as f32);
                }
            }
            Ok((
                Tensor::from_vec(cos, (n, inv_freq.len()), dev)?,
                Tensor::from_vec(sin, (n, inv_freq.len()), dev)?,
            ))
        };
        let (cos_y, sin_y) = table(0)?;
        let (cos_x, sin_x) = table(1)?;
        Ok(Self {
            cos_y,
            sin_y,
            cos_x,
            sin_x,
        })
    }

    fn to_dtype(&self, dtype: DType) -> candle_core::Result<Self> {
        Ok(Self {
            cos_y: self.cos_y.to_dtype(dtype)?,
            sin_y: self.sin_y.to_dtype(dtype)?,
            cos_x: self.cos_x.to_dtype(dtype)?,
            sin_x: self.sin_x.to_dtype(dtype)?,
        })
    }

    /// `t`: [B, H, N, head_dim]. Half-precision `t` is rotated in f32 (the tables are f32 then)
    /// and cast back: in the official bf16 (autocast) run, q/k reach the RoPE in f32 straight from
    /// the f32 q/k LayerNorm.
    fn apply(&self, t: &Tensor) -> candle_core::Result<Tensor> {
        let up = crate::nn::compute_dtype(t.dtype());
        if up != t.dtype() {
            return self.apply(&t.to_dtype(up)?)?.to_dtype(t.dtype());
        }
        let half = t.dim(D::Minus1)? / 2;
        let y = t.narrow(D::Minus1, 0, half)?.contiguous()?;
        let x = t.narrow(D::Minus1, half, half)?.contiguous()?;
        let y = candle_nn::rotary_emb::rope(&y, &self.cos_y, &self.sin_y)?;
        let x = candle_nn::rotary_emb::rope(&x, &self.cos_x, &self.sin_x)?;
        Tensor::cat(&[y, x], D::Minus1)
    }
}

/// `vggt/layers/attention.py` `Attention`: fused qkv, optional per-head q/k LayerNorm, optional
/// 2D RoPE, SDPA with scale `head_dim^-0.5`, output projection.
#[derive(Debug, Clone)]
struct Attention {
    qkv: Linear,
    q_norm: Option<LayerNorm>,
    k_norm: Option<LayerNorm>,
    proj: Linear,
    num_heads: usize,
}

impl Attention {
    fn load(
        dim: usize,
        num_heads: usize,
        qkv_bias: bool,
        proj_bias: bool,
        qk_norm: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let head_dim = dim / num_heads;
        let (q_norm, k_norm) = if qk_norm {
            (
                Some(LayerNorm::load(head_dim, TRUNK_LN_EPS, vb.pp("q_norm"))?),
                Some(LayerNorm::load(head_dim, TRUNK_LN_EPS, vb.pp("k_norm"))?),
            )
        } else {
            (None, None)
        };
        Ok(Self {
            qkv: Linear::load(dim, 3 * dim, qkv_bias, vb.pp("qkv"))?,
            q_norm,
            k_norm,
            proj: Linear::load(dim, dim, proj_bias, vb.pp("proj"))?,
            num_heads,
        })
    }

    fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> candle_core::Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.num_heads;
        // [B, N, 3, H, hd] -> [3, B, H, N, hd]
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.num_heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let mut q = qkv.get(0)?.contiguous()?;
        let mut k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        if let Some(rope) = rope {
            q = rope.apply(&q)?;
            k = rope.apply(&k)?;
        }
        let out = sdpa(&q, &k, &v, (hd as f64).powf(-0.5))?;
        let out = out.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward(&out)
    }
}

/// `vggt/layers/block.py` `Block`: pre-norm attention and MLP residuals with LayerScale.
#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Tensor,
}

struct BlockDims {
    dim: usize,
    num_heads: usize,
    mlp_ratio: f64,
    qkv_bias: bool,
    proj_bias: bool,
    ffn_bias: bool,
    qk_norm: bool,
    eps: f64,
}

impl Block {
    fn load(d: &BlockDims, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            norm1: LayerNorm::load(d.dim, d.eps, vb.pp("norm1"))?,
            attn: Attention::load(
                d.dim,
                d.num_heads,
                d.qkv_bias,
                d.proj_bias,
                d.qk_norm,
                vb.pp("attn"),
            )?,
            ls1: vb.get(d.dim, "ls1.gamma")?,
            norm2: LayerNorm::load(d.dim, d.eps, vb.pp("norm2"))?,
            mlp: Mlp::load(
                d.dim,
                mlp_hidden(d.dim, d.mlp_ratio),
                d.ffn_bias,
                vb.pp("mlp"),
            )?,
            ls2: vb.get(d.dim, "ls2.gamma")?,
        })
    }

    fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> candle_core::Result<Tensor> {
        let a = self.attn.forward(&self.norm1.forward(x)?, rope)?;
        let x = (x + a.broadcast_mul(&self.ls1)?)?;
        let m = self.mlp.forward(&self.norm2.forward(&x)?)?;
        x + m.broadcast_mul(&self.ls2)?
    }
}

/// The normalised DINO tokens (`forward_features`): cls `[N, C]`, registers `[N, R, C]`,
/// patches `[N, h·w, C]` (row-major), for `N = B·S` images.
#[derive(Debug, Clone)]
pub struct DinoFeatures {
    pub cls: Tensor,
    pub registers: Tensor,
    pub patches: Tensor,
}

/// `vggt/layers/vision_transformer.py` `DinoVisionTransformer` with registers, as VGGT builds it.
#[derive(Debug, Clone)]
pub struct DinoVisionTransformer {
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls_token: Tensor,
    pos_embed: Tensor,
    register_tokens: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    patch_size: usize,
}

impl DinoVisionTransformer {
    fn load(
        d: &DinoConfig,
        img_size: usize,
        patch_size: usize,
        num_register_tokens: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let c = d.embed_dim;
        let grid = img_size / patch_size;
        let dims = BlockDims {
            dim: c,
            num_heads: d.num_heads,
            mlp_ratio: d.mlp_ratio,
            qkv_bias: d.qkv_bias,
            proj_bias: d.proj_bias,
            ffn_bias: d.ffn_bias,
            qk_norm: false,
            eps: d.layer_norm_eps,
        };
        let blocks = (0..d.depth)
            .map(|i| Block::load(&dims, vb.pp(format!("blocks.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        // `mask_token` is a parameter of the official module (unused without masks): request it
        // so checkpoints that hold it validate and the parameter set matches the state_dict.
        vb.get((1, c), "mask_token")?;
        Ok(Self {
            patch_weight: vb.get((c, 3, patch_size, patch_size), "patch_embed.proj.weight")?,
            patch_bias: vb.get(c, "patch_embed.proj.bias")?,
            cls_token: vb.get((1, 1, c), "cls_token")?,
            pos_embed: vb.get((1, 1 + grid * grid, c), "pos_embed")?,
            register_tokens: vb.get((1, num_register_tokens, c), "register_tokens")?,
            blocks,
            norm: LayerNorm::load(c, d.layer_norm_eps, vb.pp("norm"))?,
            patch_size,
        })
    }

    /// `x`: normalised images `[N, 3, H, W]` with `H = W = img_size`.
    pub fn forward_features(&self, x: &Tensor) -> candle_core::Result<DinoFeatures> {
        let (n, _, h, w) = x.dims4()?;
        let p = self.patch_size;
        let (gh, gw) = (h / p, w / p);
        let c = self.patch_weight.dim(0)?;
        let tokens = patch_embed(x, &self.patch_weight, &self.patch_bias)?;
        let cls = self.cls_token.expand((n, 1, c))?;
        let x = Tensor::cat(&[cls, tokens], 1)?.broadcast_add(&self.pos_embed)?;
        let r = self.register_tokens.dim(1)?;
        let regs = self.register_tokens.expand((n, r, c))?;
        let mut x = Tensor::cat(&[x.narrow(1, 0, 1)?, regs, x.narrow(1, 1, gh * gw)?], 1)?;
        for block in &self.blocks {
            x = block.forward(&x, None)?;
        }
        let x = self.norm.forward(&x)?;
        Ok(DinoFeatures {
            cls: x.narrow(1, 0, 1)?.squeeze(1)?,
            registers: x.narrow(1, 1, r)?,
            patches: x.narrow(1, 1 + r, gh * gw)?,
        })
    }
}

/// What one aggregator pass returns.
#[derive(Debug, Clone)]
pub struct AggregatorOutput {
    /// DINO patch-embed output for the `B·S` views.
    pub dino: DinoFeatures,
    /// Kept layers: index → `[B, S, P, 2C]` (frame ‖ global).
    pub layers: BTreeMap<usize, Tensor>,
    pub patch_start_idx: usize,
    /// Patch grid (rows, cols).
    pub grid: (usize, usize),
}

impl AggregatorOutput {
    /// The deepest kept layer (the last layer after [`Aggregator::forward`]).
    pub fn last(&self) -> &Tensor {
        self.layers
            .values()
            .next_back()
            .expect("an aggregator pass keeps at least one layer")
    }
}

/// The VGGT aggregator.
#[derive(Debug, Clone)]
pub struct Aggregator {
    cfg: AggregatorConfig,
    patch_embed: DinoVisionTransformer,
    camera_token: Tensor,
    register_token: Tensor,
    frame_blocks: Vec<Block>,
    global_blocks: Vec<Block>,
}

impl Aggregator {
    /// Builds the aggregator from `vb`, scoped so that names are those inside `aggregator.`.
    pub fn new(cfg: &AggregatorConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let dino = cfg.dino_config()?;
        Ok(Self::build(cfg, &dino, vb)?)
    }

    fn build(
        cfg: &AggregatorConfig,
        dino: &DinoConfig,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let c = cfg.embed_dim;
        let patch_embed = DinoVisionTransformer::load(
            dino,
            cfg.img_size,
            cfg.patch_size,
            cfg.num_register_tokens,
            vb.pp("patch_embed"),
        )?;
        let dims = BlockDims {
            dim: c,
            num_heads: cfg.num_heads,
            mlp_ratio: cfg.mlp_ratio,
            qkv_bias: cfg.qkv_bias,
            proj_bias: cfg.proj_bias,
            ffn_bias: cfg.ffn_bias,
            qk_norm: cfg.qk_norm,
            eps: TRUNK_LN_EPS,
        };
        let blocks = |name: &str| {
            (0..cfg.depth)
                .map(|i| Block::load(&dims, vb.pp(format!("{name}.{i}"))))
                .collect::<candle_core::Result<Vec<_>>>()
        };
        Ok(Self {
            camera_token: vb.get((1, 2, 1, c), "camera_token")?,
            register_token: vb.get((1, 2, cfg.num_register_tokens, c), "register_token")?,
            frame_blocks: blocks("frame_blocks")?,
            global_blocks: blocks("global_blocks")?,
            patch_embed,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &AggregatorConfig {
        &self.cfg
    }

    /// Every parameter (names inside `aggregator.`, shapes) the config expects, found by running
    /// the constructor against a recorder: no weight is allocated.
    pub fn param_spec(cfg: &AggregatorConfig) -> Result<ParamSpec> {
        cfg.validate()?;
        let dino = cfg.dino_config()?;
        record_params(|vb| Self::build(cfg, &dino, vb))
    }

    /// Loads the aggregator from a checkpoint holding either a full VGGT state dict
    /// (`aggregator.*`, heads ignored) or a bare aggregator state dict, after checking that it
    /// holds exactly the expected tensors. Weights are converted to `dtype` on `device`.
    pub fn from_checkpoint(
        cfg: &AggregatorConfig,
        ckpt: &Checkpoint,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let spec = Self::param_spec(cfg)?;
        let prefixed = ckpt.infos().keys().any(|k| k.starts_with("aggregator."));
        let prefix = if prefixed { "aggregator." } else { "" };
        ckpt.validate(&spec, prefix, &VGGT_HEAD_PREFIXES)?;
        let vb = ckpt.var_builder(dtype, device);
        let vb = if prefixed { vb.pp("aggregator") } else { vb };
        Self::new(cfg, vb)
    }

    /// Loads a VGGT checkpoint as published (`model.safetensors` or a shard index, with an
    /// optional VGGT `config.json` beside it; VGGT-1B defaults without one). A strata
    /// [`AggregatorConfig`] in `aggregator_config.json` takes precedence (reduced models).
    /// `path` is the folder or the weights file.
    pub fn from_pretrained(path: impl AsRef<Path>, dtype: DType, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        let ckpt = Checkpoint::open(path)?;
        let dir = if path.is_dir() {
            path
        } else {
            path.parent().unwrap_or(Path::new("."))
        };
        let ours = dir.join(AGGREGATOR_CONFIG_FILE);
        let config = dir.join("config.json");
        let cfg = if ours.is_file() {
            let text = std::fs::read_to_string(&ours).map_err(|source| Error::Io {
                path: ours.display().to_string(),
                source,
            })?;
            serde_json::from_str(&text)
                .map_err(|e| Error::Config(format!("{}: {e}", ours.display())))?
        } else if config.is_file() {
            VggtConfig::from_file(&config)?.aggregator()
        } else {
            AggregatorConfig::default()
        };
        Self::from_checkpoint(&cfg, &ckpt, dtype, device)
    }

    /// Checks `[B, S, 3, H, W]` images against what this model can take.
    fn check_images(&self, images: &Tensor) -> Result<(usize, usize, usize, usize)> {
        let dims = images.dims();
        let [b, s, c, h, w] = dims else {
            bail_input!("VGGT expects images [B, S, 3, H, W], got shape {dims:?}");
        };
        let (b, s, c, h, w) = (*b, *s, *c, *h, *w);
        if c != 3 {
            bail_input!("VGGT expects 3 (RGB) channels, got {c} (shape {dims:?})");
        }
        if b == 0 || s == 0 {
            bail_input!("VGGT needs at least one sequence and one view, got shape {dims:?}");
        }
        let p = self.cfg.patch_size;
        if h % p != 0 || w % p != 0 {
            bail_input!("image size {h}x{w} is not a multiple of the patch size {p}");
        }
        let g = self.cfg.grid();
        if h / p != g || w / p != g {
            bail_input!(
                "image size {h}x{w} gives a {}x{} patch grid, but the position embedding covers {g}x{g} ({img}x{img} px); resize views to {img}x{img} (position-embedding interpolation is not implemented)",
                h / p,
                w / p,
                img = self.cfg.img_size
            );
        }
        if !images.dtype().is_float() {
            bail_input!(
                "VGGT expects float images in [0, 1], got {:?}",
                images.dtype()
            );
        }
        Ok((b, s, h, w))
    }

    /// RoPE tables for frame attention (one view, `P` tokens) and global attention (`S·P` tokens:
    /// every view reuses the per-frame positions). Patch (r, c) sits at (r+1, c+1); the special
    /// tokens at (0, 0).
    fn rope_tables(
        &self,
        gh: usize,
        gw: usize,
        views: usize,
        dev: &Device,
        dtype: DType,
    ) -> candle_core::Result<Option<(Rope2d, Rope2d)>> {
        if self.cfg.rope_freq <= 0.0 {
            return Ok(None);
        }
        let mut pos = vec![(0u32, 0u32); self.cfg.patch_start_idx()];
        for r in 0..gh {
            for c in 0..gw {
                pos.push((r as u32 + 1, c as u32 + 1));
            }
        }
        let half = self.cfg.head_dim() / 2;
        let base = self.cfg.rope_freq;
        // f32 tables for half-precision models (see `Rope2d::apply`).
        let dtype = crate::nn::compute_dtype(dtype);
        let frame = Rope2d::new(&pos, half, base, dev)?.to_dtype(dtype)?;
        let all: Vec<_> = (0..views).flat_map(|_| pos.iter().copied()).collect();
        let global = Rope2d::new(&all, half, base, dev)?.to_dtype(dtype)?;
        Ok(Some((frame, global)))
    }

    /// Runs the aggregator on images `[B, S, 3, H, W]` in [0, 1] and keeps the last layer.
    pub fn forward(&self, images: &Tensor) -> Result<AggregatorOutput> {
        self.forward_layers(images, &[self.cfg.depth - 1])
    }

    /// Runs the aggregator and keeps the outputs of `layers` (0-based; at least one). `images`
    /// may be on any device (prepared on the host, typically); they are moved to the weights'.
    pub fn forward_layers(&self, images: &Tensor, layers: &[usize]) -> Result<AggregatorOutput> {
        let (b, s, h, w) = self.check_images(images)?;
        if layers.is_empty() {
            bail_input!("forward_layers needs at least one layer index");
        }
        if let Some(bad) = layers.iter().find(|&&l| l >= self.cfg.depth) {
            bail_input!("layer {bad} does not exist (depth {})", self.cfg.depth);
        }
        let dev = self.camera_token.device();
        let images = &images.to_device(dev)?;
        let dtype = self.camera_token.dtype();
        let c = self.cfg.embed_dim;
        let p = self.cfg.patch_size;
        let (gh, gw) = (h / p, w / p);

        let mean = Tensor::from_slice(&RESNET_MEAN, (1, 1, 3, 1, 1), dev)?;
        let std = Tensor::from_slice(&RESNET_STD, (1, 1, 3, 1, 1), dev)?;
        let x = images
            .to_dtype(DType::F32)?
            .broadcast_sub(&mean)?
            .broadcast_div(&std)?
            .to_dtype(dtype)?
            .reshape((b * s, 3, h, w))?;
        let dino = self.patch_embed.forward_features(&x)?;

        // Special tokens: index 0 for the first view of each sequence, index 1 for the others.
        let special = |t: &Tensor| -> candle_core::Result<Tensor> {
            let n = t.dim(2)?;
            let first = t.narrow(1, 0, 1)?.expand((b, 1, n, c))?;
            let parts = if s > 1 {
                vec![first, t.narrow(1, 1, 1)?.expand((b, s - 1, n, c))?]
            } else {
                vec![first]
            };
            Tensor::cat(&parts, 1)?.reshape((b * s, n, c))
        };
        let mut tokens = Tensor::cat(
            &[
                special(&self.camera_token)?,
                special(&self.register_token)?,
                dino.patches.clone(),
            ],
            1,
        )?;
        let psi = self.cfg.patch_start_idx();
        let np = psi + gh * gw;

        let rope = self.rope_tables(gh, gw, s, dev, dtype)?;

        // Official loop (`Aggregator.forward`): per group of `aa_block_size` layers, run the group's
        // blocks of each attention type in `aa_order`, then pair frame_i with global_i.
        let group = self.cfg.aa_block_size;
        let mut kept = BTreeMap::new();
        for g in 0..self.cfg.depth / group {
            let mut frame_out: Vec<Option<Tensor>> = vec![None; group];
            let mut global_out: Vec<Option<Tensor>> = vec![None; group];
            for kind in &self.cfg.aa_order {
                let is_frame = kind == "frame";
                let shape = if is_frame {
                    (b * s, np, c)
                } else {
                    (b, s * np, c)
                };
                tokens = tokens.reshape(shape)?;
                for i in 0..group {
                    let layer = g * group + i;
                    let (block, rope) = if is_frame {
                        (&self.frame_blocks[layer], rope.as_ref().map(|r| &r.0))
                    } else {
                        (&self.global_blocks[layer], rope.as_ref().map(|r| &r.1))
                    };
                    tokens = block.forward(&tokens, rope)?;
                    if layers.contains(&layer) {
                        let out = Some(tokens.reshape((b, s, np, c))?);
                        if is_frame {
                            frame_out[i] = out;
                        } else {
                            global_out[i] = out;
                        }
                    }
                }
            }
            for (i, (f, gl)) in frame_out.into_iter().zip(global_out).enumerate() {
                if let (Some(f), Some(gl)) = (f, gl) {
                    kept.insert(g * group + i, Tensor::cat(&[f, gl], D::Minus1)?);
                }
            }
        }
        Ok(AggregatorOutput {
            dino,
            layers: kept,
            patch_start_idx: psi,
            grid: (gh, gw),
        })
    }
}
