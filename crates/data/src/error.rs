use std::path::{Path, PathBuf};

/// Every error names the file, key or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A dataset file that does not follow the LeRobot layout (which file, which key, what).
    #[error("dataset format: {0}")]
    Format(String),
    /// A video that cannot be opened or decoded.
    #[error("video: {0}")]
    Video(String),
    /// A bad argument (an episode or frame out of range, an empty split, bad weights).
    #[error("invalid input: {0}")]
    Input(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An [`Error::Io`] naming the file: `{path}: {source}`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// A [`Error::Format`] naming the file at fault: `{path}: {what}`.
    pub fn format(path: impl AsRef<Path>, what: impl std::fmt::Display) -> Self {
        Error::Format(format!("{}: {what}", path.as_ref().display()))
    }
}
