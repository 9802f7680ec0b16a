//! π0 (Physical Intelligence; lerobot `policies/pi0/modeling_pi0.py` `PI0Pytorch`, openpi
//! `models/pi0.py`), inference kernels.
//!
//! The prefix — SigLIP image tokens per camera (projected, unscaled), then language embeddings
//! × √width — runs through the PaliGemma Gemma stack; the suffix — one state token, then one
//! token per action step carrying the noisy action and the flow-matching time — runs through a
//! smaller Gemma "action expert". The two streams keep their own weights but share one attention
//! per layer: their q/k/v are concatenated along the sequence (8 query heads on 1 kv head, RoPE
//! on `cumsum(pad_mask) − 1`) under a block mask where the prefix is bidirectional and the
//! suffix blocks `[state] | [actions…]` see everything before them.
//!
//! Flow matching: training regresses the velocity `noise − actions` at
//! `x_t = t·noise + (1−t)·actions`; sampling runs the prefix once into a per-layer KV cache, then
//! integrates from t = 1 to 0 with Euler steps that run only the expert against the cache.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use std::collections::BTreeMap;

use crate::checkpoint::{
    check_tensors, record_params, Checkpoint, CheckpointError, ParamSpec, TensorInfo,
};
use crate::error::{bail_config, bail_input};
use crate::nn::Linear;
use crate::siglip::{SiglipVision, SiglipVisionConfig};
use crate::Result;

/// The additive mask value of the official code (`-2.3819763e38`).
pub const ATTENTION_MASK_VALUE: f32 = -2.381_976_3e38;

/// Sizes of one Gemma stream (openpi `models/gemma.py` `get_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
}

impl GemmaConfig {
    /// The named openpi variant (`gemma_2b`, `gemma_300m`).
    pub fn variant(name: &str) -> Result<Self> {
        Ok(match name {
            "gemma_2b" => Self {
                width: 2048,
                depth: 18,
                mlp_dim: 16_384,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            },
            "gemma_300m" => Self {
                width: 1024,
                depth: 18,
                mlp_dim: 4096,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            },
            other => bail_config!("unknown Gemma variant {other:?} (known: gemma_2b, gemma_300m)"),
        })
    }
}

/// π0 sizes. Field names follow lerobot's `PI0Config` where one exists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi0Config {
    pub paligemma: GemmaConfig,
    pub action_expert: GemmaConfig,
    pub vision: SiglipVisionConfig,
    pub vocab_size: usize,
    pub chunk_size: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    pub num_inference_steps: usize,
    pub min_period: f64,
    pub max_period: f64,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
}

impl Default for Pi0Config {
    /// Full π0: PaliGemma gemma_2b + SigLIP So400m/14 at 224 + gemma_300m expert, chunk 50,
    /// max dims 32.
    fn default() -> Self {
        Self {
            paligemma: GemmaConfig::variant("gemma_2b").unwrap(),
            action_expert: GemmaConfig::variant("gemma_300m").unwrap(),
            vision: SiglipVisionConfig::default(),
            vocab_size: 257_152,
            chunk_size: 50,
            max_state_dim: 32,
            max_action_dim: 32,
            num_inference_steps: 10,
            min_period: 4e-3,
            max_period: 4.0,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
        }
    }
}

impl Pi0Config {
    pub fn validate(&self) -> Result<()> {
        let (p, e) = (&self.paligemma, &self.action_expert);
        if p.depth != e.depth {
            bail_config!("PaliGemma depth {} and expert depth {} differ: the streams share attention per layer", p.depth, e.depth);
        }
        if (p.num_heads, p.num_kv_heads, p.head_dim) != (e.num_heads, e.num_kv_heads, e.head_dim) {
            bail_config!("PaliGemma and expert attention shapes differ (heads/kv heads/head dim {:?} vs {:?})",
                (p.num_heads, p.num_kv_heads, p.head_dim), (e.num_heads, e.num_kv_heads, e.head_dim));
        }
        if p.num_kv_heads == 0 || p.num_heads % p.num_kv_heads != 0 {
            bail_config!(
                "{} query heads cannot share {} kv heads",
                p.num_heads,
                p.num_kv_heads
            );
        }
        if p.head_dim % 2 != 0 || e.width % 2 != 0 {
            bail_config!("head_dim and the expert width must be even (RoPE, time embedding)");
        }
        if !self
            .vision
            .image_size
            .is_multiple_of(self.vision.patch_size)
        {
            bail_config!(
                "SigLIP image_size {} is not a multiple of patch_size {}",
                self.vision.image_size,
                self.vision.patch_size
            );
        }
        if self.chunk_size == 0 || self.num_inference_steps == 0 {
            bail_config!("chunk_size and num_inference_steps must be positive");
        }
        Ok(())
    }
}

