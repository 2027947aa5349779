//! The proxy behind `bas proxy`: an OpenPI-compatible WebSocket policy server in front of an
//! upstream OpenPI server. Each observation is forwarded as is; the upstream's `actions` come back calibrated
//! with the observation's `prompt`, so any openpi client works unchanged.
//!
//! Limits (all stated in `--help`): at most `--max-clients` connections (one thread and one
//! upstream connection each; more are answered HTTP 503), frames up to `--max-message-mib`
//! (a larger one is answered with an error text frame and a close frame 1009), an optional shared
//! secret checked on the handshake. The upstream's pings are answered while the client is idle,
//! and a closed upstream is reconnected on the next observation (the client gets an error frame for
//! the one that failed, never another observation's actions).

use crate::error::{Result, ServiceError};
use crate::msgpack_numpy::{self as mnp, get};
use bas_core::ActionChunk;
use bas_gate::{Calibrator, Instruction, Mode, Request};
use rmpv::Value;
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tungstenite::handshake::server::{
    ErrorResponse, Request as HttpRequest, Response as HttpResponse,
};
use tungstenite::protocol::WebSocketConfig;
use tungstenite::protocol::frame::CloseFrame;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Message, WebSocket};

/// What `bas proxy` was asked to do; every limit is checked by `serve`.
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct ProxyConfig {
    /// The OpenPI policy server to forward to, e.g. ws://127.0.0.1:8000
    #[cfg_attr(feature = "cli", arg(long))]
    pub upstream: String,
    /// Where openpi clients connect, e.g. 127.0.0.1:8001. Beyond loopback, set --token.
    #[cfg_attr(feature = "cli", arg(long, default_value = "127.0.0.1:8001"))]
    pub listen: String,
    /// frozen | core | random (pres and full need the carrier's probe-view action)
    #[cfg_attr(feature = "cli", arg(long, default_value = "core"))]
    pub mode: Mode,
    /// Most clients served at once (each holds a thread and an upstream connection); more are
    /// answered HTTP 503.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 16))]
    pub max_clients: usize,
    /// Largest WebSocket message accepted from a client or the upstream, MiB.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 64))]
    pub max_message_mib: usize,
    /// Shared secret clients must send on the handshake (`Authorization: Api-Key TOKEN`, as
    /// openpi-client's `api_key` does, or `Bearer TOKEN`).
    #[cfg_attr(feature = "cli", arg(long, env = "BAS_PROXY_TOKEN", hide_env_values = true))]
    pub token: Option<String>,
}

/// What every connection shares.
struct Shared {
    cal: Calibrator,
    mode: Mode,
    upstream: Upstream,
    info: serde_json::Value,
    token: Option<String>,
    ws_config: WebSocketConfig,
    clients: AtomicUsize,
}

