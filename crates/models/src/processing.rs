//! What runs around a pi0 checkpoint: prompt tokens, camera views, state and action
//! normalization, with openpi's semantics (and lerobot's for its normalizer files).
//!
//! The order is openpi's inference pipeline (`src/openpi/policies/policy_config.py`): normalize
//! the state, resize the views with padding, tokenize the prompt, pad the state to the model's
//! dimension; after the model, unnormalize the actions and keep the robot's action dims.
//!
//! - [`PromptTokenizer`]: `PaligemmaTokenizer.tokenize` for pi0 (`src/openpi/models/tokenizer.py`).
//! - [`resize_with_pad`], [`preprocess_cameras`]: `openpi_client.image_tools.resize_with_pad` and
//!   the three camera slots of `src/openpi/models/model.py`.
//! - [`NormStatsFile`], [`Normalizer`], [`StateActionProcessor`]: openpi's `norm_stats.json`
//!   (`src/openpi/transforms.py` `Normalize`/`Unnormalize`) and lerobot's normalizer safetensors
//!   (`src/lerobot/processor/normalize_processor.py`).

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::error::{bail_config, bail_input};
use crate::image::{resize_u8_grid, to_float_chw, Filter};
use crate::{Error, Result};

// ---------------------------------------------------------------------------------------------
// Prompt
// ---------------------------------------------------------------------------------------------

/// openpi's `max_token_len` for pi0 (`Pi0Config`, `PaligemmaTokenizer(max_len=48)`).
pub const DEFAULT_MAX_TOKEN_LEN: usize = 48;

/// The token prepended to every prompt (`encode(..., add_bos=True)`); id 2 in PaliGemma.
pub const BOS_TOKEN: &str = "<bos>";

/// openpi's prompt cleaning: `prompt.strip().replace("_", " ").replace("\n", " ")`.
///
/// Python's `str.strip()` also strips U+001C..U+001F, which Rust's `trim` keeps.
pub fn clean_prompt(prompt: &str) -> String {
    // Both replacements map one char to a space, so one pass is the same.
    prompt
        .trim_matches(is_python_space)
        .replace(['_', '\n'], " ")
}

fn is_python_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// A prompt as the model takes it: `max_len` token ids, right-padded with 0, and the mask of
/// real tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenizedPrompt {
    pub tokens: Vec<u32>,
    pub mask: Vec<bool>,
    /// Tokens before padding or truncation (BOS and the trailing newline included).
    pub num_tokens: usize,
    /// The prompt had more than `max_len` tokens and was cut (openpi logs a warning and cuts).
    pub truncated: bool,
}

impl TokenizedPrompt {
    /// The tokens as u32 `[max_len]` and the mask as u8 `[max_len]` (1 = real token).
    pub fn to_tensors(&self, device: &Device) -> Result<(Tensor, Tensor)> {
        let n = self.tokens.len();
        let tokens = Tensor::from_slice(&self.tokens, n, device)?;
        let mask: Vec<u8> = self.mask.iter().map(|&m| m as u8).collect();
        let mask = Tensor::from_vec(mask, n, device)?;
        Ok((tokens, mask))
    }
}

/// A word-level Hugging Face `tokenizer.json` for random-weight checkpoints and tests:
/// `<pad>` 0, `<eos>` 1, `<bos>` 2, `\n` 3, `<unk>` 4 (PaliGemma's ids for the special tokens),
/// then the distinct words of `words`; text is split on spaces. Not PaliGemma's vocabulary.
pub fn word_level_tokenizer_json(words: &str, vocab_size: usize) -> Result<String> {
    let mut vocab: Vec<String> = ["<pad>", "<eos>", "<bos>", "\n", "<unk>"]
        .map(String::from)
        .to_vec();
    for w in words.split_whitespace() {
        if !vocab.iter().any(|v| v == w) {
            vocab.push(w.to_string());
        }
    }
    if vocab.len() > vocab_size {
        bail_config!(
            "the word list ({} tokens) exceeds the model's vocabulary of {vocab_size}",
            vocab.len()
        );
    }
    let map: serde_json::Map<String, serde_json::Value> = vocab
        .iter()
        .enumerate()
        .map(|(i, w)| (w.clone(), i.into()))
        .collect();
    let tokenizer = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [],
        "normalizer": null,
        // Split on spaces only: "\n" stays a token of its own (pi0 ends every prompt with it).
        "pre_tokenizer": {"type": "Split", "pattern": {"String": " "}, "behavior": "Removed", "invert": false},
        "post_processor": null,
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": map, "unk_token": "<unk>"}
    });
    Ok(serde_json::to_string_pretty(&tokenizer).expect("json serialises"))
}

/// The PaliGemma prompt tokenizer, loaded from a Hugging Face `tokenizer.json`.
///
/// Mirrors `PaligemmaTokenizer.tokenize(prompt, state=None)` (the pi0 format) in openpi's
/// `src/openpi/models/tokenizer.py`: `encode(cleaned, add_bos=True) + encode("\n")`, the newline
/// encoded on its own as the "start of answer" token, then padded or cut to `max_len`. The
/// sentencepiece model there adds no special tokens besides BOS, so the text is encoded here
/// without the tokenizer.json post-processor (which may add its own `<bos>`) and BOS is
/// prepended by id.
pub struct PromptTokenizer {
    tokenizer: tokenizers::Tokenizer,
    bos_id: u32,
    newline_ids: Vec<u32>,
    max_len: usize,
}

impl std::fmt::Debug for PromptTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PromptTokenizer")
            .field("bos_id", &self.bos_id)
            .field("newline_ids", &self.newline_ids)
            .field("max_len", &self.max_len)
            .finish_non_exhaustive()
    }
}

