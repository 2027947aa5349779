//! The one error type of bas-core. Every message names what was wrong and what was expected.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("action has {got} values, expected {expected} ({what})")]
    Dimension { what: String, expected: usize, got: usize },

    #[error("{what}: value {index} is {value}, expected a finite number")]
    NonFinite { what: String, index: usize, value: f32 },

    #[error("instruction features have {got} dims, expected {expected} (encoder {encoder})")]
    FeatureDim { encoder: String, expected: usize, got: usize },

    #[error("record {record} ({index}): field `{field}`: {message}")]
    Record { record: String, index: usize, field: String, message: String },

    #[error("records: {0}")]
    Records(String),

    #[error("unknown {kind} `{got}`, expected one of: {expected}")]
    Unknown { kind: &'static str, got: String, expected: String },

    /// Options read from outside (`bas_py.train`'s keywords) that are not what they must be.
    #[error("{0}")]
    Options(String),

    #[error("checkpoint {what} mismatch: checkpoint has `{checkpoint}`, request has `{request}`")]
    Mismatch { what: &'static str, checkpoint: String, request: String },

    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },

    #[error("invalid configuration: {0}")]
    Config(String),

    #[error("encoder {encoder}: {message}")]
    Encoder { encoder: String, message: String },

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

pub type Result<T> = std::result::Result<T, CoreError>;

impl CoreError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        CoreError::Io { path: path.into(), source }
    }
    pub(crate) fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        CoreError::Checkpoint { path: path.into(), message: message.into() }
    }
}