/// Serves until the process ends. `info` describes the checkpoint (its `id` and `action_space`
/// go into the metadata frame).
pub fn serve(cfg: ProxyConfig, calibrator: Calibrator, info: serde_json::Value) -> Result<()> {
    let invalid = |m: String| Err(ServiceError::Config(m));
    if !matches!(cfg.mode, Mode::Frozen | Mode::Core | Mode::Random | Mode::RandomPerRow) {
        return invalid(format!(
            "bas proxy calibrates with --mode frozen, core, random or random_per_row, not {} (pres and full need the carrier's probe-view action)",
            cfg.mode
        ));
    }
    if cfg.max_clients == 0 {
        return invalid("--max-clients 0: expected at least 1".into());
    }
    if !(1..=1024).contains(&cfg.max_message_mib) {
        return invalid(format!("--max-message-mib {}: expected 1..=1024", cfg.max_message_mib));
    }
    if cfg.token.as_deref() == Some("") {
        return invalid(
            "--token (or BAS_PROXY_TOKEN) is empty: give a secret or leave it unset".into(),
        );
    }
    let upstream = Upstream::parse(&cfg.upstream)?;
    let listener = TcpListener::bind(&cfg.listen).map_err(|source| ServiceError::Io {
        what: format!("listening on {}", cfg.listen),
        source,
    })?;
    let local = listener
        .local_addr()
        .map_err(|source| ServiceError::Io { what: "the listening address".into(), source })?;
    if !local.ip().is_loopback() && cfg.token.is_none() {
        tracing::warn!(listen = %local, "listening beyond loopback without --token: anyone who can reach this port can drive the policy");
    }
    match upstream.connect(&WebSocketConfig::default()) {
        Ok((mut ws, _)) => {
            let _ = ws.close(None);
            let _ = ws.flush();
        }
        Err(e) => {
            tracing::warn!(upstream = %upstream, "the upstream is not reachable now ({e}); clients get an error frame until it is")
        }
    }
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(cfg.max_message_mib << 20))
        .max_frame_size(Some(cfg.max_message_mib << 20));
    let max_clients = cfg.max_clients;
    let shared = Arc::new(Shared {
        cal: calibrator,
        mode: cfg.mode,
        upstream,
        info,
        token: cfg.token,
        ws_config,
        clients: AtomicUsize::new(0),
    });
    tracing::info!(listen = %local, upstream = %shared.upstream, mode = %shared.mode, checkpoint = %shared.info["id"], max_clients, auth = shared.token.is_some(), "proxying");
    let mut backoff = AcceptBackoff::default();
    loop {
        let stream = match listener.accept() {
            Ok((s, _)) => {
                backoff.reset();
                s
            }
            Err(e) => {
                // Out of file descriptors (EMFILE) and the like: wait instead of spinning.
                backoff.failed(&e);
                continue;
            }
        };
        if shared.clients.fetch_add(1, Ordering::AcqRel) >= max_clients {
            shared.clients.fetch_sub(1, Ordering::AcqRel);
            refuse_busy(stream, max_clients);
            continue;
        }
        // The slot is given back when the thread ends, however it ends (a panic included).
        let slot = Slot(shared.clone());
        let spawned = std::thread::Builder::new().name("proxy-client".into()).spawn(move || {
            let peer = stream.peer_addr().ok();
            if let Err(e) = connection(stream, &slot.0) {
                tracing::info!(?peer, "connection closed: {e}");
            }
        });
        if let Err(e) = spawned {
            tracing::warn!("no thread for a new client: {e}");
        }
    }
}

/// One of the `--max-clients` slots, held by a client's thread.
struct Slot(Arc<Shared>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Exponential backoff for a failing accept loop, logging at most once a second.
#[derive(Default)]
struct AcceptBackoff {
    delay: Duration,
    failures: u64,
    logged: Option<Instant>,
}

impl AcceptBackoff {
    fn failed(&mut self, e: &std::io::Error) {
        self.failures += 1;
        if self.logged.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            tracing::warn!(
                failures = self.failures,
                "accept failed: {e}; backing off {} ms",
                self.delay.as_millis()
            );
            self.logged = Some(Instant::now());
        }
        std::thread::sleep(self.delay);
        self.delay = (self.delay * 2).clamp(Duration::from_millis(10), Duration::from_secs(1));
    }

    fn reset(&mut self) {
        self.delay = Duration::ZERO;
        self.failures = 0;
    }
}

