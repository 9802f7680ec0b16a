//! One error type for model code: bad user input, bad configs and bad checkpoints are told apart
//! so that callers (CLI, server) can report them clearly.

use crate::checkpoint::CheckpointError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The caller passed an input the model cannot take (wrong shape, dtype, size, values).
    #[error("invalid input: {0}")]
    Input(String),
    /// A config is inconsistent or names something unsupported.
    #[error("invalid config: {0}")]
    Config(String),
    /// A checkpoint does not hold exactly the tensors the config expects.
    #[error(transparent)]
    Checkpoint(#[from] Box<CheckpointError>),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Shorthand for an [`Error::Input`] early return.
macro_rules! bail_input {
    ($($arg:tt)*) => { return Err($crate::Error::Input(format!($($arg)*))) };
}
/// Shorthand for an [`Error::Config`] early return.
macro_rules! bail_config {
    ($($arg:tt)*) => { return Err($crate::Error::Config(format!($($arg)*))) };
}
pub(crate) use {bail_config, bail_input};