impl Pi0Config {
    /// The config that sits beside π0 weights, in either published form:
    ///
    /// - openpi's PyTorch conversion (`convert_jax_model_to_pytorch.py`): `action_dim` (the
    ///   padded state/action width), `action_horizon`, `paligemma_variant`,
    ///   `action_expert_variant`, `precision`;
    /// - lerobot's `PI0Config` (`"type": "pi0"`): `chunk_size`, `max_state_dim`,
    ///   `max_action_dim`, `num_inference_steps`, the variants, `min_period`, `max_period`,
    ///   `image_resolution`; its training and feature fields are not needed here;
    /// - strata's own serialized [`Pi0Config`] (reduced models), recognised by its `paligemma`
    ///   object.
    ///
    /// Other fields are ignored; π0.5 configs are refused (different architecture).
    pub fn from_config_json(text: &str) -> Result<Self> {
        use serde_json::Value;
        let v: Value = serde_json::from_str(text)
            .map_err(|e| crate::Error::Config(format!("config.json: {e}")))?;
        let obj = v
            .as_object()
            .ok_or_else(|| crate::Error::Config("config.json is not an object".into()))?;
        let int = |k: &str| -> Result<Option<usize>> {
            match obj.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(x) => x.as_u64().map(|n| Some(n as usize)).ok_or_else(|| {
                    crate::Error::Config(format!("config.json: {k} is not a non-negative integer"))
                }),
            }
        };
        let num = |k: &str| -> Result<Option<f64>> {
            match obj.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(x) => x.as_f64().map(Some).ok_or_else(|| {
                    crate::Error::Config(format!("config.json: {k} is not a number"))
                }),
            }
        };
        let text_field = |k: &str| obj.get(k).and_then(Value::as_str);
        if obj.get("paligemma").is_some_and(Value::is_object) {
            // strata's own form (reduced or random models it writes); it may name the prompt
            // limit under openpi's or lerobot's key (see `prompt_max_len_from_config_json`).
            let mut v = v.clone();
            if let Some(o) = v.as_object_mut() {
                for k in PROMPT_LIMIT_KEYS {
                    o.remove(k);
                }
            }
            let cfg: Self = serde_json::from_value(v).map_err(|e| {
                crate::Error::Config(format!("config.json (strata Pi0Config): {e}"))
            })?;
            cfg.validate()?;
            return Ok(cfg);
        }
        if obj.get("pi05").and_then(Value::as_bool) == Some(true)
            || text_field("type") == Some("pi05")
        {
            bail_config!(
                "config.json describes a π0.5 model, which strata does not implement (π0 only)"
            );
        }
        let mut cfg = Self::default();
        if let Some(name) = text_field("paligemma_variant") {
            cfg.paligemma = GemmaConfig::variant(name)?;
        }
        if let Some(name) = text_field("action_expert_variant") {
            cfg.action_expert = GemmaConfig::variant(name)?;
        }
        if obj.contains_key("action_horizon") {
            // openpi: one padded width for state and actions.
            if let Some(h) = int("action_horizon")? {
                cfg.chunk_size = h;
            }
            if let Some(d) = int("action_dim")? {
                cfg.max_state_dim = d;
                cfg.max_action_dim = d;
            }
        } else if text_field("type") == Some("pi0") || obj.contains_key("chunk_size") {
            if let Some(t) = text_field("type") {
                if t != "pi0" {
                    bail_config!("config.json type {t:?} is not pi0");
                }
            }
            cfg.chunk_size = int("chunk_size")?.unwrap_or(cfg.chunk_size);
            cfg.max_state_dim = int("max_state_dim")?.unwrap_or(cfg.max_state_dim);
            cfg.max_action_dim = int("max_action_dim")?.unwrap_or(cfg.max_action_dim);
            cfg.num_inference_steps =
                int("num_inference_steps")?.unwrap_or(cfg.num_inference_steps);
            cfg.min_period = num("min_period")?.unwrap_or(cfg.min_period);
            cfg.max_period = num("max_period")?.unwrap_or(cfg.max_period);
            if let Some(res) = obj.get("image_resolution").and_then(Value::as_array) {
                let dims: Vec<u64> = res.iter().filter_map(Value::as_u64).collect();
                match dims.as_slice() {
                    [h, w] if h == w => cfg.vision.image_size = *h as usize,
                    _ => bail_config!("config.json image_resolution {res:?}: only square resolutions are supported"),
                }
            }
        } else {
            bail_config!("config.json is neither an openpi π0 config (action_horizon) nor a lerobot PI0Config (type \"pi0\" / chunk_size)");
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Where a `config.json` names the prompt token limit: openpi's `Pi0Config.max_token_len`
/// (`src/openpi/models/pi0_config.py`) and lerobot's `PI0Config.tokenizer_max_length`.
const PROMPT_LIMIT_KEYS: [&str; 2] = ["max_token_len", "tokenizer_max_length"];

/// The prompt token limit a `config.json` names, `None` when it names none: openpi's PyTorch
/// conversion (`examples/convert_jax_model_to_pytorch.py`) writes none, and pi0's default
/// ([`crate::processing::DEFAULT_MAX_TOKEN_LEN`], openpi `__post_init__`) then applies.
pub fn prompt_max_len_from_config_json(text: &str) -> Result<Option<usize>> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| crate::Error::Config(format!("config.json: {e}")))?;
    let mut found: Option<(&str, usize)> = None;
    for k in PROMPT_LIMIT_KEYS {
        let Some(x) = v.get(k).filter(|x| !x.is_null()) else {
            continue;
        };
        let Some(n) = x.as_u64().filter(|&n| n > 0) else {
            bail_config!("config.json: {k} is {x}, not a positive integer");
        };
        if let Some((other, m)) = found {
            if m != n as usize {
                bail_config!("config.json: {other} = {m} and {k} = {n} disagree");
            }
        }
        found = Some((k, n as usize));
    }
    Ok(found.map(|(_, n)| n))
}

/// Gemma RMSNorm: `x · rsqrt(mean(x²) + eps) · (1 + w)`, in f32. `1 + w` is formed per call
/// (a width-long add) so that a trained `w` is always the live value.
#[derive(Debug, Clone)]
struct GemmaRmsNorm {
    weight: Tensor,
    eps: f32,
}

impl GemmaRmsNorm {
    fn load(dim: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            eps: eps as f32,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let scale = (self.weight.to_dtype(DType::F32)? + 1.0)?;
        crate::nn::rms_norm(&x.to_dtype(DType::F32)?, &scale, self.eps)?.to_dtype(dtype)
    }
}