impl PromptTokenizer {
    /// Loads a `tokenizer.json` (e.g. `google/paligemma-3b-pt-224`'s); `max_len` is the model's
    /// `max_token_len` ([`DEFAULT_MAX_TOKEN_LEN`] for pi0).
    pub fn from_file(path: impl AsRef<Path>, max_len: usize) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        let tokenizer: tokenizers::Tokenizer = text.parse().map_err(|e| {
            Error::Config(format!(
                "{}: not a Hugging Face tokenizer.json: {e}",
                path.display()
            ))
        })?;
        Self::new(tokenizer, max_len).map_err(|e| match e {
            Error::Config(msg) => Error::Config(format!("{}: {msg}", path.display())),
            e => e,
        })
    }

    /// Wraps a loaded tokenizer; fails if it has no [`BOS_TOKEN`] or cannot encode `"\n"`.
    pub fn new(tokenizer: tokenizers::Tokenizer, max_len: usize) -> Result<Self> {
        if max_len == 0 {
            bail_config!("prompt max length must be at least 1");
        }
        let Some(bos_id) = tokenizer.token_to_id(BOS_TOKEN) else {
            bail_config!(
                "tokenizer has no `{BOS_TOKEN}` token (pi0 prompts start with it; is this the PaliGemma tokenizer?)"
            );
        };
        let newline_ids = encode_plain(&tokenizer, "\n")?;
        if newline_ids.is_empty() {
            bail_config!("tokenizer encodes \"\\n\" to no tokens (pi0 ends every prompt with it)");
        }
        Ok(Self {
            tokenizer,
            bos_id,
            newline_ids,
            max_len,
        })
    }

    pub fn bos_id(&self) -> u32 {
        self.bos_id
    }

    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// The underlying Hugging Face tokenizer.
    pub fn inner(&self) -> &tokenizers::Tokenizer {
        &self.tokenizer
    }

    /// Cleans, encodes, and pads (with 0, mask false) or cuts the prompt to `max_len`.
    pub fn tokenize(&self, prompt: &str) -> Result<TokenizedPrompt> {
        let cleaned = clean_prompt(prompt);
        let mut tokens = Vec::with_capacity(self.max_len);
        tokens.push(self.bos_id);
        tokens.extend(encode_plain(&self.tokenizer, &cleaned)?);
        tokens.extend_from_slice(&self.newline_ids);
        let num_tokens = tokens.len();
        let truncated = num_tokens > self.max_len;
        if truncated {
            log::warn!(
                "Token length ({num_tokens}) exceeds max length ({}), truncating",
                self.max_len
            );
        }
        tokens.resize(self.max_len, 0);
        let mask = (0..self.max_len).map(|i| i < num_tokens).collect();
        Ok(TokenizedPrompt {
            tokens,
            mask,
            num_tokens,
            truncated,
        })
    }
}

/// Encodes without the post-processor's special tokens (sentencepiece `encode` without
/// `add_bos`).
fn encode_plain(tokenizer: &tokenizers::Tokenizer, text: &str) -> Result<Vec<u32>> {
    let encoding = tokenizer
        .encode(text, false)
        .map_err(|e| Error::Input(format!("cannot tokenize {text:?}: {e}")))?;
    Ok(encoding.get_ids().to_vec())
}

// ---------------------------------------------------------------------------------------------
// Images
// ---------------------------------------------------------------------------------------------

/// pi0's camera slots, in the order the model consumes them (`IMAGE_KEYS` in
/// `src/openpi/models/model.py`).
pub const IMAGE_KEYS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// pi0's view size, `(height, width)` (`IMAGE_RESOLUTION` in `src/openpi/models/model.py`).
pub const IMAGE_RESOLUTION: (usize, usize) = (224, 224);

/// Where a resized view lands inside the padded canvas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PadGeometry {
    pub resized_height: usize,
    pub resized_width: usize,
    /// Zero rows above the view (the odd row, if any, goes below).
    pub pad_top: usize,
    /// Zero columns left of the view (the odd column, if any, goes right).
    pub pad_left: usize,
}

/// The size and offset openpi's `_resize_with_pad_pil` computes
/// (`packages/openpi-client/src/openpi_client/image_tools.py`), with the same f64 arithmetic:
/// `ratio = max(w / width, h / height)`, sizes `int(h / ratio)`, `int(w / ratio)` (truncated),
/// offsets `int((height - resized_height) / 2)`.
pub fn resize_with_pad_geometry(
    in_height: usize,
    in_width: usize,
    height: usize,
    width: usize,
) -> Result<PadGeometry> {
    if in_height == 0 || in_width == 0 || height == 0 || width == 0 {
        bail_input!("cannot resize {in_height}x{in_width} to {height}x{width}");
    }
    if (in_height, in_width) == (height, width) {
        return Ok(PadGeometry {
            resized_height: height,
            resized_width: width,
            pad_top: 0,
            pad_left: 0,
        });
    }
    let ratio = (in_width as f64 / width as f64).max(in_height as f64 / height as f64);
    // `as usize` truncates toward zero like Python's `int`; the quotients are at most the target.
    let resized_height = ((in_height as f64 / ratio) as usize).min(height);
    let resized_width = ((in_width as f64 / ratio) as usize).min(width);
    if resized_height == 0 || resized_width == 0 {
        bail_input!(
            "a {in_height}x{in_width} image shrinks to {resized_height}x{resized_width} when fitted into {height}x{width}"
        );
    }
    Ok(PadGeometry {
        resized_height,
        resized_width,
        pad_top: (height - resized_height) / 2,
        pad_left: (width - resized_width) / 2,
    })
}

/// One uint8 HWC frame `[H, W, 3]` as an openpi client sends it: [`resize_with_pad`] to n×n,
/// back on the uint8 HWC grid (`image_tools.convert_to_uint8(resize_with_pad(...))`).
pub fn resize_with_pad_u8(frame: &Tensor, n: usize) -> Result<Tensor> {
    let chw = resize_with_pad(frame, n, n)?;
    Ok((chw * 255.0)?
        .round()?
        .to_dtype(DType::U8)?
        .permute((1, 2, 0))?
        .contiguous()?)
}

/// Fits uint8 HWC frames `[..., H, W, 3]` into `height`x`width` without distortion: bilinear
/// resize to [`resize_with_pad_geometry`]'s size, then zero (black) padding around it.
///
/// Mirrors `openpi_client.image_tools.resize_with_pad` (PIL `Image.resize(..., BILINEAR)` on the
/// uint8 image, pasted onto a black canvas), which openpi's `ResizeImages` transform uses. The
/// uint8 resize is [`resize_u8_grid`]: Pillow's two passes, each rounded to 8 bits. Bilinear taps
/// are small-denominator rationals, so some sums are exact ties that Pillow's 22-bit fixed point
/// and the f32 GEMM round apart: about 0.1-1% of pixels differ by one level. Returns f32
/// `[..., 3, height, width]` in [0, 1], on the uint8 grid.
pub fn resize_with_pad(images: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let dims = images.dims();
    if images.dtype() != DType::U8 || dims.len() < 3 || dims[dims.len() - 1] != 3 {
        bail_input!(
            "resize_with_pad expects uint8 HWC frames [..., H, W, 3], got {:?} {dims:?}",
            images.dtype()
        );
    }
    let (h, w) = (dims[dims.len() - 3], dims[dims.len() - 2]);
    let g = resize_with_pad_geometry(h, w, height, width)?;
    let x = to_float_chw(images)?;
    let x = resize_u8_grid(&x, g.resized_height, g.resized_width, Filter::Bilinear)?;
    let x = x.pad_with_zeros(D::Minus2, g.pad_top, height - g.resized_height - g.pad_top)?;
    let x = x.pad_with_zeros(D::Minus1, g.pad_left, width - g.resized_width - g.pad_left)?;
    Ok(x)
}

/// Maps uint8-grid values in [0, 1] to the model's [-1, 1] with `Observation.from_dict`'s f32
/// arithmetic for uint8 images, `u / 255 * 2 - 1` (a true division: candle's `x / 255.0` is a
/// multiply by the reciprocal, one ulp off for some levels).
fn to_signed_unit(x: &Tensor) -> Result<Tensor> {
    let levels = x.affine(255.0, 0.0)?.round()?;
    let denom = Tensor::new(255f32, x.device())?;
    Ok(levels.broadcast_div(&denom)?.affine(2.0, -1.0)?)
}

