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

/// A size in refusals and limits, short: `16 MiB` when it is a whole number of a unit, `4,097 bytes`
/// below 10 KiB, else `16.0 MiB (16,777,217 bytes)`, so the exact count is never lost.
pub fn bytes(n: usize) -> String {
    fn grouped(n: usize) -> String {
        let s = n.to_string();
        let mut out = String::with_capacity(s.len() + s.len() / 3);
        for (i, c) in s.chars().enumerate() {
            if i > 0 && (s.len() - i).is_multiple_of(3) {
                out.push(',');
            }
            out.push(c);
        }
        out
    }
    let units = [(1usize << 30, "GiB"), (1 << 20, "MiB"), (1 << 10, "KiB")];
    if let Some((u, name)) = units.iter().find(|(u, _)| n >= *u && n.is_multiple_of(*u)) {
        return format!("{} {name}", n / u);
    }
    if n < 10 << 10 {
        return format!("{} bytes", grouped(n));
    }
    let (u, name) = units.iter().find(|(u, _)| n >= *u).expect("n is at least 10 KiB");
    format!("{:.1} {name} ({} bytes)", n as f64 / *u as f64, grouped(n))
}

#[cfg(test)]
mod tests {
    #[test]
    fn sizes_are_short_and_exact() {
        use super::bytes;
        assert_eq!(bytes(16 << 20), "16 MiB");
        assert_eq!(bytes(4096), "4 KiB");
        assert_eq!(bytes(0), "0 bytes");
        assert_eq!(bytes(4097), "4,097 bytes");
        assert_eq!(bytes((16 << 20) + 1), "16.0 MiB (16,777,217 bytes)");
        assert_eq!(bytes(3 << 30), "3 GiB");
        assert_eq!(
            bytes(usize::MAX),
            format!(
                "{:.1} GiB (18,446,744,073,709,551,615 bytes)",
                usize::MAX as f64 / f64::from(1u32 << 30)
            )
        );
    }
}
