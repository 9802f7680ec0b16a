//! OpenVLA-OFT's sizes: the HF `config.json` of a released checkpoint ([`OpenVlaConfig`], the
//! fields of `prismatic/extern/hf/configuration_prismatic.py`), the timm ViTs its
//! `timm_model_ids` name ([`VitConfig`]), the Llama-2 decoder ([`LlamaConfig`]) and OFT's
//! action constants ([`OftActionConfig`], `prismatic/vla/constants.py`).

use serde::{Deserialize, Serialize};

use crate::error::bail_config;
use crate::Result;

/// One timm ViT as Prismatic builds it (`timm.create_model(id, img_size=…)`), with the block
/// whose output is taken (`get_intermediate_layers(n={depth - 2})`: the second-to-last block,
/// not normed, prefix tokens dropped).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VitConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden: usize,
    pub patch_size: usize,
    pub img_size: usize,
    /// timm `class_token` (DINOv2: yes; SigLIP: no).
    pub class_token: bool,
    /// timm `reg_tokens` (DINOv2 reg4: 4).
    pub reg_tokens: usize,
    /// timm `init_values` is set, i.e. blocks have LayerScale (`ls1` / `ls2`, stored as
    /// `scale_factor` by Prismatic's `ls_apply_patch`).
    pub layer_scale: bool,
    /// SigLIP's `global_pool='map'` head (`attn_pool.*`): in the checkpoint, never used.
    pub attn_pool: bool,
    pub layer_norm_eps: f64,
}

impl VitConfig {
    /// The sizes behind a timm model id Prismatic uses, at `img_size`.
    pub fn from_timm_id(id: &str, img_size: usize) -> Result<Self> {
        Ok(match id {
            // timm `vit_large_patch14_reg4_dinov2`: ViT-L/14, 4 registers, LayerScale.
            "vit_large_patch14_reg4_dinov2.lvd142m" | "vit_large_patch14_reg4_dinov2" => Self {
                embed_dim: 1024,
                depth: 24,
                num_heads: 16,
                mlp_hidden: 4096,
                patch_size: 14,
                img_size,
                class_token: true,
                reg_tokens: 4,
                layer_scale: true,
                attn_pool: false,
                layer_norm_eps: 1e-6,
            },
            // timm `vit_so400m_patch14_siglip_224`: mlp_ratio 3.7362 → int(1152 · 3.7362) = 4304.
            "vit_so400m_patch14_siglip_224" => Self {
                embed_dim: 1152,
                depth: 27,
                num_heads: 16,
                mlp_hidden: 4304,
                patch_size: 14,
                img_size,
                class_token: false,
                reg_tokens: 0,
                layer_scale: false,
                attn_pool: true,
                layer_norm_eps: 1e-6,
            },
            other => bail_config!(
                "timm model id {other:?} is not supported (known: \
                 vit_large_patch14_reg4_dinov2.lvd142m, vit_so400m_patch14_siglip_224)"
            ),
        })
    }

    /// Patches per image (256 at 224 px).
    pub fn num_patches(&self) -> usize {
        (self.img_size / self.patch_size).pow(2)
    }

    /// Index of the block whose output Prismatic takes (`depth - 2`).
    pub fn output_block(&self) -> usize {
        self.depth - 2
    }

    fn validate(&self, name: &str) -> Result<()> {
        if self.depth < 2 {
            bail_config!(
                "{name}: depth {} < 2 (features come from block depth-2)",
                self.depth
            );
        }
        if self.num_heads == 0 || !self.embed_dim.is_multiple_of(self.num_heads) {
            bail_config!(
                "{name}: embed_dim {} is not a multiple of num_heads {}",
                self.embed_dim,
                self.num_heads
            );
        }
        if self.patch_size == 0 || !self.img_size.is_multiple_of(self.patch_size) {
            bail_config!(
                "{name}: img_size {} is not a multiple of patch_size {}",
                self.img_size,
                self.patch_size
            );
        }
        Ok(())
    }
}

fn default_hidden_act() -> String {
    "silu".into()
}
fn default_rms_norm_eps() -> f64 {
    1e-6
}
fn default_rope_theta() -> f64 {
    10_000.0
}
fn default_max_positions() -> usize {
    2048
}

/// transformers `LlamaConfig` (4.40.1) fields OFT reads; absent fields take `LlamaConfig`'s
/// defaults, as `OpenVLAConfig(text_config=…)` does (a released `config.json` may list only
/// the fields that differ).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LlamaConfig {
    #[serde(default = "LlamaConfig::default_hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "LlamaConfig::default_intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "LlamaConfig::default_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "LlamaConfig::default_heads")]
    pub num_attention_heads: usize,
    /// `None` means `num_attention_heads` (transformers' rule).
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default = "LlamaConfig::default_vocab")]
    pub vocab_size: usize,
    #[serde(default = "default_rms_norm_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    #[serde(default = "default_hidden_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default = "default_max_positions")]
    pub max_position_embeddings: usize,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(default)]
    pub pad_token_id: Option<usize>,
}

