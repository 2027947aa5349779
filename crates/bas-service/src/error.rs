//! The one error type of bas-service.

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// No server answers (not started, restarting, or gone) within the timeout.
    #[error("calibration service unavailable: {0}")]
    Unavailable(String),

    #[error("timed out after {ms} ms waiting for the response to request {request_id}")]
    Timeout { request_id: u64, ms: u128 },

    /// The server answered with an error status.
    #[error("server refused the request ({status_name}, status {status}): {message}")]
    Refused { status: u16, status_name: &'static str, message: String },

    #[error("refused: {0}")]
    Limit(String),

    #[error("invalid request: {0}")]
    Invalid(String),

    /// A setting that cannot work (named, with what was expected).
    #[error("{0}")]
    Config(String),

    #[error("shared memory transport: {0}")]
    Ipc(String),

    #[error("websocket transport: {0}")]
    WebSocket(String),

    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },

    #[error(transparent)]
    Gate(#[from] bas_gate::GateError),

    #[error(transparent)]
    Core(#[from] bas_core::CoreError),
}

pub type Result<T> = std::result::Result<T, ServiceError>;
