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

/// openpi's epsilon in `Normalize`/`Unnormalize` (`src/openpi/transforms.py`).
pub const OPENPI_EPS: f64 = 1e-6;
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
    /// `min`/`max` to [-1, 1] (lerobot's `MIN_MAX`; openpi has no such mode).
    MinMax,
}

impl NormMode {
    fn stat_names(self) -> [&'static str; 2] {
        match self {
            NormMode::MeanStd => ["mean", "std"],
            NormMode::Quantiles => ["q01", "q99"],
            NormMode::MinMax => ["min", "max"],
        }
    }
}

/// Per-feature statistics read from an openpi or lerobot file.
#[derive(Debug, Clone)]
pub struct NormStatsFile {
    source: String,
    format: StatsFormat,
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
            features,
        })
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
        if self.format == StatsFormat::OpenPi && mode == NormMode::MinMax {
            bail_config!(
                "{}: openpi normalizes with mean/std or quantiles, not min/max",
                self.source
            );
        }
        let [a, b] = mode.stat_names();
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
                (StatsFormat::LeRobot, NormMode::MeanStd) => (hi + LEROBOT_EPS, hi),
                // normalize_processor.py: a zero range becomes eps, both ways.
                (StatsFormat::LeRobot, _) => {
                    let d = if hi - lo == 0.0 { LEROBOT_EPS } else { hi - lo };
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
    /// Number of dims the stats cover.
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
        self.mode != NormMode::MeanStd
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

    /// Normalizes one vector (openpi: `len <= dim`; lerobot: `len == dim`).
    pub fn normalize(&self, x: &[f32]) -> Result<Vec<f32>> {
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
        })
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
}