/// Over the connection limit: an HTTP 503 instead of the WebSocket handshake. The request is
/// read first (for at most 200 ms, on the accept thread: no thread per refused client), so that
/// closing does not reset the connection before the client has read the answer.
fn refuse_busy(mut stream: TcpStream, max: usize) {
    use std::io::{Read, Write};
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
    let mut request = Vec::new();
    let mut buf = [0u8; 1024];
    while request.len() < 8192 && !request.windows(4).any(|w| w == b"\r\n\r\n") {
        match stream.read(&mut buf) {
            Ok(n) if n > 0 => request.extend_from_slice(&buf[..n]),
            _ => break,
        }
    }
    let body =
        format!("bas proxy: {max} clients are connected, the most it serves (--max-clients)\n");
    let _ = write!(
        stream,
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.shutdown(std::net::Shutdown::Write);
    tracing::warn!("refused a client: {max} connected (--max-clients)");
}

/// Checks the shared secret on the handshake, if one is set.
fn authorize(token: Option<&str>, req: &HttpRequest) -> std::result::Result<(), ErrorResponse> {
    let Some(token) = token else { return Ok(()) };
    let sent = req
        .headers()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Api-Key ").or_else(|| v.strip_prefix("Bearer ")));
    if sent.is_some_and(|s| constant_time_eq(s.as_bytes(), token.as_bytes())) {
        return Ok(());
    }
    let mut resp = ErrorResponse::new(Some(
        "bas proxy: a valid `Authorization: Api-Key TOKEN` header is required (--token)\n".into(),
    ));
    *resp.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
    Err(resp)
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Longest wait for the upstream's answer (a policy's first inference can compile for a while).
const UPSTREAM_TIMEOUT: Duration = Duration::from_secs(120);

/// Longest wait for a client's WebSocket handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// How often an idle client's connection stops waiting to answer the upstream's pings.
const IDLE_POLL: Duration = Duration::from_millis(200);

/// One client, until it closes; the error says why it ended otherwise.
fn connection(stream: TcpStream, sh: &Shared) -> std::result::Result<(), String> {
    stream.set_nodelay(true).map_err(|e| e.to_string())?;
    // A client that never finishes its handshake must not hold a slot for ever.
    stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT)).map_err(|e| e.to_string())?;
    let token = sh.token.as_deref();
    let mut client = tungstenite::accept_hdr_with_config(
        stream,
        |req: &HttpRequest, resp: HttpResponse| authorize(token, req).map(|()| resp),
        Some(sh.ws_config),
    )
    .map_err(|e| format!("websocket handshake with the client: {e}"))?;
    let mut up = UpstreamConnection::default();
    // The upstream's metadata, with what the proxy adds.
    let meta = match up.ensure(&sh.upstream, &sh.ws_config) {
        Ok(m) => m,
        Err(e) => {
            let _ = client.send(Message::text(format!("bas proxy: {e}")));
            let _ = client.close(Some(CloseFrame {
                code: CloseCode::Again,
                reason: "upstream unavailable".into(),
            }));
            let _ = client.flush();
            return Err(e);
        }
    };
    let mut meta_map = match meta {
        Value::Map(m) => m,
        other => vec![(Value::from("upstream_metadata"), other)],
    };
    meta_map.push((Value::from("bas_proxy"), Value::from(serde_json::json!({"mode": sh.mode.as_str(), "checkpoint": sh.info["id"], "action_space": sh.info["action_space"]}).to_string())));
    let ws_err = |e: tungstenite::Error| e.to_string();
    client.send(Message::Binary(mnp::pack(&Value::Map(meta_map)).into())).map_err(ws_err)?;
    client.get_ref().set_read_timeout(Some(IDLE_POLL)).map_err(|e| e.to_string())?;
    let mut chunk = 0u64;
    loop {
        let obs = match client.read() {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Close(_)) => return Ok(()),
            Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
            Ok(Message::Text(_)) => {
                client
                    .send(Message::text("bas proxy: expected a binary msgpack observation"))
                    .map_err(ws_err)?;
                continue;
            }
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                up.keepalive();
                continue;
            }
            Err(tungstenite::Error::Capacity(e)) => {
                let _ = client.send(Message::text(format!(
                    "bas proxy: {e}; the limit is {} bytes (--max-message-mib)",
                    sh.ws_config.max_message_size.unwrap_or(0)
                )));
                let _ = client.close(Some(CloseFrame {
                    code: CloseCode::Size,
                    reason: "message too large".into(),
                }));
                let _ = client.flush();
                drain(client.get_mut());
                return Err(format!("client message too large: {e}"));
            }
            Err(e) => return Err(e.to_string()),
        };
        let reply = forward(&mut up, sh, &obs, chunk);
        chunk += 1;
        client
            .send(match reply {
                Ok(b) => Message::Binary(b.into()),
                Err(t) => Message::text(t),
            })
            .map_err(ws_err)?;
    }
}