/// One frame per pi0 camera slot, each an optional uint8 HWC `[H, W, 3]` tensor of any size.
#[derive(Debug, Clone, Default)]
pub struct CameraFrames {
    pub base_0_rgb: Option<Tensor>,
    pub left_wrist_0_rgb: Option<Tensor>,
    pub right_wrist_0_rgb: Option<Tensor>,
}

impl CameraFrames {
    /// The frames in [`IMAGE_KEYS`] order.
    pub fn slots(&self) -> [(&'static str, Option<&Tensor>); 3] {
        [
            (IMAGE_KEYS[0], self.base_0_rgb.as_ref()),
            (IMAGE_KEYS[1], self.left_wrist_0_rgb.as_ref()),
            (IMAGE_KEYS[2], self.right_wrist_0_rgb.as_ref()),
        ]
    }
}

/// The model's image input: views and which of them are real.
#[derive(Debug, Clone)]
pub struct Pi0Images {
    /// f32 `[3 (slots), 3, height, width]` in [-1, 1], slots in [`IMAGE_KEYS`] order.
    pub images: Tensor,
    /// `false` for a slot that had no frame (the model ignores its tokens).
    pub masks: [bool; 3],
}

impl Pi0Images {
    /// π0's inputs for one observation (batch 1): the three slots as cameras `[1, 3, H, W]`
    /// with `[1]` masks, plus the prompt (`[1, L]` tokens and mask) and the state `[1, D]`.
    pub fn to_inputs(
        &self,
        lang_tokens: Tensor,
        lang_masks: Tensor,
        state: Tensor,
    ) -> Result<crate::pi0::Pi0Inputs> {
        let device = self.images.device();
        Ok(crate::pi0::Pi0Inputs {
            images: (0..self.masks.len())
                .map(|i| self.images.narrow(0, i, 1))
                .collect::<candle_core::Result<_>>()?,
            image_masks: self
                .masks
                .iter()
                .map(|&m| Tensor::new(&[m as u8], device))
                .collect::<candle_core::Result<_>>()?,
            lang_tokens,
            lang_masks,
            state,
        })
    }

