//! Model definitions for strata, in the style of candle-transformers: one file per model, a serde
//! `Config` with the official field names, modules built from a scoped [`candle_nn::VarBuilder`],
//! and a plain `forward`.
//!
//! - [`vggt`]: the frozen VGGT aggregator (DINOv2-reg patch embed + alternating frame/global
//!   attention), the source of StrataVLA's geometry memory.
//! - [`checkpoint`]: safetensors checkpoints (single or sharded, memory-mapped) checked against the
//!   exact parameter set a config expects, by official tensor name.
//! - [`image`]: view preprocessing (uint8 HWC / float CHW, PIL-compatible resampling).
//! - [`oft`]: OpenVLA-OFT (Prismatic DINOv2 + SigLIP, Llama-2 with bidirectional attention,
//!   L1 action head), the paper's second base policy.
//! - [`nn`]: the small inference layers the models share.

pub mod checkpoint;
pub mod error;
pub mod image;
pub mod nn;
pub mod oft;
pub mod pi0;
pub mod processing;
pub use strata_base::rng;
pub mod siglip;
pub mod vggt;

pub use error::{Error, Result};