/// One Gemma decoder layer's weights (`layers.N`): the attention projections are used by the
/// shared attention, the rest per stream.
#[derive(Debug, Clone)]
struct StreamLayer {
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
    fn load(g: &GemmaConfig, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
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
struct Pass<'a> {
    positions: &'a Tensor,
    mask: &'a Tensor,
    cache: Option<&'a KvCache>,
    record: bool,
    hook: Option<&'a dyn PrefixHook>,
}

/// What every layer of one pass shares (see [`Pi0::layer_context`]).
#[derive(Debug, Clone)]
struct LayerContext {
    cos: Tensor,
    sin: Tensor,
    mask: Tensor,
}

/// One joint layer's outputs per present stream and its own keys/values.
struct LayerOutput {
    prefix: Option<Tensor>,
    suffix: Option<Tensor>,
    kv: (Tensor, Tensor),
}

/// π0's training forward exposed layer by layer: `train_stack` → `layer` 0‥L−1 → `head`. The
/// trainer's gradient checkpointing (paper appendix, "gradient checkpointing over the 18
/// joint-attention layers") runs the layers one at a time, keeps only their inputs and
/// recomputes each in the backward pass; [`Pi0::forward_train_with`] runs them straight.
pub struct TrainStack<'a> {
    pi0: &'a Pi0,
    ctx: LayerContext,
    u_t: Tensor,
    chunk: usize,
    /// The noised actions `[B, chunk, max_action_dim]`.
    pub x_t: Tensor,
    /// The embedded suffix (state, noised actions with time): the suffix stream's input.
    pub suffix: Embedded,
}

impl TrainStack<'_> {
    /// The number of joint-attention layers.
    pub fn num_layers(&self) -> usize {
        self.pi0.prefix_layers.len()
    }

    /// Layer `l` over the prefix and suffix streams `[B, L, width]`, the hook applied to the
    /// prefix output.
    pub fn layer(
        &self,
        l: usize,
        prefix: &Tensor,
        suffix: &Tensor,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<(Tensor, Tensor)> {
        if l >= self.num_layers() {
            bail_input!("layer {l} of a {}-layer π0", self.num_layers());
        }
        let out = self
            .pi0
            .joint_layer(l, Some(prefix), Some(suffix), &self.ctx, None, hook)?;
        Ok((
            out.prefix.expect("prefix stream present"),
            out.suffix.expect("suffix stream present"),
        ))
    }

    /// The expert's final norm and `action_out_proj` on the last layer's suffix output: the
    /// velocity `v_t` and the per-element squared error `(u_t − v_t)²`, both
    /// `[B, chunk, max_action_dim]` f32.
    pub fn head(&self, suffix: &Tensor) -> Result<(Tensor, Tensor)> {
        let pi0 = self.pi0;
        let out = pi0.expert_norm.forward(suffix)?;
        let last = out.narrow(1, out.dim(1)? - self.chunk, self.chunk)?;
        let v_t = pi0
            .action_out_proj
            .forward(&last.to_dtype(pi0.head_dtype())?)?;
        let loss = (&self.u_t.to_dtype(DType::F32)? - &v_t)?.sqr()?;
        Ok((v_t, loss))
    }
}

/// Per-layer keys (after RoPE) and values of the prefix: `[B, kv_heads, Lp, head_dim]` each.
#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<(Tensor, Tensor)>,
}

/// What π0 conditions on. Images are per camera `[B, 3, H, W]` in [-1, 1] with a `[B]` mask
/// (u8/bool: camera present); language tokens `[B, L]` with a `[B, L]` mask; state `[B, ≤ max_state_dim]`
/// (zero-padded to the max dim). They may live on any device (host frames, typically): the model
/// moves them to its own.
#[derive(Debug, Clone)]
pub struct Pi0Inputs {
    pub images: Vec<Tensor>,
    pub image_masks: Vec<Tensor>,
    pub lang_tokens: Tensor,
    pub lang_masks: Tensor,
    pub state: Tensor,
}

/// A token sequence with the official pad (`1` = real token) and attention-block (`1` = starts
/// a new causal block) masks, both `[B, L]` f32.
#[derive(Debug, Clone)]
pub struct Embedded {
    pub embs: Tensor,
    pub pad_masks: Tensor,
    pub att_masks: Tensor,
}

/// Outputs of the training forward.
#[derive(Debug, Clone)]
pub struct TrainOutput {
    /// Per-element squared error `[B, chunk, max_action_dim]`.
    pub loss: Tensor,
    pub x_t: Tensor,
    pub v_t: Tensor,
    pub suffix: Embedded,
}

/// Outputs of sampling.
#[derive(Debug, Clone)]
pub struct SampleOutput {
    /// `[B, chunk, max_action_dim]` (normalized, padded actions).
    pub actions: Tensor,
    /// The velocity of every Euler step, `[steps, B, chunk, max_action_dim]`.
    pub velocities: Vec<Tensor>,
}

/// The π0 policy network.
#[derive(Debug, Clone)]
pub struct Pi0 {
    cfg: Pi0Config,
    vision: SiglipVision,
    projector: Linear,
    embed_tokens: Tensor,
    prefix_layers: Vec<StreamLayer>,
    expert_layers: Vec<StreamLayer>,
    prefix_norm: GemmaRmsNorm,
    expert_norm: GemmaRmsNorm,
    state_proj: Linear,
    action_in_proj: Linear,
    action_time_mlp_in: Linear,
    action_time_mlp_out: Linear,
    action_out_proj: Linear,
}

/// Checkpoint names (PI0Pytorch `state_dict`, no `model.` prefix).
const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
const EMBED_TOKENS: &str =
    "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";

