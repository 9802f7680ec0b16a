//! Prompt tokens: openpi's `PaligemmaTokenizer.tokenize` for pi0 (`src/openpi/models/tokenizer.py`).

use std::path::Path;

use candle_core::{Device, Tensor};

use crate::error::bail_config;
use crate::{Error, Result};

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
