//! OFT's prompt (`experiments/robot/openvla_utils.py` `get_vla_action`):
//! `In: What action should the robot take to {task.lower()}?\nOut:`, tokenized by the Llama-2
//! tokenizer with its BOS (`add_bos_token`), as `predict_action` takes it.

use std::path::Path;

use super::config::tokens;
use crate::error::bail_input;
use crate::{Error, Result};

/// The tokenizer of an OFT checkpoint (`tokenizer.json`) and the prompt template.
pub struct OftPromptTokenizer {
    tokenizer: tokenizers::Tokenizer,
}

impl OftPromptTokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        let tokenizer = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        Ok(Self { tokenizer })
    }

    /// The prompt text for a task instruction.
    pub fn prompt(task: &str) -> String {
        format!(
            "In: What action should the robot take to {}?\nOut:",
            task.to_lowercase()
        )
    }

    /// `[BOS, tokens of the prompt…]` (a BOS the tokenizer's own template adds is not
    /// doubled).
    pub fn ids(&self, task: &str) -> Result<Vec<u32>> {
        if task.trim().is_empty() {
            bail_input!("the task instruction is empty");
        }
        let enc = self
            .tokenizer
            .encode(Self::prompt(task), false)
            .map_err(|e| Error::Input(format!("tokenizing the prompt: {e}")))?;
        let mut ids = vec![tokens::BOS];
        ids.extend(
            enc.get_ids()
                .iter()
                .copied()
                .skip_while(|&t| t == tokens::BOS),
        );
        Ok(ids)
    }
}