/// Older layouts → PI0Pytorch names, applied in order to each key (after dropping lerobot
/// `PI0Policy`'s `model.` prefix):
///
/// | stored prefix | canonical prefix | where it comes from |
/// |---|---|---|
/// | `paligemma_with_expert.paligemma.language_model.model.` | `paligemma_with_expert.paligemma.model.language_model.` | transformers < 4.52 PaliGemma (`language_model` was a `GemmaForCausalLM`) |
/// | `paligemma_with_expert.paligemma.language_model.lm_head.` | `paligemma_with_expert.paligemma.lm_head.` | same |
/// | `paligemma_with_expert.paligemma.vision_tower.` | `paligemma_with_expert.paligemma.model.vision_tower.` | same |
/// | `paligemma_with_expert.paligemma.multi_modal_projector.` | `paligemma_with_expert.paligemma.model.multi_modal_projector.` | same |
/// | `time_mlp_in.` / `time_mlp_out.` | `action_time_mlp_in.` / `action_time_mlp_out.` | openpi naming (lerobot `_fix_pytorch_state_dict_keys`) |
pub const LEGACY_RENAMES: [(&str, &str); 6] = [
    (
        "paligemma_with_expert.paligemma.language_model.model.",
        "paligemma_with_expert.paligemma.model.language_model.",
    ),
    (
        "paligemma_with_expert.paligemma.language_model.lm_head.",
        "paligemma_with_expert.paligemma.lm_head.",
    ),
    (
        "paligemma_with_expert.paligemma.vision_tower.",
        "paligemma_with_expert.paligemma.model.vision_tower.",
    ),
    (
        "paligemma_with_expert.paligemma.multi_modal_projector.",
        "paligemma_with_expert.paligemma.model.multi_modal_projector.",
    ),
    ("time_mlp_in.", "action_time_mlp_in."),
    ("time_mlp_out.", "action_time_mlp_out."),
];

/// The PI0Pytorch name of a stored key (lerobot `model.` prefix dropped, [`LEGACY_RENAMES`]).
pub fn canonical_name(stored: &str) -> String {
    let name = stored.strip_prefix("model.").unwrap_or(stored);
    for (old, new) in LEGACY_RENAMES {
        if let Some(rest) = name.strip_prefix(old) {
            return format!("{new}{rest}");
        }
    }
    name.to_string()
}

impl Pi0 {
    /// Builds π0 from `vb` rooted at the `PI0Pytorch` state-dict names.
    pub fn new(cfg: &Pi0Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(Self::build(cfg, vb)?)
    }

