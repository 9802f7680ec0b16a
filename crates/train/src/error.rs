//! One error type for training: the model and data crates' errors are wrapped with their
//! sources, files name their path, and the crate's own config / input problems are messages.
//! Every message reads as it did when training returned [`strata_models::Error`].

use std::path::{Path, PathBuf};

use strata_models::checkpoint::CheckpointError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A model-crate failure (input, config, checkpoint, IO, candle), shown as it is.
    #[error(transparent)]
    Model(#[from] strata_models::Error),
    /// A data-crate failure (dataset file, video, sampler, stats), shown as an invalid input.
    #[error("invalid input: {0}")]
    Data(#[from] strata_data::Error),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A file or folder that could not be read, written, renamed or removed.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A JSON file (config, state, episode metadata) that does not parse as what it should be.
    #[error("invalid config: {path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// A value that could not be written as the JSON file `path`.
    #[error("invalid input: {path}: {source}")]
    JsonWrite {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// A line of a JSON-lines file (`metrics.jsonl`) that does not parse (1-based `line`).
    #[error("invalid input: {path} line {line}: {source}")]
    JsonLine {
        path: PathBuf,
        line: usize,
        #[source]
        source: serde_json::Error,
    },
    /// A record that could not be encoded as JSON.
    #[error("invalid input: {0}")]
    JsonEncode(#[source] serde_json::Error),
    /// A training config that is inconsistent or does not fit the model or dataset.
    #[error("invalid config: {0}")]
    Config(String),
    /// An input training cannot take (an empty batch, a state that does not match, …).
    #[error("invalid input: {0}")]
    Input(String),
}

/// A checkpoint that does not hold what the config expects, as the model crate reports it.
impl From<Box<CheckpointError>> for Error {
    fn from(e: Box<CheckpointError>) -> Self {
        Error::Model(e.into())
    }
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An [`Error::Io`] naming the file: `{path}: {source}`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// An [`Error::Json`] for the file `path` that did not parse: `invalid config: {path}: {source}`.
    pub fn json(path: impl AsRef<Path>, source: serde_json::Error) -> Self {
        Error::Json {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json_err() -> serde_json::Error {
        serde_json::from_str::<u32>("{").unwrap_err()
    }

    /// Each message reads as the `strata_models::Error` that training returned before.
    #[test]
    fn messages_read_as_the_model_errors_they_replace() {
        let path = Path::new("/run/x.json");
        let old = |e: strata_models::Error| e.to_string();
        let data = || strata_data::Error::format(path, "no key");
        assert_eq!(
            Error::from(data()).to_string(),
            old(strata_models::Error::Input(data().to_string()))
        );
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        assert_eq!(
            Error::io(path, io()).to_string(),
            old(strata_models::Error::Io {
                path: path.display().to_string(),
                source: io(),
            })
        );
        let e = json_err();
        assert_eq!(
            Error::json(path, json_err()).to_string(),
            old(strata_models::Error::Config(format!(
                "{}: {e}",
                path.display()
            )))
        );
        let write = Error::JsonWrite {
            path: path.into(),
            source: json_err(),
        };
        assert_eq!(
            write.to_string(),
            old(strata_models::Error::Input(format!(
                "{}: {e}",
                path.display()
            )))
        );
        let line = Error::JsonLine {
            path: path.into(),
            line: 3,
            source: json_err(),
        };
        assert_eq!(
            line.to_string(),
            old(strata_models::Error::Input(format!(
                "{} line 3: {e}",
                path.display()
            )))
        );
        assert_eq!(
            Error::JsonEncode(json_err()).to_string(),
            old(strata_models::Error::Input(e.to_string()))
        );
        let model = || strata_models::Error::Config("bad".into());
        assert_eq!(Error::from(model()).to_string(), old(model()));
    }
}