impl LlamaConfig {
    fn default_hidden_size() -> usize {
        4096
    }
    fn default_intermediate_size() -> usize {
        11_008
    }
    fn default_layers() -> usize {
        32
    }
    fn default_heads() -> usize {
        32
    }
    fn default_vocab() -> usize {
        32_000
    }

    /// Llama-2 7B as OpenVLA-7B holds it: vocabulary 32,000 + `pad_to_multiple_of` 64, pad 32000.
    pub fn llama2_7b_openvla() -> Self {
        Self {
            hidden_size: 4096,
            intermediate_size: 11_008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: Some(32),
            vocab_size: 32_064,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
            rope_scaling: None,
            hidden_act: "silu".into(),
            attention_bias: false,
            max_position_embeddings: 2048,
            tie_word_embeddings: false,
            pad_token_id: Some(32_000),
        }
    }

    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    fn validate(&self) -> Result<()> {
        let (h, kv) = (self.num_attention_heads, self.kv_heads());
        if h == 0 || !self.hidden_size.is_multiple_of(h) {
            bail_config!(
                "text_config.hidden_size {} is not a multiple of num_attention_heads {h}",
                self.hidden_size
            );
        }
        if kv == 0 || h % kv != 0 {
            bail_config!(
                "text_config.num_attention_heads {h} is not a multiple of num_key_value_heads {kv}"
            );
        }
        if !self.head_dim().is_multiple_of(2) {
            bail_config!(
                "text_config head_dim {} must be even (RoPE)",
                self.head_dim()
            );
        }
        if self.hidden_act != "silu" {
            bail_config!(
                "text_config.hidden_act {:?} is not supported (silu only)",
                self.hidden_act
            );
        }
        if self.rope_scaling.as_ref().is_some_and(|v| !v.is_null()) {
            bail_config!("text_config.rope_scaling is not supported (Llama-2 has none)");
        }
        if self.attention_bias {
            bail_config!("text_config.attention_bias = true is not supported (Llama-2 has none)");
        }
        Ok(())
    }
}

/// OFT's action constants (`prismatic/vla/constants.py`, picked there by the platform found in
/// the command line; here they are explicit). [`Self::libero`] is the LIBERO setting of the
/// released checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OftActionConfig {
    /// `NUM_ACTIONS_CHUNK`.
    pub num_actions_chunk: usize,
    /// `ACTION_DIM`.
    pub action_dim: usize,
    /// `PROPRIO_DIM`.
    pub proprio_dim: usize,
    /// `num_images_in_input` (third-person + wrist: 2).
    pub num_images_in_input: usize,
    /// `use_proprio`: one projected proprio token after the image patches.
    pub use_proprio: bool,
    /// `L1RegressionActionHead`'s MLPResNet blocks (2).
    pub num_head_blocks: usize,
}

impl OftActionConfig {
    /// LIBERO: chunk 8 × 7-D actions, 8-D proprio, 2 images, proprio token.
    pub fn libero() -> Self {
        Self {
            num_actions_chunk: 8,
            action_dim: 7,
            proprio_dim: 8,
            num_images_in_input: 2,
            use_proprio: true,
            num_head_blocks: 2,
        }
    }

    /// Action tokens decoded in parallel (`ACTION_DIM · NUM_ACTIONS_CHUNK`).
    pub fn num_action_tokens(&self) -> usize {
        self.num_actions_chunk * self.action_dim
    }
}

impl Default for OftActionConfig {
    fn default() -> Self {
        Self::libero()
    }
}

/// Token ids of OFT's layout (Llama-2 tokenizer; `prismatic/vla/constants.py`,
/// `modeling_prismatic.py`).
pub mod tokens {
    pub const BOS: u32 = 1;
    pub const STOP: u32 = 2;
    /// The empty token `predict_action` appends after the prompt's `Out:` when absent.
    pub const EMPTY: u32 = 29_871;
    /// Placeholder id of the action slots at inference (their embeddings are zeroed anyway).
    pub const ACTION_PLACEHOLDER: u32 = 1;
    /// `ACTION_TOKEN_BEGIN_IDX`: labels above it are action tokens.
    pub const ACTION_TOKEN_BEGIN_IDX: i64 = 31_743;
    pub const IGNORE_INDEX: i64 = -100;
    /// The label `predict_action` gives its placeholders (`ACTION_TOKEN_BEGIN_IDX + 1`).
    pub const ACTION_LABEL: i64 = 31_744;
}

/// The whole OFT policy: Prismatic's two ViTs, the projector, the Llama and the action part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OftConfig {
    /// `vision_backbone.featurizer` (DINOv2).
    pub featurizer: VitConfig,
    /// `vision_backbone.fused_featurizer` (SigLIP).
    pub fused_featurizer: VitConfig,
    pub text_config: LlamaConfig,
    pub action: OftActionConfig,
}