    /// The masks as u8 `[3]` (1 = real view).
    pub fn mask_tensor(&self, device: &Device) -> Result<Tensor> {
        let m: Vec<u8> = self.masks.iter().map(|&m| m as u8).collect();
        Ok(Tensor::from_vec(m, 3, device)?)
    }
}

/// Builds the three views for pi0 from whatever cameras the robot has.
///
/// Each frame goes through [`resize_with_pad`] to `resolution` and then to [-1, 1]. A missing
/// slot is what openpi's policies feed for pi0 (`src/openpi/policies/libero_policy.py`): a
/// uint8 zeros image, i.e. -1 everywhere after `Observation.from_dict`, with mask `false` (pi0
/// masks padding views; pi0-FAST would keep them `true`). At least one frame is required, and all
/// frames must be on one device.
pub fn preprocess_cameras(frames: &CameraFrames, resolution: (usize, usize)) -> Result<Pi0Images> {
    let (height, width) = resolution;
    let slots = frames.slots();
    let Some(device) = slots
        .iter()
        .find_map(|(_, f)| f.map(|t| t.device().clone()))
    else {
        bail_input!("no camera frame given: pi0 needs at least one of {IMAGE_KEYS:?}");
    };
    let mut views = Vec::with_capacity(3);
    let mut masks = [false; 3];
    for (i, (slot, frame)) in slots.iter().enumerate() {
        let view = match frame {
            Some(frame) => {
                masks[i] = true;
                let prefix = |e: Error| match e {
                    Error::Input(msg) => Error::Input(format!("camera slot `{slot}`: {msg}")),
                    e => e,
                };
                check_frame(slot, frame, &device)?;
                let x = resize_with_pad(frame, height, width).map_err(prefix)?;
                to_signed_unit(&x)?
            }
            None => Tensor::full(-1f32, (3, height, width), &device)?,
        };
        views.push(view);
    }
    Ok(Pi0Images {
        images: Tensor::stack(&views, 0)?,
        masks,
    })
}

fn check_frame(slot: &str, frame: &Tensor, device: &Device) -> Result<()> {
    let dims = frame.dims();
    if frame.dtype() != DType::U8 {
        bail_input!(
            "camera slot `{slot}`: expected a uint8 HWC frame [H, W, 3], got dtype {:?} (shape {dims:?})",
            frame.dtype()
        );
    }
    if dims.len() != 3 || dims[2] != 3 {
        bail_input!(
            "camera slot `{slot}`: expected a uint8 HWC frame [H, W, 3], got shape {dims:?}"
        );
    }
    if dims[0] == 0 || dims[1] == 0 {
        bail_input!("camera slot `{slot}`: empty frame (shape {dims:?})");
    }
    if !frame.device().same_device(device) {
        bail_input!(
            "camera slot `{slot}`: frame is on {:?}, other frames on {device:?}",
            frame.device()
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// State and actions
// ---------------------------------------------------------------------------------------------

/// Stats keys in openpi's `norm_stats.json`.
pub const OPENPI_STATE_KEY: &str = "state";
pub const OPENPI_ACTIONS_KEY: &str = "actions";
/// Stats keys (feature names) in lerobot's normalizer safetensors.
pub const LEROBOT_STATE_KEY: &str = "observation.state";
pub const LEROBOT_ACTION_KEY: &str = "action";

pub use strata_base::OPENPI_EPS;
/// lerobot's default `eps` in `_NormalizationMixin` (`normalize_processor.py`).
pub const LEROBOT_EPS: f64 = 1e-8;

/// Which project wrote the stats; it fixes the epsilon and the exact formulas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatsFormat {
    /// `norm_stats.json` from openpi (`src/openpi/shared/normalize.py`).
    OpenPi,
    /// `*_normalizer_processor.safetensors` from lerobot.
    LeRobot,
}

/// How a feature is mapped to the model's range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// z-score with `mean`/`std` (openpi's default; lerobot's `MEAN_STD`, pi0's choice).
    MeanStd,
    /// `q01`/`q99` to [-1, 1] (openpi's `use_quantiles=True`, used by pi0.5; lerobot's `QUANTILES`).
    Quantiles,
    /// `q10`/`q90` to [-1, 1] (lerobot's `QUANTILE10`; openpi has no such mode).
    Quantile10,
    /// `min`/`max` to [-1, 1] (lerobot's `MIN_MAX`; openpi has no such mode).
    MinMax,
    /// Passed through unchanged (lerobot's `IDENTITY`, its choice for camera images).
    Identity,
}

impl NormMode {
    /// The two stats a mode reads (none for [`NormMode::Identity`]).
    fn stat_names(self) -> Option<[&'static str; 2]> {
        match self {
            NormMode::MeanStd => Some(["mean", "std"]),
            NormMode::Quantiles => Some(["q01", "q99"]),
            NormMode::Quantile10 => Some(["q10", "q90"]),
            NormMode::MinMax => Some(["min", "max"]),
            NormMode::Identity => None,
        }
    }

    /// lerobot's `NormalizationMode` value (`src/lerobot/configs/types.py`) as saved in a
    /// processor's `norm_map`.
    pub fn from_lerobot(name: &str) -> Result<Self> {
        Ok(match name {
            "MEAN_STD" => NormMode::MeanStd,
            "QUANTILES" => NormMode::Quantiles,
            "QUANTILE10" => NormMode::Quantile10,
            "MIN_MAX" => NormMode::MinMax,
            "IDENTITY" => NormMode::Identity,
            other => bail_config!(
                "unknown lerobot normalization mode {other:?} (MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10, IDENTITY)"
            ),
        })
    }
}

/// Per-feature statistics read from an openpi or lerobot file.
#[derive(Debug, Clone)]
pub struct NormStatsFile {
    source: String,
    format: StatsFormat,
    /// lerobot's `eps` (its processor config may set another than [`LEROBOT_EPS`]).
    eps: f64,
    /// feature -> stat name -> values (flattened).
    features: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
}

impl NormStatsFile {
    /// Reads openpi's `norm_stats.json`: `{"norm_stats": {"state": {"mean": [...], "std": [...],
    /// "q01": [...], "q99": [...]}, "actions": {...}}}`, where the quantiles may be `null`
    /// (`NormStats` in `src/openpi/shared/normalize.py`).
    pub fn from_openpi_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_openpi_str(&text, &path.display().to_string())
    }

    /// [`Self::from_openpi_json`] on a string; `source` names it in errors.
    pub fn from_openpi_str(json: &str, source: &str) -> Result<Self> {
        let root: serde_json::Value = serde_json::from_str(json)
            .map_err(|e| Error::Config(format!("{source}: not JSON: {e}")))?;
        let Some(stats) = root.get("norm_stats").and_then(|v| v.as_object()) else {
            bail_config!("{source}: no `norm_stats` object (not an openpi norm_stats.json?)");
        };
        let mut features = BTreeMap::new();
        for (key, feature) in stats {
            let Some(feature) = feature.as_object() else {
                bail_config!("{source}: `norm_stats.{key}` is not an object");
            };
            let mut out = BTreeMap::new();
            for (stat, values) in feature {
                if values.is_null() {
                    continue; // q01/q99 are null when the quantiles were not computed
                }
                let parsed: Option<Vec<f64>> = values
                    .as_array()
                    .and_then(|a| a.iter().map(|v| v.as_f64()).collect());
                let Some(parsed) = parsed else {
                    bail_config!("{source}: `norm_stats.{key}.{stat}` is not a list of numbers");
                };
                out.insert(stat.clone(), parsed);
            }
            features.insert(key.clone(), out);
        }
        Ok(Self {
            source: source.to_string(),
            format: StatsFormat::OpenPi,
            eps: OPENPI_EPS,
            features,
        })
    }

    /// Reads lerobot's normalizer state (`policy_preprocessor_step_*_normalizer_processor.safetensors`
    /// or the postprocessor's unnormalizer file): flat tensors named `{feature}.{stat}`, e.g.
    /// `observation.state.mean`, `action.std` (`_NormalizationMixin.state_dict`). Values of any
    /// dtype are read as f32, as lerobot's `load_state_dict` does.
    pub fn from_lerobot_safetensors(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let source = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: source.clone(),
            source: e,
        })?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| Error::Config(format!("{source}: not a safetensors file: {e}")))?;
        let mut features: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
        for (name, t) in tensors {
            let Some((key, stat)) = name.rsplit_once('.') else {
                bail_config!("{source}: tensor `{name}` is not named `feature.stat`");
            };
            let values: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            features.entry(key.to_string()).or_default().insert(
                stat.to_string(),
                values.into_iter().map(f64::from).collect(),
            );
        }
        Ok(Self {
            source,
            format: StatsFormat::LeRobot,
            eps: LEROBOT_EPS,
            features,
        })
    }

    /// lerobot stats with the `eps` of the processor step that owns them (its saved `config.eps`).
    pub fn with_lerobot_eps(mut self, eps: f64) -> Result<Self> {
        if self.format != StatsFormat::LeRobot {
            bail_config!("{}: only lerobot normalizer stats take an eps", self.source);
        }
        if !(eps.is_finite() && eps >= 0.0) {
            bail_config!("{}: eps {eps} is not a non-negative number", self.source);
        }
        self.eps = eps;
        Ok(self)
    }

    pub fn format(&self) -> StatsFormat {
        self.format
    }

    /// The file the stats came from.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Feature names with stats.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.features.keys().map(String::as_str)
    }

    /// One statistic of one feature; the error names both and the file.
    pub fn stat(&self, key: &str, stat: &str) -> Result<&[f64]> {
        let Some(feature) = self.features.get(key) else {
            let have: Vec<&str> = self.keys().collect();
            bail_config!(
                "stats key `{key}.{stat}` not found in {}: no feature `{key}` (features: {have:?})",
                self.source
            );
        };
        let Some(values) = feature.get(stat) else {
            let have: Vec<&str> = feature.keys().map(String::as_str).collect();
            bail_config!(
                "stats key `{key}.{stat}` not found in {} (`{key}` has {have:?})",
                self.source
            );
        };
        Ok(values)
    }

    /// The normalizer for one feature in one mode, with this file's formulas.
    pub fn normalizer(&self, key: &str, mode: NormMode) -> Result<Normalizer> {
        if self.format == StatsFormat::OpenPi
            && matches!(mode, NormMode::MinMax | NormMode::Quantile10)
        {
            bail_config!(
                "{}: openpi normalizes with mean/std or q01/q99 quantiles, not {mode:?}",
                self.source
            );
        }
        let Some([a, b]) = mode.stat_names() else {
            return Ok(Normalizer::identity(key, &self.source, self.format));
        };
        let lo = self.stat(key, a)?.to_vec();
        let hi = self.stat(key, b)?;
        if lo.len() != hi.len() || lo.is_empty() {
            bail_config!(
                "{}: `{key}` has {} `{a}` and {} `{b}` values",
                self.source,
                lo.len(),
                hi.len()
            );
        }
        // Stats that are not finite as f32 (NaN, or |v| > 3.4e38 such as a std of 1e39) would turn
        // every action into NaN / ±inf: refuse them here, at load (issue 13).
        for (stat, values) in [(a, &lo[..]), (b, hi)] {
            if let Some((i, v)) = values
                .iter()
                .enumerate()
                .find(|(_, v)| v.is_nan() || v.abs() > f32::MAX as f64)
            {
                bail_config!(
                    "{}: `{key}.{stat}[{i}]` = {v:e} is not a finite f32; refusing statistics that \
                     would make the actions non-finite",
                    self.source
                );
            }
        }
        let (den, inv_den): (Vec<f64>, Vec<f64>) = lo
            .iter()
            .zip(hi)
            .map(|(&lo, &hi)| match (self.format, mode) {
                // transforms.py: (x - mean) / (std + 1e-6); x * (std + 1e-6) + mean.
                (StatsFormat::OpenPi, NormMode::MeanStd) => (hi + OPENPI_EPS, hi + OPENPI_EPS),
                // transforms.py: (x - q01) / (q99 - q01 + 1e-6) * 2 - 1, and its inverse.
                (StatsFormat::OpenPi, _) => {
                    let d = hi - lo + OPENPI_EPS;
                    (d, d)
                }
                // normalize_processor.py: (x - mean) / (std + eps), but x * std + mean back.
                (StatsFormat::LeRobot, NormMode::MeanStd) => (hi + self.eps, hi),
                // normalize_processor.py: a zero range becomes eps, both ways.
                (StatsFormat::LeRobot, _) => {
                    let d = if hi - lo == 0.0 { self.eps } else { hi - lo };
                    (d, d)
                }
            })
            .unzip();
        Ok(Normalizer {
            key: key.to_string(),
            source: self.source.clone(),
            format: self.format,
            mode,
            lo,
            den,
            inv_den,
        })
    }
}