    fn build(cfg: &Pi0Config, vb: VarBuilder) -> candle_core::Result<Self> {
        let (p, e) = (&cfg.paligemma, &cfg.action_expert);
        let pg = vb.pp(PALIGEMMA);
        let ex = vb.pp(EXPERT);
        let eps = cfg.rms_norm_eps;
        let lm = pg.pp("language_model");
        let prefix_layers = (0..p.depth)
            .map(|i| StreamLayer::load(p, eps, lm.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let expert_layers = (0..e.depth)
            .map(|i| StreamLayer::load(e, eps, ex.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        // The state/action/time projections live outside `paligemma_with_expert`, which openpi
        // keeps in f32 in a bf16 model (the suffix is embedded and the velocity read out in f32).
        let heads = vb.to_dtype(crate::nn::compute_dtype(vb.dtype()));
        Ok(Self {
            vision: SiglipVision::load(&cfg.vision, pg.pp("vision_tower.vision_model"))?,
            projector: Linear::load(
                cfg.vision.hidden_size,
                p.width,
                true,
                pg.pp("multi_modal_projector.linear"),
            )?,
            embed_tokens: lm.get((cfg.vocab_size, p.width), "embed_tokens.weight")?,
            prefix_layers,
            expert_layers,
            prefix_norm: GemmaRmsNorm::load(p.width, eps, lm.pp("norm"))?,
            expert_norm: GemmaRmsNorm::load(e.width, eps, ex.pp("norm"))?,
            state_proj: Linear::load(cfg.max_state_dim, e.width, true, heads.pp("state_proj"))?,
            action_in_proj: Linear::load(
                cfg.max_action_dim,
                e.width,
                true,
                heads.pp("action_in_proj"),
            )?,
            action_time_mlp_in: Linear::load(
                2 * e.width,
                e.width,
                true,
                heads.pp("action_time_mlp_in"),
            )?,
            action_time_mlp_out: Linear::load(
                e.width,
                e.width,
                true,
                heads.pp("action_time_mlp_out"),
            )?,
            action_out_proj: Linear::load(
                e.width,
                cfg.max_action_dim,
                true,
                heads.pp("action_out_proj"),
            )?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &Pi0Config {
        &self.cfg
    }

    /// Every tensor of a full `PI0Pytorch.state_dict()` for this config (778 for full π0),
    /// including the two `lm_head` matrices π0 never uses; found by running the constructor
    /// against a shape recorder, so nothing is allocated.
    pub fn param_spec(cfg: &Pi0Config) -> Result<ParamSpec> {
        let mut spec = Self::used_params(cfg)?;
        spec.insert(LM_HEAD.into(), vec![cfg.vocab_size, cfg.paligemma.width]);
        spec.insert(
            EXPERT_LM_HEAD.into(),
            vec![cfg.vocab_size, cfg.action_expert.width],
        );
        Ok(spec)
    }

    /// The tensors π0 reads ([`Self::param_spec`] without the `lm_head`s).
    pub fn used_params(cfg: &Pi0Config) -> Result<ParamSpec> {
        cfg.validate()?;
        record_params(|vb| Self::build(cfg, vb))
    }

    /// Loads π0 from a PI0Pytorch checkpoint: names with or without lerobot's `model.` prefix,
    /// current or [`LEGACY_RENAMES`] layout; `embed_tokens` falls back to the (tied)
    /// PaliGemma `lm_head`; both `lm_head`s are otherwise ignored. Every missing, unexpected or
    /// mis-shaped tensor is reported at once; weights are converted to `dtype` on `device`.
    pub fn from_checkpoint(
        cfg: &Pi0Config,
        ckpt: &Checkpoint,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        Self::from_checkpoint_sharing(cfg, ckpt, dtype, device, &[])
    }

    /// [`Self::from_checkpoint`] for a file that also holds other modules' tensors under
    /// `others` prefixes (StrataVLA's `geometry_adapters.` / `geometry_router.`).
    pub fn from_checkpoint_sharing(
        cfg: &Pi0Config,
        ckpt: &Checkpoint,
        dtype: DType,
        device: &Device,
        others: &[&str],
    ) -> Result<Self> {
        let names = Self::checkpoint_names(cfg, ckpt, others)?;
        Self::new(cfg, ckpt.var_builder_renamed(names, dtype, device))
    }

    /// Canonical name → stored name for every π0 tensor of `ckpt` (legacy layouts renamed,
    /// `embed_tokens` tied to `lm_head` when absent), after checking that the set is exactly
    /// π0's: each missing, unexpected, duplicate or mis-shaped tensor is named. Tensors under
    /// `others` prefixes belong to other modules and are skipped.
    pub fn checkpoint_names(
        cfg: &Pi0Config,
        ckpt: &Checkpoint,
        others: &[&str],
    ) -> Result<BTreeMap<String, String>> {
        let spec = Self::used_params(cfg)?;
        let mut names: BTreeMap<String, String> = BTreeMap::new();
        let mut duplicates = Vec::new();
        for stored in ckpt.infos().keys() {
            let canon = canonical_name(stored);
            if let Some(prev) = names.insert(canon.clone(), stored.clone()) {
                duplicates.push(format!("{prev} and {stored} both map to {canon}"));
            }
        }
        if !names.contains_key(EMBED_TOKENS) {
            if let Some(lm) = names.get(LM_HEAD).cloned() {
                names.insert(EMBED_TOKENS.into(), lm);
            }
        }
        let infos = ckpt.infos();
        let stored: Vec<(&str, TensorInfo)> = names
            .iter()
            .map(|(canon, stored)| (canon.as_str(), infos[stored].clone()))
            .collect();
        let mut ignored = vec![LM_HEAD, EXPERT_LM_HEAD];
        ignored.extend_from_slice(others);
        if let Err(mut e) = check_tensors(
            &ckpt.path().display().to_string(),
            stored,
            &spec,
            "",
            &ignored,
        ) {
            e.other.extend(duplicates);
            return Err(e.into());
        }
        if !duplicates.is_empty() {
            let mut e = CheckpointError {
                path: ckpt.path().display().to_string(),
                ..Default::default()
            };
            e.other = duplicates;
            return Err(Box::new(e).into());
        }
        names.retain(|canon, _| spec.contains_key(canon));
        Ok(names)
    }

    fn device(&self) -> &Device {
        self.embed_tokens.device()
    }

    fn dtype(&self) -> DType {
        self.embed_tokens.dtype()
    }

    /// Dtype of the state/action/time projections and of the flow-matching arithmetic: the
    /// model dtype, or f32 for a half-precision model (as openpi computes them).
    fn head_dtype(&self) -> DType {
        crate::nn::compute_dtype(self.dtype())
    }

    /// Loads a published π0 checkpoint folder (openpi PyTorch conversion or lerobot
    /// `pi0_base` / `pi0_libero`): the weights (`model.safetensors` or a shard index) and the
    /// `config.json` beside them (see [`Pi0Config::from_config_json`]).
    pub fn from_pretrained(
        dir: impl AsRef<std::path::Path>,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let dir = dir.as_ref();
        let config = dir.join("config.json");
        let text = std::fs::read_to_string(&config).map_err(|source| crate::Error::Io {
            path: config.display().to_string(),
            source,
        })?;
        let cfg = Pi0Config::from_config_json(&text)?;
        Self::from_checkpoint(&cfg, &Checkpoint::open(dir)?, dtype, device)
    }

    /// Zero-pads the last dim to `max` (error if longer), on the model's device in
    /// [`Self::head_dtype`].
    fn pad_last(&self, x: &Tensor, max: usize, what: &str) -> Result<Tensor> {
        let x = &x.to_device(self.device())?;
        let dtype = self.head_dtype();
        let n = x.dim(D::Minus1)?;
        if n > max {
            bail_input!("{what} has {n} dims, more than the model's maximum {max}");
        }
        if n == max {
            return Ok(x.to_dtype(dtype)?);
        }
        let mut shape = x.dims().to_vec();
        *shape.last_mut().unwrap() = max - n;
        let zeros = Tensor::zeros(shape, dtype, x.device())?;
        Ok(Tensor::cat(&[&x.to_dtype(dtype)?, &zeros], D::Minus1)?)
    }

    fn check_inputs(&self, inp: &Pi0Inputs) -> Result<usize> {
        if inp.images.is_empty() || inp.images.len() != inp.image_masks.len() {
            bail_input!(
                "need at least one camera and one mask per camera, got {} images and {} masks",
                inp.images.len(),
                inp.image_masks.len()
            );
        }
        let b = inp.state.dim(0)?;
        let s = self.cfg.vision.image_size;
        for (i, (img, mask)) in inp.images.iter().zip(&inp.image_masks).enumerate() {
            if img.dims() != [b, 3, s, s] {
                bail_input!("camera {i}: image shape {:?}, expected [{b}, 3, {s}, {s}] (resize with padding to {s})", img.dims());
            }
            if !img.dtype().is_float() {
                bail_input!(
                    "camera {i}: images must be float in [-1, 1], got {:?}",
                    img.dtype()
                );
            }
            if mask.dims() != [b] {
                bail_input!("camera {i}: mask shape {:?}, expected [{b}]", mask.dims());
            }
        }
        let (lb, _) = inp.lang_tokens.dims2().map_err(|_| {
            crate::Error::Input(format!(
                "lang_tokens must be [B, L], got {:?}",
                inp.lang_tokens.dims()
            ))
        })?;
        if lb != b || inp.lang_masks.dims() != inp.lang_tokens.dims() {
            bail_input!(
                "lang_tokens {:?} / lang_masks {:?} do not match batch {b}",
                inp.lang_tokens.dims(),
                inp.lang_masks.dims()
            );
        }
        if inp.state.rank() != 2 {
            bail_input!("state must be [B, state_dim], got {:?}", inp.state.dims());
        }
        Ok(b)
    }

    /// `embed_prefix`: image tokens camera by camera, then language embeddings × √width.
    pub fn embed_prefix(&self, inp: &Pi0Inputs) -> Result<Embedded> {
        let b = self.check_inputs(inp)?;
        let np = self.cfg.vision.num_patches();
        let mut embs = Vec::new();
        let mut pads = Vec::new();
        let dev = self.device();
        for (img, mask) in inp.images.iter().zip(&inp.image_masks) {
            let feats = self
                .vision
                .forward(&img.to_device(dev)?.to_dtype(self.dtype())?)?;
            embs.push(self.projector.forward(&feats)?);
            let m = mask.to_device(dev)?.to_dtype(DType::F32)?.reshape((b, 1))?;
            pads.push(m.broadcast_as((b, np))?.contiguous()?);
        }
        let (_, l) = inp.lang_tokens.dims2()?;
        let ids = inp
            .lang_tokens
            .to_device(dev)?
            .to_dtype(DType::U32)?
            .flatten_all()?;
        let width = self.cfg.paligemma.width;
        // transformers' GemmaTextScaledWordEmbedding: scale = sqrt(width) as a float32 buffer.
        let scale = (width as f32).sqrt() as f64;
        let lang = (self
            .embed_tokens
            .index_select(&ids, 0)?
            .reshape((b, l, width))?
            * scale)?;
        embs.push(lang);
        pads.push(inp.lang_masks.to_device(dev)?.to_dtype(DType::F32)?);
        let embs = Tensor::cat(&embs, 1)?;
        let pad_masks = Tensor::cat(&pads, 1)?;
        let att_masks = pad_masks.zeros_like()?;
        Ok(Embedded {
            embs,
            pad_masks,
            att_masks,
        })
    }

    /// Sinusoidal time embedding (`create_sinusoidal_pos_embedding`): `[sin(2πt/p), cos(2πt/p)]`
    /// over periods geometric from `min_period` to `max_period`, in f64, cast to the model dtype.
    fn time_embedding(&self, time: &Tensor) -> Result<Tensor> {
        let dim = self.cfg.action_expert.width;
        let half = dim / 2;
        let t: Vec<f64> = time.to_dtype(DType::F64)?.to_vec1()?;
        let (lo, hi) = (self.cfg.min_period, self.cfg.max_period);
        let mut out = Vec::with_capacity(t.len() * dim);
        for &ti in &t {
            let args: Vec<f64> = (0..half)
                .map(|i| {
                    let frac = if half > 1 {
                        i as f64 / (half - 1) as f64
                    } else {
                        0.0
                    };
                    let period = lo * (hi / lo).powf(frac);
                    (1.0 / period) * 2.0 * std::f64::consts::PI * ti
                })
                .collect();
            out.extend(args.iter().map(|a| a.sin() as f32));
            out.extend(args.iter().map(|a| a.cos() as f32));
        }
        Ok(Tensor::from_vec(out, (t.len(), dim), self.device())?.to_dtype(self.head_dtype())?)
    }

    /// `embed_suffix`: the state token, then one token per action step from the noisy actions
    /// and the time. Att masks `[1, 1, 0, …]`: state and actions are two causal blocks.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, time: &Tensor) -> Result<Embedded> {
        let (b, chunk, _) = x_t.dims3()?;
        let state = self.pad_last(state, self.cfg.max_state_dim, "state")?;
        let state_emb = self.state_proj.forward(&state)?.unsqueeze(1)?;
        let x_t = x_t.to_device(self.device())?.to_dtype(self.head_dtype())?;
        let action_emb = self.action_in_proj.forward(&x_t)?;
        let w = self.cfg.action_expert.width;
        let time_emb = self
            .time_embedding(time)?
            .unsqueeze(1)?
            .broadcast_as((b, chunk, w))?;
        let at = Tensor::cat(&[&action_emb, &time_emb.contiguous()?], D::Minus1)?;
        let at = self.action_time_mlp_in.forward(&at)?;
        let at = self
            .action_time_mlp_out
            .forward(&candle_nn::ops::silu(&at)?)?;
        let embs = Tensor::cat(&[&state_emb, &at], 1)?.to_dtype(self.dtype())?;
        let dev = self.device();
        let pad_masks = Tensor::ones((b, 1 + chunk), DType::F32, dev)?;
        let mut att = vec![0f32; 1 + chunk];
        att[0] = 1.0;
        att[1] = 1.0;
        let att_masks = Tensor::from_vec(att, 1 + chunk, dev)?
            .broadcast_as((b, 1 + chunk))?
            .contiguous()?;
        Ok(Embedded {
            embs,
            pad_masks,
            att_masks,
        })
    }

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
    fn layer_context(&self, positions: &Tensor, mask: &Tensor) -> Result<LayerContext> {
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
    fn joint_layer(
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
    fn run_layers(
        &self,
        mut prefix: Option<Tensor>,
        mut suffix: Option<Tensor>,
        pass: Pass<'_>,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<KvCache>)> {
        let Pass {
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

    /// `PI0Pytorch.forward`: the per-element flow-matching loss for given noise and time `[B]`.
    pub fn forward_train(
        &self,
        inp: &Pi0Inputs,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
    ) -> Result<TrainOutput> {
        let prefix = self.embed_prefix(inp)?;
        self.forward_train_with(&prefix, &inp.state, actions, noise, time, None)
    }

    /// [`Self::forward_train`] from an embedded prefix, with an optional [`PrefixHook`]: the
    /// [`TrainStack`] run straight through.
    pub fn forward_train_with(
        &self,
        prefix: &Embedded,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<TrainOutput> {
        let stack = self.train_stack(prefix, state, actions, noise, time)?;
        let (mut p, mut s) = (prefix.embs.clone(), stack.suffix.embs.clone());
        for l in 0..stack.num_layers() {
            (p, s) = stack.layer(l, &p, &s, hook)?;
        }
        let (v_t, loss) = stack.head(&s)?;
        Ok(TrainOutput {
            loss,
            x_t: stack.x_t,
            v_t,
            suffix: stack.suffix,
        })
    }

    /// The training forward up to the layers: noised actions `x_t = t·ε + (1 − t)·a`, the target
    /// velocity `u_t = ε − a`, the embedded suffix and the joint mask and positions
    /// (`PI0Pytorch.forward`).
    pub fn train_stack(
        &self,
        prefix: &Embedded,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
    ) -> Result<TrainStack<'_>> {
        let actions = self.pad_last(actions, self.cfg.max_action_dim, "actions")?;
        let noise = self.pad_last(noise, self.cfg.max_action_dim, "noise")?;
        if actions.dims() != noise.dims() || actions.rank() != 3 {
            bail_input!(
                "actions {:?} and noise {:?} must both be [B, chunk, action_dim]",
                actions.dims(),
                noise.dims()
            );
        }
        let t = time
            .to_device(self.device())?
            .to_dtype(self.head_dtype())?
            .reshape((time.elem_count(), 1, 1))?;
        let x_t = (t.broadcast_mul(&noise)? + (1.0 - &t)?.broadcast_mul(&actions)?)?;
        let u_t = (&noise - &actions)?;
        let suffix = self.embed_suffix(state, &x_t, time)?;
        let pad = Tensor::cat(&[&prefix.pad_masks, &suffix.pad_masks], 1)?;
        let att = Tensor::cat(&[&prefix.att_masks, &suffix.att_masks], 1)?;
        let mask = additive_mask(&att_2d(&pad, &att)?)?;
        let positions = (pad.cumsum(1)? - 1.0)?;
        Ok(TrainStack {
            pi0: self,
            ctx: self.layer_context(&positions, &mask)?,
            u_t,
            chunk: actions.dim(1)?,
            x_t,
            suffix,
        })
    }

    /// The prefix pass: embeds the observation and fills the KV cache. Returns the cache and the
    /// prefix pad mask `[B, Lp]`.
    pub fn prefix_cache(&self, inp: &Pi0Inputs) -> Result<(KvCache, Tensor)> {
        self.prefix_cache_with(&self.embed_prefix(inp)?, None)
    }

    /// [`Self::prefix_cache`] from an embedded prefix, with an optional [`PrefixHook`].
    pub fn prefix_cache_with(
        &self,
        prefix: &Embedded,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<(KvCache, Tensor)> {
        let mask = additive_mask(&att_2d(&prefix.pad_masks, &prefix.att_masks)?)?;
        let positions = (prefix.pad_masks.cumsum(1)? - 1.0)?;
        let (_, _, cache) = self.run_layers(
            Some(prefix.embs.clone()),
            None,
            Pass {
                positions: &positions,
                mask: &mask,
                cache: None,
                record: true,
                hook,
            },
        )?;
        Ok((cache.expect("recorded"), prefix.pad_masks.clone()))
    }

    /// `denoise_step`: the velocity at `(x_t, t)` from an expert-only pass against the cache.
    pub fn denoise_step(
        &self,
        cache: &KvCache,
        prefix_pad: &Tensor,
        state: &Tensor,
        x_t: &Tensor,
        time: &Tensor,
    ) -> Result<Tensor> {
        let suffix = self.embed_suffix(state, x_t, time)?;
        let (b, ls) = suffix.pad_masks.dims2()?;
        let lp = prefix_pad.dim(1)?;
        let prefix_2d = prefix_pad
            .ne(0f32)?
            .unsqueeze(1)?
            .broadcast_as((b, ls, lp))?;
        let suffix_2d = att_2d(&suffix.pad_masks, &suffix.att_masks)?;
        let mask = additive_mask(&Tensor::cat(&[&prefix_2d.contiguous()?, &suffix_2d], 2)?)?;
        let offsets = prefix_pad.sum_keepdim(1)?;
        let positions = (suffix.pad_masks.cumsum(1)?.broadcast_add(&offsets)? - 1.0)?;
        let (_, out, _) = self.run_layers(
            None,
            Some(suffix.embs),
            Pass {
                positions: &positions,
                mask: &mask,
                cache: Some(cache),
                record: false,
                hook: None,
            },
        )?;
        let out = out.expect("suffix stream present");
        let chunk = x_t.dim(1)?;
        let last = out.narrow(1, ls - chunk, chunk)?;
        Ok(self
            .action_out_proj
            .forward(&last.to_dtype(self.head_dtype())?)?)
    }

    /// `sample_actions`: Euler integration from `noise` (x at t = 1) to t = 0 in `num_steps`
    /// steps (default: the config's), reusing one prefix KV cache.
    pub fn sample_actions(
        &self,
        inp: &Pi0Inputs,
        noise: &Tensor,
        num_steps: Option<usize>,
    ) -> Result<SampleOutput> {
        let (cache, prefix_pad) = self.prefix_cache(inp)?;
        self.denoise(&cache, &prefix_pad, &inp.state, noise, num_steps)
    }

    /// The Euler loop of [`Self::sample_actions`] against a filled prefix cache.
    pub fn denoise(
        &self,
        cache: &KvCache,
        prefix_pad: &Tensor,
        state: &Tensor,
        noise: &Tensor,
        num_steps: Option<usize>,
    ) -> Result<SampleOutput> {
        let steps = num_steps.unwrap_or(self.cfg.num_inference_steps);
        if steps == 0 {
            bail_input!("num_steps must be positive");
        }
        let noise = self.pad_last(noise, self.cfg.max_action_dim, "noise")?;
        let state = &state.to_device(self.device())?;
        let b = noise.dim(0)?;
        let dt = -1.0f64 / steps as f64;
        let mut x = noise.to_dtype(DType::F32)?;
        let mut velocities = Vec::with_capacity(steps);
        for k in 0..steps {
            // t_k is a float32 tensor in the official loop: 1 + k·dt rounded to f32.
            let t = (1.0 + k as f64 * dt) as f32;
            // On the host: the time embedding is computed there (in f64), so a device copy would
            // only cost a round trip and a synchronisation per step.
            let time = Tensor::from_vec(vec![t; b], b, &Device::Cpu)?;
            let v = self.denoise_step(
                cache,
                prefix_pad,
                state,
                &x.to_dtype(self.head_dtype())?,
                &time,
            )?;
            x = (x + (&v * dt)?)?;
            velocities.push(v);
        }
        Ok(SampleOutput {
            actions: x,
            velocities,
        })
    }
}

/// The training-time draws of flow matching (lerobot `PI0Pytorch.sample_time` / `sample_noise`):
/// t = Beta(1.5, 1)·0.999 + 0.001 (biased toward the noisy end, never exactly 0) and N(0, 1)
/// noise, from a seeded generator so runs are reproducible.
#[derive(Debug, Clone)]
pub struct FlowMatchingSampler {
    rng: crate::rng::SplitMix64,
}

impl FlowMatchingSampler {
    pub const BETA_ALPHA: f64 = 1.5;
    pub const SCALE: f64 = 0.999;
    pub const OFFSET: f64 = 0.001;

    pub fn new(seed: u64) -> Self {
        Self {
            rng: crate::rng::SplitMix64::new(seed),
        }
    }

    /// The generator state: `FlowMatchingSampler::new(s.state())` continues exactly where `s`
    /// is (a resumed training run draws the same noise and times).
    pub fn state(&self) -> u64 {
        self.rng.state()
    }

    /// `[b]` times in [0.001, 1].
    pub fn time(&mut self, b: usize, device: &Device) -> Result<Tensor> {
        let t: Vec<f32> = (0..b)
            .map(|_| (self.rng.beta_a1(Self::BETA_ALPHA) * Self::SCALE + Self::OFFSET) as f32)
            .collect();
        Ok(Tensor::from_vec(t, b, device)?)
    }

    /// `[b]` times uniform in [0.001, 1]: the StrataVLA paper's τ ~ U(0, 1) (§Method), kept
    /// off 0 as π0's draw is.
    pub fn uniform_time(&mut self, b: usize, device: &Device) -> Result<Tensor> {
        let t: Vec<f32> = (0..b)
            .map(|_| (self.rng.uniform() * Self::SCALE + Self::OFFSET) as f32)
            .collect();
        Ok(Tensor::from_vec(t, b, device)?)
    }

    /// Standard normal noise of `shape` (e.g. `[B, chunk, max_action_dim]`).
    pub fn noise(&mut self, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| self.rng.normal() as f32).collect();
        Ok(Tensor::from_vec(v, shape, device)?)
    }
}

/// `make_att_2d_masks`: query q sees key k iff `cumsum(att)[k] ≤ cumsum(att)[q]` and both are
/// real tokens. `[B, L]` f32 → `[B, L, L]` u8.
pub fn att_2d(pad: &Tensor, att: &Tensor) -> Result<Tensor> {
    let cum = att.cumsum(1)?;
    let (b, l) = cum.dims2()?;
    let keys = cum.unsqueeze(1)?.broadcast_as((b, l, l))?;
    let queries = cum.unsqueeze(2)?.broadcast_as((b, l, l))?;
    let causal = keys.le(&queries)?;
    let pad = pad.ne(0f32)?;
    let pad2 = pad
        .unsqueeze(1)?
        .broadcast_as((b, l, l))?
        .mul(&pad.unsqueeze(2)?.broadcast_as((b, l, l))?)?;
    Ok(causal.mul(&pad2)?)
}

/// Boolean mask (u8 or f32, non-zero = attend) → additive f32 mask (0 / `ATTENTION_MASK_VALUE`).
pub fn additive_mask(allowed: &Tensor) -> Result<Tensor> {
    let allowed = allowed.ne(0f32)?;
    let zeros = Tensor::zeros(allowed.shape(), DType::F32, allowed.device())?;
    let neg = Tensor::full(ATTENTION_MASK_VALUE, allowed.shape(), allowed.device())?;
    Ok(allowed.where_cond(&zeros, &neg)?)
}

/// Eager attention with grouped kv heads: q `[B, H, Lq, hd]`, k/v `[B, KV, Lk, hd]`, additive
/// mask `[B, 1, Lq, Lk]` (in [`crate::nn::compute_dtype`] of q's dtype), scale applied to the
/// scores, softmax in f32. Returns `[B, Lq, H·hd]`.
fn grouped_attention(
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
        .to_dtype(DType::F32)?;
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
