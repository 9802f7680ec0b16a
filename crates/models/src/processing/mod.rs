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

//! - [`DeltaActions`], [`ProcessingRecord`]: delta actions and what a strata checkpoint records
//!   about its training pipeline; [`LeRobotProcessors`]: lerobot's processor pipeline files.
//!
//! One file per job: `prompt.rs`, `images.rs`, `normalize.rs`, `delta.rs`, `lerobot.rs`.

mod delta;
mod images;
mod lerobot;
mod normalize;
mod prompt;

pub use delta::*;
pub use images::*;
pub use lerobot::*;
pub use normalize::*;
pub use prompt::*;