/// (Un)normalization of one feature.
///
/// Forward: `(x - lo) / den` for mean/std, `(x - lo) / den * 2 - 1` for the ranges, with `lo` the
/// mean, q01 or min. Computed in f64. Length rules follow upstream: openpi slices the stats to a
/// shorter input when normalizing and pads them (mean 0, std 1; quantiles pass through) for a
/// longer one when unnormalizing (`transforms.py`); lerobot's tensors must match exactly.
#[derive(Debug, Clone)]
pub struct Normalizer {
    key: String,
    source: String,
    format: StatsFormat,
    mode: NormMode,
    lo: Vec<f64>,
    den: Vec<f64>,
    inv_den: Vec<f64>,
}

impl Normalizer {
    /// [`NormMode::Identity`]: values pass unchanged, whatever their length.
    pub fn identity(key: &str, source: &str, format: StatsFormat) -> Self {
        Self {
            key: key.to_string(),
            source: source.to_string(),
            format,
            mode: NormMode::Identity,
            lo: Vec::new(),
            den: Vec::new(),
            inv_den: Vec::new(),
        }
    }

    /// Number of dims the stats cover (0 for [`NormMode::Identity`]).
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    pub fn mode(&self) -> NormMode {
        self.mode
    }

    pub fn format(&self) -> StatsFormat {
        self.format
    }

    fn is_range(&self) -> bool {
        !matches!(self.mode, NormMode::MeanStd | NormMode::Identity)
    }

    /// Length check shared by both directions: openpi accepts `openpi_ok`, lerobot needs the
    /// exact stats width.
    fn check_len(&self, len: usize, openpi_ok: bool) -> Result<()> {
        let ok = match self.format {
            StatsFormat::OpenPi => openpi_ok,
            StatsFormat::LeRobot => len == self.dim(),
        };
        if !ok {
            bail_input!(
                "`{}` has {len} values but the stats in {} cover {}",
                self.key,
                self.source,
                self.dim()
            );
        }
        Ok(())
    }

    /// Normalizes one vector (openpi: `len <= dim`; lerobot: `len == dim`; identity: any).
    pub fn normalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.mode == NormMode::Identity {
            return Ok(x.to_vec());
        }
        self.check_len(x.len(), x.len() <= self.dim())?;
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let n = (v as f64 - self.lo[i]) / self.den[i];
                (if self.is_range() { n * 2.0 - 1.0 } else { n }) as f32
            })
            .collect())
    }

    /// Inverts [`Self::normalize`] on one vector (openpi: `len >= dim`; lerobot: `len == dim`).
    pub fn unnormalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.mode == NormMode::Identity {
            return Ok(x.to_vec());
        }
        self.check_len(x.len(), x.len() >= self.dim())?;
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = v as f64;
                let out = match (self.lo.get(i), self.is_range()) {
                    (Some(&lo), false) => v * self.inv_den[i] + lo,
                    (Some(&lo), true) => (v + 1.0) / 2.0 * self.inv_den[i] + lo,
                    // openpi pads the stats: mean 0, std 1 (z-score); quantiles pass through.
                    (None, false) => v * (1.0 + OPENPI_EPS),
                    (None, true) => v,
                };
                out as f32
            })
            .collect())
    }
}

/// Zero-pads a vector to `dim` (openpi `pad_to_dim`, `PadStatesAndActions`; lerobot pi0
/// `pad_vector`). A longer vector is an error: it would not fit the model's projection.
pub fn pad_to_dim(x: &[f32], dim: usize) -> Result<Vec<f32>> {
    if x.len() > dim {
        bail_input!(
            "state has {} dims but the model takes at most {dim}",
            x.len()
        );
    }
    let mut out = x.to_vec();
    out.resize(dim, 0.0);
    Ok(out)
}

/// The state going in and the actions coming out of pi0.
#[derive(Debug, Clone)]
pub struct StateActionProcessor {
    state: Normalizer,
    actions: Normalizer,
    max_state_dim: usize,
    action_dim: usize,
    /// Actions the model predicts relative to the state (see [`DeltaActions`]).
    delta: Option<DeltaActions>,
    /// Per-dim (low, high) the raw state is clipped to before normalizing (what training did).
    state_clip: Option<(Vec<f32>, Vec<f32>)>,
}

impl StateActionProcessor {
    /// `max_state_dim` is the model's state width (32 for pi0, padded with zeros);
    /// `action_dim` is the robot's (e.g. 7 for LIBERO), kept from the model's output.
    pub fn new(
        state: Normalizer,
        actions: Normalizer,
        max_state_dim: usize,
        action_dim: usize,
    ) -> Result<Self> {
        if action_dim == 0 || max_state_dim == 0 {
            bail_config!(
                "state and action dims must be positive, got {max_state_dim} and {action_dim}"
            );
        }
        Ok(Self {
            state,
            actions,
            max_state_dim,
            action_dim,
            delta: None,
            state_clip: None,
        })
    }

    /// Clips the raw state to `[low, high]` per dim before normalizing (a checkpoint whose
    /// [`ProcessingRecord::state_clip`] says training did).
    pub fn with_state_clip(mut self, low: Vec<f32>, high: Vec<f32>) -> Result<Self> {
        if low.len() != high.len()
            || low
                .iter()
                .zip(&high)
                .any(|(l, h)| l.partial_cmp(h).is_none_or(|o| o.is_gt()))
        {
            bail_config!(
                "state clip bounds: {} lows and {} highs, each low ≤ its high required",
                low.len(),
                high.len()
            );
        }
        self.state_clip = Some((low, high));
        Ok(self)
    }

    /// The model predicts `delta` actions: [`Self::robot_actions`] adds the state back
    /// (openpi's `AbsoluteActions` after `Unnormalize`). The mask must fit the robot's actions.
    pub fn with_delta_actions(mut self, delta: Option<DeltaActions>) -> Result<Self> {
        if let Some(d) = &delta {
            if d.mask().len() > self.action_dim {
                bail_config!(
                    "the delta-action mask covers {} dims but the robot has {} action dims",
                    d.mask().len(),
                    self.action_dim
                );
            }
        }
        self.delta = delta.filter(|d| !d.is_noop());
        Ok(self)
    }

