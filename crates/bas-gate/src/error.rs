//! The one error type of bas-gate.

#[derive(Debug, thiserror::Error)]
pub enum GateError {
    #[error(transparent)]
    Core(#[from] bas_core::CoreError),

    #[error("image: {0}")]
    Image(String),

    #[error("mode {mode} needs {what}")]
    MissingInput { mode: &'static str, what: &'static str },

    #[error("{what}: expected {expected}, got {got}")]
    Shape { what: String, expected: String, got: String },

    #[error("{what}: value {index} is {value}, expected a finite number")]
    NonFinite { what: String, index: usize, value: f32 },

    #[error(
        "unknown mode `{0}`, expected one of: frozen, core, random, random_per_row, pres, full"
    )]
    UnknownMode(String),

    #[error("invalid gate configuration: {0}")]
    Config(String),

    #[error(
        "mode {0} cannot calibrate records offline: expected frozen, core or random (pres and full need images and a carrier)"
    )]
    OfflineMode(crate::Mode),

    /// A failure while calibrating one record of a set, naming the record.
    #[error("record {record}: {source}")]
    Record { record: String, source: Box<GateError> },
}

pub type Result<T> = std::result::Result<T, GateError>;

pub(crate) fn check_finite(what: &str, xs: &[f32]) -> Result<()> {
    match xs.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(GateError::NonFinite { what: what.into(), index, value: xs[index] }),
        None => Ok(()),
    }
}