impl OftConfig {
    /// The released OpenVLA-OFT LIBERO model: dinosiglip-vit-so-224px + Llama-2 7B.
    pub fn openvla_7b_libero() -> Self {
        Self {
            featurizer: VitConfig::from_timm_id("vit_large_patch14_reg4_dinov2.lvd142m", 224)
                .unwrap(),
            fused_featurizer: VitConfig::from_timm_id("vit_so400m_patch14_siglip_224", 224)
                .unwrap(),
            text_config: LlamaConfig::llama2_7b_openvla(),
            action: OftActionConfig::libero(),
        }
    }

    /// A mid-size OFT for CPU benchmarks (the π0 mid row's scale): DINOv2 and SigLIP 384 wide,
    /// 6 blocks, 6 heads at 224 px (256 patches per image, 2 images), Llama 512 × 6 with 8
    /// heads, the real vocabulary, LIBERO's action part. SigLIP's MLP keeps its ratio 3.7362:
    /// int(384 · 3.7362) = 1434.
    pub fn mid() -> Self {
        Self::reduced(224, [384, 6, 6, 1536], [384, 6, 6, 1434], [512, 1376, 6, 8])
    }

    /// A size for learning runs in LIBERO on a CPU, π0 `tiny`'s counterpart: 112 px images (8 × 8
    /// patches each), DINOv2 and SigLIP 64 × 3 (blocks 0–1 run), Llama 128 × 4.
    pub fn small() -> Self {
        Self::reduced(112, [64, 3, 2, 256], [64, 3, 2, 256], [128, 344, 4, 4])
    }

    /// The sizes of the `oft_tiny` golden fixture (42 px, DINOv2 32 × 3, SigLIP 48 × 3, Llama
    /// 64 × 2), for tests and demos.
    pub fn tiny() -> Self {
        Self::reduced(42, [32, 3, 2, 128], [48, 3, 4, 179], [64, 172, 2, 4])
    }

    /// The released model's kinds of layers at other sizes, as the fixture generator builds
    /// them: ViTs `[embed_dim, depth, num_heads, mlp_hidden]` at `img_size`, Llama `[hidden,
    /// intermediate, layers, heads]` (one kv head per head), the real vocabulary.
    fn reduced(img_size: usize, dino: [usize; 4], siglip: [usize; 4], llm: [usize; 4]) -> Self {
        let vit = |id: &str, [embed_dim, depth, num_heads, mlp_hidden]: [usize; 4]| VitConfig {
            embed_dim,
            depth,
            num_heads,
            mlp_hidden,
            ..VitConfig::from_timm_id(id, img_size).unwrap()
        };
        let [hidden_size, intermediate_size, num_hidden_layers, heads] = llm;
        Self {
            featurizer: vit("vit_large_patch14_reg4_dinov2.lvd142m", dino),
            fused_featurizer: vit("vit_so400m_patch14_siglip_224", siglip),
            text_config: LlamaConfig {
                hidden_size,
                intermediate_size,
                num_hidden_layers,
                num_attention_heads: heads,
                num_key_value_heads: Some(heads),
                ..LlamaConfig::llama2_7b_openvla()
            },
            action: OftActionConfig::libero(),
        }
    }

    /// The Llama's pad token (32000 for OpenVLA when the config names none).
    pub fn pad_token_id(&self) -> u32 {
        self.text_config.pad_token_id.unwrap_or(32_000) as u32
    }

    /// The fused patch width (`vision_backbone.embed_dim`: 1024 + 1152 = 2176).
    pub fn vision_dim(&self) -> usize {
        self.featurizer.embed_dim + self.fused_featurizer.embed_dim
    }

    /// Patches per image (both backbones see the same grid).
    pub fn patches_per_image(&self) -> usize {
        self.featurizer.num_patches()
    }

    /// finetune.py's `NUM_PATCHES`: image patches of every image plus the proprio token.
    pub fn num_patches(&self) -> usize {
        self.patches_per_image() * self.action.num_images_in_input
            + usize::from(self.action.use_proprio)
    }

    pub fn validate(&self) -> Result<()> {
        self.featurizer.validate("featurizer")?;
        self.fused_featurizer.validate("fused_featurizer")?;
        if self.featurizer.num_patches() != self.fused_featurizer.num_patches() {
            bail_config!(
                "featurizer and fused_featurizer see different grids ({} vs {} patches)",
                self.featurizer.num_patches(),
                self.fused_featurizer.num_patches()
            );
        }
        self.text_config.validate()?;
        let a = &self.action;
        if a.num_actions_chunk == 0 || a.action_dim == 0 || a.num_images_in_input == 0 {
            bail_config!(
                "action: num_actions_chunk, action_dim and num_images_in_input must be > 0"
            );
        }
        if a.use_proprio && a.proprio_dim == 0 {
            bail_config!("action: use_proprio needs proprio_dim > 0");
        }
        Ok(())
    }
}