    pub fn delta_actions(&self) -> Option<&DeltaActions> {
        self.delta.as_ref()
    }

    /// Takes the state and action normalizers from a stats file under its format's standard
    /// names ([`OPENPI_STATE_KEY`]/[`OPENPI_ACTIONS_KEY`] or [`LEROBOT_STATE_KEY`]/
    /// [`LEROBOT_ACTION_KEY`]).
    pub fn from_stats(
        stats: &NormStatsFile,
        mode: NormMode,
        max_state_dim: usize,
        action_dim: usize,
    ) -> Result<Self> {
        let (s, a) = match stats.format() {
            StatsFormat::OpenPi => (OPENPI_STATE_KEY, OPENPI_ACTIONS_KEY),
            StatsFormat::LeRobot => (LEROBOT_STATE_KEY, LEROBOT_ACTION_KEY),
        };
        Self::new(
            stats.normalizer(s, mode)?,
            stats.normalizer(a, mode)?,
            max_state_dim,
            action_dim,
        )
    }

    pub fn max_state_dim(&self) -> usize {
        self.max_state_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Normalizes the robot state, then zero-pads it to `max_state_dim` (openpi: `Normalize`
    /// before `PadStatesAndActions`; lerobot: the preprocessor before the model's `pad_vector`).
    pub fn prepare_state(&self, state: &[f32]) -> Result<Vec<f32>> {
        if state.len() > self.max_state_dim {
            bail_input!(
                "state has {} dims but the model takes at most {}",
                state.len(),
                self.max_state_dim
            );
        }
        let clipped;
        let state = match &self.state_clip {
            Some((lo, hi)) => {
                if state.len() > lo.len() {
                    bail_input!(
                        "state has {} dims but the clip bounds cover {}",
                        state.len(),
                        lo.len()
                    );
                }
                clipped = state
                    .iter()
                    .zip(lo.iter().zip(hi))
                    .map(|(&v, (&l, &h))| v.clamp(l, h))
                    .collect::<Vec<f32>>();
                &clipped[..]
            }
            None => state,
        };
        pad_to_dim(&self.state.normalize(state)?, self.max_state_dim)
    }

    /// Turns model actions `[..., model_action_dim]` into robot actions `[..., action_dim]`
    /// (f32, same device): unnormalized, then cut to `action_dim`.
    ///
    /// openpi unnormalizes the padded vector, then cuts (`Unnormalize`, then e.g. `LiberoOutputs`);
    /// lerobot cuts in the model, then unnormalizes. The maps are elementwise, so the two orders
    /// give the same values; each format keeps its own order for its length rules.
    pub fn postprocess_actions(&self, actions: &Tensor) -> Result<Tensor> {
        let dims = actions.dims().to_vec();
        let Some(&d) = dims.last() else {
            bail_input!("actions must have at least one dim, got a scalar");
        };
        if d < self.action_dim {
            bail_input!(
                "model actions have {d} dims, fewer than the robot's {}",
                self.action_dim
            );
        }
        let flat: Vec<f32> = actions.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let mut out = Vec::with_capacity(flat.len() / d * self.action_dim);
        for row in flat.chunks(d) {
            match self.actions.format() {
                StatsFormat::OpenPi => {
                    let full = self.actions.unnormalize(row)?;
                    out.extend_from_slice(&full[..self.action_dim]);
                }
                StatsFormat::LeRobot => {
                    out.extend(self.actions.unnormalize(&row[..self.action_dim])?);
                }
            }
        }
        let mut shape = dims;
        *shape.last_mut().unwrap() = self.action_dim;
        Ok(Tensor::from_vec(out, shape, actions.device())?)
    }

    /// What the robot executes: [`Self::postprocess_actions`], then, for a delta-action model,
    /// the raw (unnormalized) `state` of the observation added back ([`DeltaActions::to_absolute`]).
    pub fn robot_actions(&self, actions: &Tensor, state: &[f32]) -> Result<Tensor> {
        let out = self.postprocess_actions(actions)?;
        let Some(delta) = &self.delta else {
            return Ok(out);
        };
        let shape = out.dims().to_vec();
        let mut flat: Vec<f32> = out.flatten_all()?.to_vec1()?;
        delta.to_absolute(&mut flat, self.action_dim, state)?;
        Ok(Tensor::from_vec(flat, shape, out.device())?)
    }
}

// ---------------------------------------------------------------------------------------------
// Delta actions
// ---------------------------------------------------------------------------------------------

/// Actions stored relative to the current state on some dims: openpi's `DeltaActions` /
/// `AbsoluteActions` (`src/openpi/transforms.py`; `pi0_libero` uses `make_bool_mask(6, -1)`
/// under `extra_delta_transform=True`) and lerobot's `RelativeActionsProcessorStep` /
/// `AbsoluteActionsProcessorStep` (`src/lerobot/processor/relative_action_processor.py`).
///
/// The mask may be shorter than the action; dim `i < mask.len()` with `mask[i]` is
/// `action[i] - state[i]` in delta space. Both upstreams use the raw state (before
/// normalization) and apply the delta before normalizing targets and after unnormalizing
/// outputs; training and serving here share this one type so they cannot disagree.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeltaActions {
    mask: Vec<bool>,
}

impl DeltaActions {
    /// Delta on the first `n` dims (openpi `make_bool_mask(n)`; the rest stay absolute).
    pub fn first(n: usize) -> Self {
        Self {
            mask: vec![true; n],
        }
    }

    pub fn from_mask(mask: Vec<bool>) -> Self {
        Self { mask }
    }

    pub fn mask(&self) -> &[bool] {
        &self.mask
    }

    /// The action dims that are relative to the state.
    pub fn indices(&self) -> Vec<usize> {
        (0..self.mask.len()).filter(|&i| self.mask[i]).collect()
    }

    /// No dim is relative: the transform changes nothing.
    pub fn is_noop(&self) -> bool {
        !self.mask.contains(&true)
    }

    /// Checks rows of `action_dim` against the mask and the state.
    fn check(&self, actions: &[f32], action_dim: usize, state: &[f32]) -> Result<()> {
        let dims = self.mask.len();
        if action_dim < dims || !actions.len().is_multiple_of(action_dim.max(1)) {
            bail_input!(
                "delta actions: the mask covers {dims} dims but actions have {action_dim} ({} values)",
                actions.len()
            );
        }
        if state.len() < dims {
            bail_input!(
                "delta actions: the mask covers {dims} action dims but the state has only {} values",
                state.len()
            );
        }
        Ok(())
    }

    fn shift(
        &self,
        actions: &mut [f32],
        action_dim: usize,
        state: &[f32],
        sign: f32,
    ) -> Result<()> {
        self.check(actions, action_dim, state)?;
        for row in actions.chunks_mut(action_dim) {
            for (i, &m) in self.mask.iter().enumerate() {
                if m {
                    row[i] += sign * state[i];
                }
            }
        }
        Ok(())
    }