/// Reads and discards what the peer still sends (the rest of a refused message) for up to two
/// seconds, so that closing the socket does not reset the connection before the peer has read
/// the error and close frames sent to it.
fn drain(stream: &mut TcpStream) {
    use std::io::Read;
    let deadline = Instant::now() + Duration::from_secs(2);
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let mut sink = [0u8; 64 * 1024];
    while Instant::now() < deadline {
        match stream.read(&mut sink) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return,
        }
    }
}

/// The upstream's address, checked when the proxy starts.
#[derive(Debug)]
struct Upstream {
    host_port: String,
    path: String,
}

impl Upstream {
    fn parse(url: &str) -> Result<Self> {
        let bad = |m: String| ServiceError::Config(format!("--upstream `{url}`: {m}"));
        let rest = url.strip_prefix("ws://").or_else(|| (!url.contains("://")).then_some(url)).ok_or_else(|| bad("expected ws://HOST:PORT (wss is not supported; put the proxy next to the policy server)".into()))?;
        let (host_port, path) = rest.split_once('/').map_or((rest, ""), |(h, p)| (h, p));
        let addrs: Vec<SocketAddr> = host_port
            .to_socket_addrs()
            .map_err(|e| bad(format!("`{host_port}` is not a HOST:PORT that resolves ({e})")))?
            .collect();
        if addrs.is_empty() {
            return Err(bad(format!("`{host_port}` resolves to no address")));
        }
        Ok(Self { host_port: host_port.to_string(), path: format!("/{path}") })
    }

    /// A fresh connection and its metadata frame.
    fn connect(
        &self,
        cfg: &WebSocketConfig,
    ) -> std::result::Result<(WebSocket<TcpStream>, Value), String> {
        let stream = TcpStream::connect(&self.host_port)
            .map_err(|e| format!("connecting to the upstream {self}: {e}"))?;
        stream.set_nodelay(true).map_err(|e| e.to_string())?;
        stream.set_read_timeout(Some(UPSTREAM_TIMEOUT)).map_err(|e| e.to_string())?;
        let (mut ws, _) = tungstenite::client::client_with_config(
            format!("ws://{}{}", self.host_port, self.path),
            stream,
            Some(*cfg),
        )
        .map_err(|e| format!("websocket handshake with the upstream {self}: {e}"))?;
        let meta = match ws.read() {
            Ok(Message::Binary(b)) => {
                mnp::unpack(&b).map_err(|e| format!("the upstream's metadata frame: {e}"))?
            }
            Ok(other) => {
                return Err(format!(
                    "the upstream {self} sent {} instead of its metadata frame",
                    kind(&other)
                ));
            }
            Err(e) => return Err(format!("reading the upstream's metadata frame: {e}")),
        };
        Ok((ws, meta))
    }
}

impl std::fmt::Display for Upstream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ws://{}{}", self.host_port, self.path)
    }
}

fn kind(m: &Message) -> &'static str {
    match m {
        Message::Text(_) => "a text frame",
        Message::Binary(_) => "a binary frame",
        Message::Ping(_) => "a ping",
        Message::Pong(_) => "a pong",
        Message::Close(_) => "a close frame",
        Message::Frame(_) => "a raw frame",
    }
}

/// One client's upstream connection: opened on demand, dropped on any failure, so a reply can
/// never belong to another observation.
#[derive(Default)]
struct UpstreamConnection {
    ws: Option<WebSocket<TcpStream>>,
}

impl UpstreamConnection {
    /// Connects if needed; returns the metadata of a new connection (Nil when already connected).
    fn ensure(
        &mut self,
        up: &Upstream,
        cfg: &WebSocketConfig,
    ) -> std::result::Result<Value, String> {
        if self.ws.is_some() {
            return Ok(Value::Nil);
        }
        let (ws, meta) = up.connect(cfg)?;
        self.ws = Some(ws);
        Ok(meta)
    }

