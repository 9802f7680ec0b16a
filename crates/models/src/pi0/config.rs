//! π0's sizes ([`Pi0Config`], [`GemmaConfig`]) and the `config.json` dialects they are read
//! from (openpi's PyTorch conversion, lerobot's `PI0Config`, strata's own).

use serde::{Deserialize, Serialize};

use crate::error::bail_config;
use crate::siglip::SiglipVisionConfig;
use crate::Result;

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

/// Named reduced sizes, in candle-transformers' preset style (`VisionConfig::paligemma_3b_224()`);
/// the official π0 is [`Pi0Config::default`]. Each is one home for a size the benchmarks, the
/// demo checkpoints and the tests share.
impl Pi0Config {
    /// The benchmarks' mid π0 (issue 16's rows): SigLIP 384 × 6 layers, PaliGemma 512 × 6
    /// (MLP 2048), expert 256 × 6 (MLP 1024), 8 query heads of 64 and one KV head; the rest
    /// official (224 px, chunk 50, max dims 32).
    pub fn mid() -> Self {
        let gemma = |width, mlp_dim| GemmaConfig {
            width,
            depth: 6,
            mlp_dim,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 64,
        };
        Self {
            paligemma: gemma(512, 2048),
            action_expert: gemma(256, 1024),
            vision: SiglipVisionConfig {
                hidden_size: 384,
                intermediate_size: 1536,
                num_hidden_layers: 6,
                num_attention_heads: 6,
                ..SiglipVisionConfig::default()
            },
            ..Self::default()
        }
    }

    /// The tiny π0 of the demo checkpoints and of the LIBERO training here (issue 15): SigLIP
    /// 64 × 2 at 112 px, PaliGemma 128 × 4 (MLP 512), expert 64 × 4 (MLP 256), 8 query heads of
    /// 16 and one KV head, vocabulary 1024, chunk 10, max state / action dims 8.
    pub fn tiny() -> Self {
        let gemma = |width, mlp_dim| GemmaConfig {
            width,
            depth: 4,
            mlp_dim,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 16,
        };
        Self {
            paligemma: gemma(128, 512),
            action_expert: gemma(64, 256),
            vision: SiglipVisionConfig {
                hidden_size: 64,
                intermediate_size: 256,
                num_hidden_layers: 2,
                num_attention_heads: 4,
                image_size: 112,
                ..SiglipVisionConfig::default()
            },
            vocab_size: 1024,
            chunk_size: 10,
            max_state_dim: 8,
            max_action_dim: 8,
            ..Self::default()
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