    /// Absolute → delta on rows of `action_dim` (every row of a chunk relative to the same
    /// state: openpi's `actions[..., :dims] -= state[..., :dims]`).
    pub fn to_delta(&self, actions: &mut [f32], action_dim: usize, state: &[f32]) -> Result<()> {
        self.shift(actions, action_dim, state, -1.0)
    }

    /// Delta → absolute: the inverse of [`Self::to_delta`].
    pub fn to_absolute(&self, actions: &mut [f32], action_dim: usize, state: &[f32]) -> Result<()> {
        self.shift(actions, action_dim, state, 1.0)
    }
}

/// What a strata-trained checkpoint records about the data pipeline it was trained with, so that
/// serving undoes exactly that ([`PROCESSING_FILE`] in the checkpoint folder).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessingRecord {
    /// Targets were [`DeltaActions::first`] of this many dims (0: absolute actions).
    pub delta_action_dims: usize,
    /// Prompts were tokenized to this many tokens.
    pub max_token_len: usize,
    /// The state was clipped to the training split's q01 / q99 before the z-score (strata's
    /// data pipeline, the paper's "clipped at its training-set 1st and 99th percentiles"), so
    /// serving clips it the same way. Records written before the field existed come from
    /// `strata train`, which always clipped: the default is true.
    #[serde(default = "clipped")]
    pub state_clip: bool,
    /// (height, width) of the training data's camera frames, when all of π0's cameras share
    /// it: a policy sees objects at this scale, so `strata eval libero` renders at it unless
    /// told otherwise, and warns when told otherwise (issue 15: a 128 px dataset evaluated at the
    /// 256 px default is silently out of distribution).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_resolution: Option<[usize; 2]>,
}

fn clipped() -> bool {
    true
}

/// The file a [`ProcessingRecord`] lives in.
pub const PROCESSING_FILE: &str = "strata_processing.json";

impl ProcessingRecord {
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(PROCESSING_FILE);
        let text = serde_json::to_string_pretty(self).expect("json serialises");
        std::fs::write(&path, text).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// The record in `dir`, `None` when the checkpoint has none (openpi, lerobot, `strata
    /// checkpoint init`).
    pub fn read(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(PROCESSING_FILE);
        if !path.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| Error::Config(format!("{}: {e}", path.display())))
    }
}

// ---------------------------------------------------------------------------------------------
// lerobot processor pipelines
// ---------------------------------------------------------------------------------------------

/// The pipelines lerobot saves beside a policy (`PolicyProcessorPipeline.save_pretrained`,
/// `src/lerobot/processor/pipeline.py`): `{"name", "steps": [{"registry_name", "config",
/// "state_file"?}]}`, stateful steps' tensors in `{name}_step_{i}_{registry_name}.safetensors`.
pub const LEROBOT_PREPROCESSOR_FILE: &str = "policy_preprocessor.json";
pub const LEROBOT_POSTPROCESSOR_FILE: &str = "policy_postprocessor.json";

/// Steps of lerobot's π0 pipelines (`src/lerobot/policies/pi0/processor_pi0.py`) that change
/// nothing strata has to redo: key renaming (the robot profile maps keys), batching, device
/// moves, and the newline the PaliGemma prompt format ends with (which [`PromptTokenizer`]
/// adds).
const LEROBOT_PASSIVE_STEPS: [&str; 4] = [
    "rename_observations_processor",
    "to_batch_processor",
    "device_processor",
    "pi0_new_line_processor",
];

/// What a lerobot π0 checkpoint's processor files say about state, actions and prompts.
#[derive(Debug, Clone)]
pub struct LeRobotProcessors {
    /// `observation.state` as the `normalizer_processor` step maps it.
    pub state: Normalizer,
    /// `action` as the `unnormalizer_processor` step maps it back.
    pub actions: Normalizer,
    /// The action width the unnormalizer's `action` feature declares.
    pub action_dim: Option<usize>,
    /// `tokenizer_processor`'s `max_length`.
    pub max_token_len: Option<usize>,
    /// `tokenizer_processor`'s `tokenizer_name` (a Hub id, or a folder saved beside the files).
    pub tokenizer_name: Option<String>,
    /// `relative_actions_processor` when enabled (lerobot's `use_relative_actions`).
    pub delta: Option<DeltaActions>,
}

/// One parsed step: its registry name, config and the stats it owns.
struct LeRobotStep<'a> {
    name: &'a str,
    config: &'a serde_json::Value,
    state_file: Option<&'a str>,
}

fn read_pipeline(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_str(&text)
        .map_err(|e| Error::Config(format!("{}: not JSON: {e}", path.display())))
}

fn pipeline_steps<'a>(root: &'a serde_json::Value, path: &Path) -> Result<Vec<LeRobotStep<'a>>> {
    let Some(steps) = root.get("steps").and_then(|s| s.as_array()) else {
        bail_config!(
            "{}: no `steps` list (not a lerobot processor pipeline?)",
            path.display()
        );
    };
    let null = &serde_json::Value::Null;
    steps
        .iter()
        .enumerate()
        .map(|(i, step)| {
            let Some(name) = step
                .get("registry_name")
                .and_then(|n| n.as_str())
                .or_else(|| step.get("class").and_then(|n| n.as_str()))
            else {
                bail_config!("{} step {i}: no `registry_name`", path.display());
            };
            Ok(LeRobotStep {
                name,
                config: step.get("config").unwrap_or(null),
                state_file: step.get("state_file").and_then(|f| f.as_str()),
            })
        })
        .collect()
}

/// `config.eps` and the stats file of a (un)normalizer step, as a [`NormStatsFile`].
fn step_stats(dir: &Path, pipeline: &Path, step: &LeRobotStep) -> Result<NormStatsFile> {
    let Some(file) = step.state_file else {
        bail_config!(
            "{}: the `{}` step names no `state_file` with its stats",
            pipeline.display(),
            step.name
        );
    };
    let stats = NormStatsFile::from_lerobot_safetensors(dir.join(file))?;
    match step.config.get("eps") {
        None | Some(serde_json::Value::Null) => Ok(stats),
        Some(v) => match v.as_f64() {
            Some(eps) => stats.with_lerobot_eps(eps),
            None => bail_config!(
                "{}: `{}` eps is not a number",
                pipeline.display(),
                step.name
            ),
        },
    }
}