    /// Sends one observation and returns the upstream's answer to it: pings and pongs on the way
    /// are answered and skipped, a close or an error drops the connection.
    fn exchange(
        &mut self,
        up: &Upstream,
        cfg: &WebSocketConfig,
        obs: &[u8],
    ) -> std::result::Result<Message, String> {
        self.ensure(up, cfg).map_err(|e| format!("{e} (will retry on the next observation)"))?;
        let ws = self.ws.as_mut().expect("connected above");
        let result = ws
            .send(Message::Binary(obs.to_vec().into()))
            .map_err(|e| format!("sending to the upstream: {e}"))
            .and_then(|()| {
                loop {
                    match ws.read() {
                        Ok(m @ (Message::Binary(_) | Message::Text(_))) => break Ok(m),
                        Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
                        Ok(Message::Close(c)) => {
                            break Err(format!("the upstream closed the connection ({c:?})"));
                        }
                        Err(e) => break Err(format!("reading from the upstream: {e}")),
                    }
                }
            });
        if result.is_err() {
            self.ws = None;
        }
        result.map_err(|e| format!("{e}; reconnecting on the next observation"))
    }

    /// While the client is idle: answer the upstream's pings (OpenPI's server pings every 20 s and
    /// drops a connection that does not answer). An unsolicited data frame or a close drops it.
    fn keepalive(&mut self) {
        let Some(ws) = self.ws.as_mut() else { return };
        if ws.get_ref().set_nonblocking(true).is_err() {
            self.ws = None;
            return;
        }
        let healthy = loop {
            match ws.read() {
                Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
                Ok(m) => {
                    tracing::warn!(
                        "the upstream sent {} while no observation was pending; reconnecting",
                        kind(&m)
                    );
                    break false;
                }
                // Nothing more to read: send the queued pongs (a full socket buffer is fine too).
                Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    break match ws.flush() {
                        Ok(()) => true,
                        Err(tungstenite::Error::Io(e)) => {
                            e.kind() == std::io::ErrorKind::WouldBlock
                        }
                        Err(_) => false,
                    };
                }
                Err(e) => {
                    tracing::info!("upstream connection lost while idle: {e}");
                    break false;
                }
            }
        };
        if !healthy || ws.get_ref().set_nonblocking(false).is_err() {
            self.ws = None;
        }
    }
}

/// One observation: forward, receive, calibrate. Errors become text frames (as OpenPI does).
fn forward(
    up: &mut UpstreamConnection,
    sh: &Shared,
    obs: &[u8],
    chunk: u64,
) -> std::result::Result<Vec<u8>, String> {
    let t0 = Instant::now();
    let prompt = observation_prompt(obs)?;
    let t1 = Instant::now();
    let resp = match up.exchange(&sh.upstream, &sh.ws_config, obs).map_err(refusal)? {
        Message::Binary(b) => b,
        Message::Text(t) => return Err(t.to_string()), // the upstream's own error, passed on
        other => return Err(refusal(format!("the upstream sent {}", kind(&other)))),
    };
    let t2 = Instant::now();
    let mut v = calibrated_response(&resp, &prompt, &sh.cal, sh.mode, chunk)?;
    let t3 = Instant::now();
    let ms = |a: Instant, b: Instant| Value::F64((b - a).as_secs_f64() * 1e3);
    if let Value::Map(m) = &mut v {
        m.push((
            Value::from("bas_timing"),
            Value::Map(vec![
                (Value::from("proxy_decode"), ms(t0, t1)),
                (Value::from("upstream"), ms(t1, t2)),
                (Value::from("calibration"), ms(t2, t3)),
                (Value::from("end_to_end"), ms(t0, Instant::now())),
            ]),
        ));
    }
    Ok(mnp::pack(&v))
}

fn refusal(m: String) -> String {
    format!("bas proxy: {m}")
}

