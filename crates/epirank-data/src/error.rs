//! Errors of the data crate. Each names the file concerned and, where there
//! is one, what to do about it.

use std::path::PathBuf;

use thiserror::Error;

/// Result alias of the data crate.
pub type Result<T> = std::result::Result<T, DataError>;

/// Everything that can go wrong while writing or reading a dataset.
#[derive(Debug, Error)]
pub enum DataError {
    /// A file or directory could not be read, written or renamed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON file (possibly gzip-compressed) does not parse as expected.
    #[error("{}: malformed JSON ({source}); regenerate or re-download the file", path.display())]
    Json {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// An image could not be decoded or encoded.
    #[error("{}: {source}", path.display())]
    Image {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// A file parses but its content is not what the format requires.
    #[error("{}: {reason}", path.display())]
    Format {
        /// The file concerned.
        path: PathBuf,
        /// What is wrong, and what to do.
        reason: String,
    },
    /// A camera in an annotation file is invalid.
    #[error("{context}: {source}")]
    Geometry {
        /// File and record concerned.
        context: String,
        /// The underlying error.
        source: epirank_geometry::GeometryError,
    },
    /// A parameter given by the user is out of range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// An output directory exists but was made with other parameters.
    #[error(
        "{} was generated with different parameters\n  existing:  {existing}\n  requested: {requested}\nchoose another --out, or delete the directory to regenerate it",
        dir.display()
    )]
    ParamsMismatch {
        /// The directory concerned.
        dir: PathBuf,
        /// Parameters recorded in the directory, as JSON.
        existing: String,
        /// Parameters of this run, as JSON.
        requested: String,
    },
}

impl DataError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// A format error about `path`.
    pub fn format(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Format {
            path: path.into(),
            reason: reason.into(),
        }
    }
}
