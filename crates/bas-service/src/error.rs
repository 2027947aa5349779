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

    /// An iceoryx2 operation failed; its own error is the source.
    #[error("shared memory transport: {what}")]
    Ipc {
        what: std::borrow::Cow<'static, str>,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },

    /// The server's answer does not fit the request (a bug or a mismatched server).
    #[error("the server's response: {0}")]
    Response(String),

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

impl ServiceError {
    /// An iceoryx2 failure while doing `what`, its error kept as the source (a `&'static str`
    /// costs no allocation on the request path).
    pub(crate) fn ipc<E: std::error::Error + Send + Sync + 'static>(
        what: impl Into<std::borrow::Cow<'static, str>>,
    ) -> impl FnOnce(E) -> ServiceError {
        let what = what.into();
        move |e| ServiceError::Ipc { what, source: Box::new(e) }
    }
}