/// The `prompt` of a client's msgpack-numpy observation: what calibration needs from it.
pub fn observation_prompt(obs: &[u8]) -> std::result::Result<String, String> {
    let observation = mnp::unpack(obs).map_err(refusal)?;
    let prompt = get(&observation, "prompt").and_then(Value::as_str).ok_or_else(|| {
        refusal("the observation has no `prompt` string to calibrate with".into())
    })?;
    if prompt.trim().is_empty() {
        return Err(refusal(
            "the observation's `prompt` is empty: calibration needs the instruction".into(),
        ));
    }
    Ok(prompt.to_string())
}

/// The upstream's msgpack response with its `actions` [H, D] calibrated for `prompt` (in the
/// upstream's dtype) and a `bas_trace` entry added; every other key is passed on as it came.
pub fn calibrated_response(
    resp: &[u8],
    prompt: &str,
    cal: &Calibrator,
    mode: Mode,
    chunk: u64,
) -> std::result::Result<Value, String> {
    let mut v = mnp::unpack(resp).map_err(refusal)?;
    let arr = mnp::as_ndarray(
        get(&v, "actions")
            .ok_or_else(|| refusal("the upstream's response has no `actions`".into()))?,
    )
    .map_err(refusal)?;
    let (h, d) = match arr.shape.as_slice() {
        [h, d] => (*h, *d),
        s => return Err(refusal(format!("`actions` must be [H, D], got shape {s:?}"))),
    };
    let f64_in = arr.dtype == "<f8";
    let base = ActionChunk::new(h, d, arr.to_f32().map_err(refusal)?)
        .map_err(|e| refusal(e.to_string()))?;
    let r = cal
        .calibrate(&Request {
            mode,
            step: 0,
            chunk_index: chunk,
            episode_seed: 0,
            base: base.view(),
            instruction: Some(Instruction::Text(prompt)),
            probe_action: None,
            visual: None,
        })
        .map_err(|e| refusal(e.to_string()))?;
    // Keep the upstream's dtype.
    let actions = if f64_in {
        mnp::ndarray_f64(r.action.as_slice(), &[h, d])
    } else {
        mnp::ndarray_f32(r.action.as_slice(), &[h, d])
    };
    if let Value::Map(m) = &mut v {
        for (k, val) in m.iter_mut() {
            if k.as_str() == Some("actions") || k.as_slice() == Some(b"actions") {
                *val = actions.clone();
            }
        }
        m.push((
            Value::from("bas_trace"),
            Value::Map(vec![
                (Value::from("mode"), Value::from(mode.as_str())),
                (Value::from("residual_norm"), Value::F64(f64::from(r.trace.residual_norm))),
            ]),
        ));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upstream_urls_are_checked_at_start() {
        let u = Upstream::parse("ws://127.0.0.1:8000").unwrap();
        assert_eq!(u.to_string(), "ws://127.0.0.1:8000/");
        assert_eq!(
            Upstream::parse("127.0.0.1:9/policy").unwrap().to_string(),
            "ws://127.0.0.1:9/policy"
        );
        let e = Upstream::parse("wss://example.org:443").unwrap_err().to_string();
        assert!(e.contains("expected ws://HOST:PORT"), "{e}");
        let e = Upstream::parse("ws://no-port-here").unwrap_err().to_string();
        assert!(e.contains("HOST:PORT"), "{e}");
    }

    #[test]
    fn the_token_is_checked_on_the_handshake() {
        let req = |h: Option<&str>| {
            let mut b = HttpRequest::builder().uri("/");
            if let Some(h) = h {
                b = b.header("Authorization", h);
            }
            b.body(()).unwrap()
        };
        assert!(authorize(None, &req(None)).is_ok());
        assert!(authorize(Some("s3cret"), &req(Some("Api-Key s3cret"))).is_ok());
        assert!(authorize(Some("s3cret"), &req(Some("Bearer s3cret"))).is_ok());
        for bad in [None, Some("Api-Key s3cre"), Some("Api-Key s3cret2"), Some("s3cret")] {
            let r = authorize(Some("s3cret"), &req(bad)).unwrap_err();
            assert_eq!(r.status(), tungstenite::http::StatusCode::UNAUTHORIZED, "{bad:?}");
        }
    }
}
