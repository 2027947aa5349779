//! The client side of openpi's policy-server protocol: a WebSocket whose server sends a msgpack
//! metadata frame on connect, then answers each binary msgpack-numpy observation with one binary
//! frame (`actions`, H x D) or, on its own error, a text frame. `bas proxy` opens one connection
//! per observation to its upstream with `PolicyServer`; a remote policy in the simulator keeps one
//! `PolicyConnection` and asks it one observation at a time.

use crate::error::{Result, ServiceError};
use crate::msgpack_numpy as mnp;
use rmpv::Value;
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// How often a wait for an answer wakes to check its deadline (pings answered on the way do not
/// extend it).
const POLL: Duration = Duration::from_millis(50);

/// Where an openpi policy server listens: `ws://HOST:PORT[/PATH]` (or `HOST:PORT`).
#[derive(Clone, Debug)]
pub struct PolicyServer {
    host_port: String,
    path: String,
    /// What the server is to the caller, in messages: "upstream" (the proxy's), "policy server".
    role: &'static str,
}

impl PolicyServer {
    /// Parses and resolves `url`; `flag` names the option it came from in the error, `role` what
    /// the server is to the caller in every later message.
    pub fn parse(url: &str, flag: &str, role: &'static str) -> Result<Self> {
        let bad = |m: String| ServiceError::Config(format!("{flag} `{url}`: {m}"));
        let rest = url
            .strip_prefix("ws://")
            .or_else(|| (!url.contains("://")).then_some(url))
            .ok_or_else(|| {
                bad("expected ws://HOST:PORT (wss is not supported; put bas next to the policy server)".into())
            })?;
        let (host_port, path) = rest.split_once('/').unwrap_or((rest, ""));
        let addrs: Vec<SocketAddr> = host_port
            .to_socket_addrs()
            .map_err(|e| bad(format!("`{host_port}` is not a HOST:PORT that resolves ({e})")))?
            .collect();
        if addrs.is_empty() {
            return Err(bad(format!("`{host_port}` resolves to no address")));
        }
        Ok(Self { host_port: host_port.to_string(), path: format!("/{path}"), role })
    }

    /// A fresh connection and its metadata frame, each step within `timeout`.
    pub fn connect(
        &self,
        cfg: &WebSocketConfig,
        timeout: Duration,
    ) -> std::result::Result<(WebSocket<TcpStream>, Value), String> {
        let addrs: Vec<SocketAddr> = self
            .host_port
            .to_socket_addrs()
            .map_err(|e| format!("resolving the {} {self}: {e}", self.role))?
            .collect();
        let mut last = None;
        let stream = addrs
            .iter()
            .find_map(|a| TcpStream::connect_timeout(a, timeout).map_err(|e| last = Some(e)).ok())
            .ok_or_else(|| {
                let e = last.map_or_else(|| "no address".to_string(), |e| e.to_string());
                format!("connecting to the {} {self}: {e}", self.role)
            })?;
        stream.set_nodelay(true).map_err(|e| e.to_string())?;
        stream.set_read_timeout(Some(timeout)).map_err(|e| e.to_string())?;
        stream.set_write_timeout(Some(timeout)).map_err(|e| e.to_string())?;
        let (mut ws, _) = tungstenite::client::client_with_config(
            format!("ws://{}{}", self.host_port, self.path),
            stream,
            Some(*cfg),
        )
        .map_err(|e| format!("websocket handshake with the {} {self}: {e}", self.role))?;
        let meta = match ws.read() {
            Ok(Message::Binary(b)) => {
                mnp::unpack(&b).map_err(|e| format!("the {}'s metadata frame: {e}", self.role))?
            }
            Ok(other) => {
                return Err(format!(
                    "the {} {self} sent {} instead of its metadata frame",
                    self.role,
                    kind(&other)
                ));
            }
            Err(e) => return Err(format!("reading the {}'s metadata frame: {e}", self.role)),
        };
        Ok((ws, meta))
    }
}

impl std::fmt::Display for PolicyServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ws://{}{}", self.host_port, self.path)
    }
}

/// What a frame is, for errors.
pub fn kind(m: &Message) -> &'static str {
    match m {
        Message::Text(_) => "a text frame",
        Message::Binary(_) => "a binary frame",
        Message::Ping(_) => "a ping",
        Message::Pong(_) => "a pong",
        Message::Close(_) => "a close frame",
        Message::Frame(_) => "a raw frame",
    }
}

/// Whether a read that failed with `e` is to be tried again: interrupted by a signal, or the poll
/// timeout of a socket read (WouldBlock / TimedOut) that the caller's own deadline governs.
pub fn retryable(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::{Interrupted, TimedOut, WouldBlock};
    matches!(e.kind(), Interrupted | WouldBlock | TimedOut)
}

/// One open connection to an openpi policy server, asked one observation at a time.
pub struct PolicyConnection {
    server: PolicyServer,
    ws: WebSocket<TcpStream>,
    /// The server's metadata frame.
    pub metadata: Value,
    timeout: Duration,
}

impl std::fmt::Debug for PolicyConnection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PolicyConnection({})", self.server)
    }
}

/// The policy server's answers and failures, each naming the server.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("{0}")]
    Connect(String),
    /// The server's own error (its text frame, e.g. a Python traceback), passed on.
    #[error("the policy server {server} failed: {message}")]
    Server { server: String, message: String },
    #[error("the policy server {server} did not answer within {secs} s")]
    Timeout { server: String, secs: f64 },
    #[error("the policy server {server}: {message}")]
    Protocol { server: String, message: String },
}

impl PolicyConnection {
    /// Connects to `url` (`flag` names the option it came from); `timeout` bounds the connect,
    /// the handshake and then each answer.
    pub fn open(url: &str, flag: &str, timeout: Duration) -> Result<Self> {
        if timeout.is_zero() {
            return Err(ServiceError::Config(format!(
                "{flag}: the policy timeout must be above 0 s"
            )));
        }
        let server = PolicyServer::parse(url, flag, "policy server")?;
        let (ws, metadata) =
            server.connect(&WebSocketConfig::default(), timeout).map_err(ServiceError::Config)?;
        Ok(Self { server, ws, metadata, timeout })
    }

    /// Sends one observation and returns the server's answer (a msgpack map), within the
    /// connection's timeout. After a failure the connection is not to be used again: the answer
    /// to this observation may still come.
    pub fn infer(&mut self, observation: &Value) -> std::result::Result<Value, PolicyError> {
        let server = || self.server.to_string();
        let protocol = |message: String| PolicyError::Protocol { server: server(), message };
        self.ws
            .send(Message::Binary(mnp::pack(observation).into()))
            .map_err(|e| protocol(format!("sending the observation: {e}")))?;
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(PolicyError::Timeout {
                    server: server(),
                    secs: self.timeout.as_secs_f64(),
                });
            }
            self.ws
                .get_ref()
                .set_read_timeout(Some(left.min(POLL)))
                .map_err(|e| protocol(e.to_string()))?;
            match self.ws.read() {
                Ok(Message::Binary(b)) => {
                    return mnp::unpack(&b).map_err(|e| protocol(format!("its answer: {e}")));
                }
                Ok(Message::Text(t)) => {
                    return Err(PolicyError::Server { server: server(), message: t.to_string() });
                }
                Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => {}
                Ok(m @ Message::Close(_)) => {
                    return Err(protocol(format!("it sent {} instead of an answer", kind(&m))));
                }
                Err(tungstenite::Error::Io(e)) if retryable(&e) => {}
                Err(e) => return Err(protocol(format!("reading its answer: {e}"))),
            }
        }
    }
}