/// The mode a (un)normalizer step applies to `key` (`_NormalizationMixin`): the feature's type
/// looked up in `norm_map` (default `IDENTITY`); observations it does not list, or that
/// `normalize_observation_keys` leaves out, pass unchanged. Actions always use the `ACTION`
/// entry.
fn step_mode(pipeline: &Path, step: &LeRobotStep, key: &str, is_action: bool) -> Result<NormMode> {
    let cfg = step.config;
    let feature_type = if is_action {
        Some("ACTION")
    } else {
        let listed = cfg
            .get("normalize_observation_keys")
            .and_then(|k| k.as_array())
            .is_none_or(|keys| keys.iter().any(|k| k.as_str() == Some(key)));
        cfg.get("features")
            .and_then(|f| f.get(key))
            .filter(|_| listed)
            .and_then(|f| f.get("type"))
            .and_then(|t| t.as_str())
    };
    let Some(feature_type) = feature_type else {
        return Ok(NormMode::Identity);
    };
    match cfg.get("norm_map").and_then(|m| m.get(feature_type)) {
        None => Ok(NormMode::Identity),
        Some(mode) => match mode.as_str() {
            Some(mode) => NormMode::from_lerobot(mode).map_err(|e| {
                Error::Config(format!(
                    "{} `{}` norm_map.{feature_type}: {e}",
                    pipeline.display(),
                    step.name
                ))
            }),
            None => bail_config!(
                "{} `{}`: norm_map.{feature_type} is not a string",
                pipeline.display(),
                step.name
            ),
        },
    }
}

/// lerobot's `RelativeActionsProcessorStep._build_mask`: every action dim is relative unless
/// its name (lower-cased) equals or contains one of `exclude_joints`; without names or
/// exclusions, all are.
fn relative_mask(cfg: &serde_json::Value, action_dim: usize) -> Vec<bool> {
    let strings = |k: &str| -> Option<Vec<String>> {
        cfg.get(k).and_then(|v| v.as_array()).map(|a| {
            a.iter()
                .filter_map(|s| s.as_str())
                .map(str::to_lowercase)
                .collect()
        })
    };
    let exclude: Vec<String> = strings("exclude_joints")
        .unwrap_or_default()
        .into_iter()
        .filter(|s| !s.is_empty())
        .collect();
    let Some(names) = strings("action_names").filter(|_| !exclude.is_empty()) else {
        return vec![true; action_dim];
    };
    let mut mask: Vec<bool> = names
        .iter()
        .take(action_dim)
        .map(|n| !exclude.iter().any(|t| n == t || n.contains(t.as_str())))
        .collect();
    mask.resize(action_dim, true);
    mask
}

impl LeRobotProcessors {
    /// Whether `dir` holds lerobot's processor files.
    pub fn present(dir: &Path) -> bool {
        dir.join(LEROBOT_PREPROCESSOR_FILE).is_file()
    }

    /// Reads `policy_preprocessor.json` and `policy_postprocessor.json` in `dir` and the
    /// normalizer safetensors they name. A step strata does not implement is an error naming
    /// it, so that nothing the checkpoint's pipeline does is silently skipped.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let pre_path = dir.join(LEROBOT_PREPROCESSOR_FILE);
        let post_path = dir.join(LEROBOT_POSTPROCESSOR_FILE);
        let pre_root = read_pipeline(&pre_path)?;
        let post_root = read_pipeline(&post_path)?;
        let pre = pipeline_steps(&pre_root, &pre_path)?;
        let post = pipeline_steps(&post_root, &post_path)?;

        let mut state = None;
        let mut max_token_len = None;
        let mut tokenizer_name = None;
        let mut relative = None;
        for step in &pre {
            match step.name {
                "normalizer_processor" => {
                    let mode = step_mode(&pre_path, step, LEROBOT_STATE_KEY, false)?;
                    let stats = step_stats(dir, &pre_path, step)?;
                    state = Some(stats.normalizer(LEROBOT_STATE_KEY, mode)?);
                }
                "tokenizer_processor" => {
                    if let Some(n) = step.config.get("max_length") {
                        let Some(n) = n.as_u64().filter(|&n| n > 0) else {
                            bail_config!(
                                "{}: tokenizer_processor max_length {n} is not a positive integer",
                                pre_path.display()
                            );
                        };
                        max_token_len = Some(n as usize);
                    }
                    tokenizer_name = step
                        .config
                        .get("tokenizer_name")
                        .and_then(|n| n.as_str())
                        .map(str::to_string);
                }
                "relative_actions_processor" => relative = Some(step.config),
                name if LEROBOT_PASSIVE_STEPS.contains(&name) => {}
                other => bail_config!(
                    "{}: step `{other}` is not one strata implements (π0's pipeline has {:?}, normalizer_processor, tokenizer_processor, relative_actions_processor)",
                    pre_path.display(),
                    LEROBOT_PASSIVE_STEPS
                ),
            }
        }
        let mut actions = None;
        let mut action_dim = None;
        let mut absolute = false;
        for step in &post {
            match step.name {
                "unnormalizer_processor" => {
                    let mode = step_mode(&post_path, step, LEROBOT_ACTION_KEY, true)?;
                    let stats = step_stats(dir, &post_path, step)?;
                    actions = Some(stats.normalizer(LEROBOT_ACTION_KEY, mode)?);
                    action_dim = step
                        .config
                        .get("features")
                        .and_then(|f| f.get(LEROBOT_ACTION_KEY))
                        .and_then(|f| f.get("shape"))
                        .and_then(|s| s.as_array())
                        .and_then(|s| s.first())
                        .and_then(|d| d.as_u64())
                        .map(|d| d as usize);
                }
                "absolute_actions_processor" => {
                    absolute = step.config.get("enabled").and_then(|e| e.as_bool()) == Some(true);
                }
                "device_processor" => {}
                other => bail_config!(
                    "{}: step `{other}` is not one strata implements (π0's postprocessor has unnormalizer_processor, absolute_actions_processor, device_processor)",
                    post_path.display()
                ),
            }
        }
        // No (un)normalizer step: lerobot passes the values through.
        let identity = |key: &str, source: &Path| {
            Normalizer::identity(key, &source.display().to_string(), StatsFormat::LeRobot)
        };
        let state = state.unwrap_or_else(|| identity(LEROBOT_STATE_KEY, &pre_path));
        let actions = actions.unwrap_or_else(|| identity(LEROBOT_ACTION_KEY, &post_path));
        // The relative step converts targets in training; its absolute partner undoes it at
        // inference. Served outputs need the latter; a pipeline with one but not the other
        // cannot have been saved by lerobot's π0 factory.
        let relative_on = relative
            .and_then(|c| c.get("enabled"))
            .and_then(|e| e.as_bool())
            == Some(true);
        if relative_on != absolute {
            bail_config!(
                "{} has relative_actions_processor enabled={relative_on} but {} has absolute_actions_processor enabled={absolute}",
                pre_path.display(),
                post_path.display()
            );
        }
        let delta = match (relative_on, relative) {
            (true, Some(cfg)) => {
                let Some(dim) = action_dim.or((actions.dim() > 0).then(|| actions.dim())) else {
                    bail_config!(
                        "{}: relative actions are enabled but no action width is declared (unnormalizer features.action.shape)",
                        post_path.display()
                    );
                };
                Some(DeltaActions::from_mask(relative_mask(cfg, dim)))
            }
            _ => None,
        };
        Ok(Self {
            state,
            actions,
            action_dim,
            max_token_len,
            tokenizer_name,
            delta,
        })
    }
}
