//! Delta actions (openpi's `DeltaActions` / `AbsoluteActions`, lerobot's relative-action steps)
//! and the record of the pipeline a strata checkpoint was trained with.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::bail_input;
use crate::{Error, Result};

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
