//! Two-stage StrataVLA training (paper Appendix "Two-Stage Optimization", "Router Warm-up and
//! Weak Supervision"): parameters and stages ([`params`]), AdamW groups and schedules
//! ([`optim`]), the loss ([`forward`]), weak router labels ([`labels`]) and geometry gains
//! ([`gain`]), batches from LeRobot datasets ([`data`]), the loop with checkpoints and exact
//! resume ([`trainer`]), StrataVLA on OpenVLA-OFT with its L1 objective ([`oft`]) and
//! its batches from LeRobot datasets ([`oft_data`]), crash-safe
//! files ([`io`]), and one
//! error type for all of them ([`Error`]).

pub mod checkpointing;
pub mod config;
pub mod data;
pub mod episodes;
pub mod error;
pub mod forward;
pub mod gain;
pub mod io;
pub mod labels;
pub mod learner;
mod memory;
pub mod oft;
pub mod oft_data;
pub mod optim;
pub mod params;
pub mod plot;
pub mod synthetic;
pub mod trainer;

pub use error::{Error, Result};
