//! The proxy behind `bas proxy`: an OpenPI-compatible WebSocket policy server in front of an
//! upstream OpenPI server. Each observation is forwarded as is; the upstream's `actions` come back calibrated
//! with the observation's `prompt`, so any openpi client works unchanged.
//!
//! Limits (all stated in `--help` and in docs/robustness.md): a new connection must finish its
//! WebSocket handshake (and the `--token` check) within `--handshake-timeout`, at most
//! `--max-handshakes` of them at once (a newer one evicts the oldest), and only then takes one of
//! the `--max-clients` slots (one thread and one upstream connection each; more are answered HTTP
//! 503); frames up to `--max-message-mib` (a larger one is answered with an error text frame and a
//! close frame 1009); the upstream has `--upstream-timeout` to answer an observation (its pings do
//! not extend it), else the client gets an error frame. A client that goes away while its
//! observation is upstream frees its slot at once.
//!
//! A reply is tied to its request by giving each observation an upstream connection of its own,
//! since openpi's protocol has no request id: the observation is sent on a fresh connection, its
//! answer is the first data frame that comes back, and the connection is closed after it, so
//! whatever else the upstream sends (a second answer, an answer after the timeout, a frame nobody
//! asked for) has nowhere to go but the closed connection, and a frame on a connection can only be
//! about that connection's one observation. The next connection is opened on a thread as soon as
//! an observation is sent (its pings answered once it is open, and replaced if it sends a data
//! frame before carrying anything), so its handshake overlaps the upstream's inference. Not chosen:
//! keeping one connection and dropping it when a stray frame is found before an observation: a
//! stray frame that arrives after the next observation was sent cannot be told from its answer,
//! and a second answer sent right after the first does arrive then (seen in the tests). The price:
//! the upstream sees one connection per observation, so a policy server that kept state per
//! connection would keep it per observation (openpi's keeps none but its timing). A closed
//! upstream is reconnected on the next observation (the client gets an error frame for the one
//! that failed, never another observation's actions).

use crate::error::{Result, ServiceError};
use crate::msgpack_numpy::{self as mnp, get};
use crate::openpi::{PolicyServer, kind, retryable};
use bas_core::ActionChunk;
use bas_gate::{Calibrator, Instruction, Mode, Request};
use rmpv::Value;
use std::collections::VecDeque;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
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
    /// Longest wait for the upstream's answer to one observation, seconds (its pings do not
    /// extend it; a policy's first inference can compile for a while). Then the client gets an
    /// error frame and the upstream connection is dropped, so a late answer is never passed on.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = DEFAULT_UPSTREAM_TIMEOUT_S))]
    pub upstream_timeout: f64,
    /// Longest time a new connection has to finish its WebSocket handshake and --token check,
    /// seconds; until then it does not count toward --max-clients.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = DEFAULT_HANDSHAKE_TIMEOUT_S))]
    pub handshake_timeout: f64,
    /// Most connections in their handshake at once; a newer one closes the oldest.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = DEFAULT_MAX_HANDSHAKES))]
    pub max_handshakes: usize,
}

/// `--upstream-timeout`'s default, seconds.
pub const DEFAULT_UPSTREAM_TIMEOUT_S: f64 = 120.0;
/// `--handshake-timeout`'s default, seconds.
pub const DEFAULT_HANDSHAKE_TIMEOUT_S: f64 = 2.0;
/// `--max-handshakes`' default.
pub const DEFAULT_MAX_HANDSHAKES: usize = 8;

/// What every connection shares.
struct Shared {
    cal: Calibrator,
    mode: Mode,
    upstream: PolicyServer,
    info: serde_json::Value,
    token: Option<String>,
    ws_config: WebSocketConfig,
    clients: AtomicUsize,
    max_clients: usize,
    upstream_timeout: Duration,
    handshake_timeout: Duration,
}

/// Serves until the process ends. `info` describes the checkpoint (its `id` and `action_space`
/// go into the metadata frame).
pub fn serve(cfg: ProxyConfig, calibrator: Calibrator, info: serde_json::Value) -> Result<()> {
    bind(cfg, calibrator, info)?.run()
}

/// A proxy listening on its address (`--listen` may name port 0), not yet serving.
pub struct Proxy {
    listener: TcpListener,
    shared: Arc<Shared>,
    max_handshakes: usize,
}

/// Checks every limit, binds `--listen` and tries the upstream once (a failure is only logged:
/// clients get an error frame until it is reachable).
pub fn bind(cfg: ProxyConfig, calibrator: Calibrator, info: serde_json::Value) -> Result<Proxy> {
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
    let seconds = |flag: &str, v: f64, max: f64| {
        if v.is_finite() && v > 0.0 && v <= max {
            Ok(Duration::from_secs_f64(v))
        } else {
            Err(ServiceError::Config(format!(
                "{flag} {v}: expected seconds above 0, at most {max}"
            )))
        }
    };
    let upstream_timeout = seconds("--upstream-timeout", cfg.upstream_timeout, 86_400.0)?;
    let handshake_timeout = seconds("--handshake-timeout", cfg.handshake_timeout, 60.0)?;
    if !(1..=1024).contains(&cfg.max_handshakes) {
        return invalid(format!("--max-handshakes {}: expected 1..=1024", cfg.max_handshakes));
    }
    if cfg.token.as_deref() == Some("") {
        return invalid(
            "--token (or BAS_PROXY_TOKEN) is empty: give a secret or leave it unset".into(),
        );
    }
    let upstream = PolicyServer::parse(&cfg.upstream, "--upstream", "upstream")?;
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
    match upstream.connect(&WebSocketConfig::default(), upstream_timeout) {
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
        max_clients,
        upstream_timeout,
        handshake_timeout,
    });
    tracing::info!(listen = %local, upstream = %shared.upstream, mode = %shared.mode, checkpoint = %shared.info["id"], max_clients, max_handshakes = cfg.max_handshakes, handshake_timeout_s = cfg.handshake_timeout, upstream_timeout_s = cfg.upstream_timeout, auth = shared.token.is_some(), "proxying");
    Ok(Proxy { listener, shared, max_handshakes: cfg.max_handshakes })
}

impl Proxy {
    /// The address clients connect to.
    pub fn local_addr(&self) -> Result<SocketAddr> {
        self.listener
            .local_addr()
            .map_err(|source| ServiceError::Io { what: "the listening address".into(), source })
    }

    /// Serves until the process ends.
    pub fn run(self) -> Result<()> {
        let Proxy { listener, shared, max_handshakes } = self;
        let handshake_timeout = shared.handshake_timeout;
        let handshakes = Arc::new(Handshakes::default());
        {
            let (h, limit) = (handshakes.clone(), handshake_timeout);
            std::thread::Builder::new()
                .name("proxy-handshakes".into())
                .spawn(move || {
                    loop {
                        std::thread::sleep((limit / 4).min(Duration::from_millis(100)));
                        h.close_overdue(limit);
                    }
                })
                .map_err(|source| ServiceError::Io {
                    what: "starting the handshake deadline thread".into(),
                    source,
                })?;
        }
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
            let Some(state) = handshakes.admit(&stream, max_handshakes) else {
                continue;
            };
            let sh = shared.clone();
            let spawned =
                std::thread::Builder::new().name("proxy-client".into()).spawn(move || {
                    let peer = stream.peer_addr().ok();
                    if let Err(e) = connection(stream, &sh, &state) {
                        tracing::info!(?peer, "connection closed: {e}");
                    }
                    // Not finished as a client: out of the handshake set (a no-op once it
                    // was a client).
                    let _ =
                        state.compare_exchange(PENDING, DONE, Ordering::AcqRel, Ordering::Acquire);
                });
            if let Err(e) = spawned {
                tracing::warn!("no thread for a new client: {e}");
            }
        }
    }
}

/// A connection's place in the handshake set: in its handshake, a client, closed by the proxy
/// (over the deadline or evicted), or ended otherwise.
const PENDING: u8 = 0;
const CLIENT: u8 = 1;
const CLOSED: u8 = 2;
const DONE: u8 = 3;

/// The connections still in their handshake (the oldest first): a clone of each socket, to shut it
/// down when it is over `--handshake-timeout` or evicted by a newer one over `--max-handshakes`.
#[derive(Default)]
struct Handshakes {
    pending: Mutex<VecDeque<(TcpStream, Instant, Arc<AtomicU8>)>>,
}

impl Handshakes {
    /// Adds a new connection, closing the oldest pending ones while `max` are pending. None when
    /// the socket cannot be tracked (it is dropped: closed).
    fn admit(&self, stream: &TcpStream, max: usize) -> Option<Arc<AtomicU8>> {
        let clone = match stream.try_clone() {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("refused a connection: {e}");
                return None;
            }
        };
        let state = Arc::new(AtomicU8::new(PENDING));
        let mut q = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        q.retain(|(_, _, s)| s.load(Ordering::Acquire) == PENDING);
        while q.len() >= max {
            let Some((old, _, s)) = q.pop_front() else { break };
            if close(&old, &s) {
                tracing::warn!(
                    "closed a connection still in its handshake: {max} were (--max-handshakes)"
                );
            }
        }
        q.push_back((clone, Instant::now(), state.clone()));
        Some(state)
    }

    /// Closes the connections whose handshake has run over `limit`.
    fn close_overdue(&self, limit: Duration) {
        let mut q = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        q.retain(|(stream, since, s)| {
            if s.load(Ordering::Acquire) != PENDING {
                return false;
            }
            if since.elapsed() < limit {
                return true;
            }
            if close(stream, s) {
                tracing::info!(
                    "closed a connection that did not finish its handshake within {} s (--handshake-timeout)",
                    limit.as_secs_f64()
                );
            }
            false
        });
    }
}

/// Shuts a pending connection down unless it became a client meanwhile; whether it did.
fn close(stream: &TcpStream, state: &AtomicU8) -> bool {
    let won = state.compare_exchange(PENDING, CLOSED, Ordering::AcqRel, Ordering::Acquire).is_ok();
    if won {
        let _ = stream.shutdown(std::net::Shutdown::Both);
    }
    won
}

/// One of the `--max-clients` slots, held by a client's thread.
struct Slot<'a>(&'a Shared);

impl<'a> Slot<'a> {
    /// A free slot, or the HTTP 503 that says there is none.
    fn take(sh: &'a Shared) -> std::result::Result<Slot<'a>, ErrorResponse> {
        if sh.clients.fetch_add(1, Ordering::AcqRel) < sh.max_clients {
            return Ok(Slot(sh));
        }
        sh.clients.fetch_sub(1, Ordering::AcqRel);
        tracing::warn!("refused a client: {} connected (--max-clients)", sh.max_clients);
        Err(http_error(
            tungstenite::http::StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "bas proxy: {} clients are connected, the most it serves (--max-clients)\n",
                sh.max_clients
            ),
        ))
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::AcqRel);
    }
}

fn http_error(status: tungstenite::http::StatusCode, body: String) -> ErrorResponse {
    let mut resp = ErrorResponse::new(Some(body));
    *resp.status_mut() = status;
    resp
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
    Err(http_error(
        tungstenite::http::StatusCode::UNAUTHORIZED,
        "bas proxy: a valid `Authorization: Api-Key TOKEN` header is required (--token)\n".into(),
    ))
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// How often a wait for the upstream's answer looks at its deadline and at whether the client is
/// still there.
const UPSTREAM_POLL: Duration = Duration::from_millis(50);

/// How often an idle client's connection stops waiting to answer the upstream's pings.
const IDLE_POLL: Duration = Duration::from_millis(200);

/// One client, until it closes; the error says why it ended otherwise.
fn connection(stream: TcpStream, sh: &Shared, state: &AtomicU8) -> std::result::Result<(), String> {
    stream.set_nodelay(true).map_err(|e| e.to_string())?;
    // The handshake thread shuts the socket down at --handshake-timeout; this bounds each read.
    stream.set_read_timeout(Some(sh.handshake_timeout)).map_err(|e| e.to_string())?;
    let token = sh.token.as_deref();
    let mut slot = None;
    let mut client = tungstenite::accept_hdr_with_config(
        stream,
        |req: &HttpRequest, resp: HttpResponse| {
            authorize(token, req)?;
            // Authorised: out of the handshake set, then a client if a slot is free.
            if state.compare_exchange(PENDING, CLIENT, Ordering::AcqRel, Ordering::Acquire).is_err()
            {
                return Err(http_error(
                    tungstenite::http::StatusCode::REQUEST_TIMEOUT,
                    "bas proxy: the handshake took too long (--handshake-timeout)\n".into(),
                ));
            }
            slot = Some(Slot::take(sh)?);
            Ok(resp)
        },
        Some(sh.ws_config),
    )
    .map_err(|e| format!("websocket handshake with the client: {e}"))?;
    let _slot = slot;
    let mut up = UpstreamConnection::default();
    // The upstream's metadata, with what the proxy adds. An upstream that is down now still gets
    // the client a metadata frame (openpi's client reads the first frame as msgpack: a text
    // frame there is a TypeError in its constructor), saying so in `upstream_error`; each
    // observation then tries the upstream again and gets an error frame until it answers.
    let mut meta_map = match up.ensure(&sh.upstream, &sh.ws_config, sh.upstream_timeout) {
        Ok(Value::Map(m)) => m,
        Ok(other) => vec![(Value::from("upstream_metadata"), other)],
        Err(e) => {
            tracing::warn!("a client connected while the upstream is unavailable: {e}");
            vec![(Value::from("upstream_error"), Value::from(refusal(e)))]
        }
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
            Err(tungstenite::Error::Io(e)) if retryable(&e) => {
                up.keepalive();
                continue;
            }
            Err(tungstenite::Error::Capacity(e)) => {
                let _ = client.send(Message::text(format!(
                    "bas proxy: {e}; the limit is {} (--max-message-mib)",
                    crate::error::bytes(sh.ws_config.max_message_size.unwrap_or(0))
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
        let reply = match forward(&mut up, sh, &obs, chunk, client.get_ref()) {
            Err(Failure::ClientGone) => {
                return Err("the client went away while its observation was upstream".into());
            }
            Err(Failure::Reply(t)) => Err(t),
            Ok(b) => Ok(b),
        };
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
            Err(e) if retryable(&e) => {}
            Err(_) => return,
        }
    }
}

/// One client's upstream connections: each carries one observation and its answer and is then
/// closed, so a frame on it can only be about that observation; the next one is opened on a thread
/// of its own as soon as an observation is sent, its pings answered until it is used. See the
/// module's docs for why.
#[derive(Default)]
struct UpstreamConnection {
    spare: Spare,
}

/// The next observation's connection.
#[derive(Default)]
enum Spare {
    #[default]
    None,
    Opening(std::thread::JoinHandle<std::result::Result<(WebSocket<TcpStream>, Value), String>>),
    Ready(Box<WebSocket<TcpStream>>),
}

/// Why an observation got no upstream answer.
enum Failure {
    /// An error text frame for the client (already prefixed as a refusal where it is the proxy's).
    Reply(String),
    /// The client closed its connection while waiting: nothing to answer.
    ClientGone,
}

/// Reads what the upstream has sent without waiting: pings are answered, anything else (a data
/// frame nobody asked for, a close, an error) is an error naming it.
fn quiet(ws: &mut WebSocket<TcpStream>) -> std::result::Result<(), String> {
    ws.get_ref().set_nonblocking(true).map_err(|e| e.to_string())?;
    let r = loop {
        match ws.read() {
            Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::Interrupted => {
                continue;
            }
            Ok(m) => break Err(format!("the upstream sent {} nobody asked for", kind(&m))),
            // Nothing more to read: send the queued pongs (a full socket buffer is fine too).
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => {
                break match ws.flush() {
                    Ok(()) => Ok(()),
                    Err(tungstenite::Error::Io(e))
                        if e.kind() == std::io::ErrorKind::WouldBlock =>
                    {
                        Ok(())
                    }
                    Err(e) => Err(format!("writing to the upstream: {e}")),
                };
            }
            Err(e) => break Err(format!("the upstream connection failed: {e}")),
        }
    };
    ws.get_ref().set_nonblocking(false).map_err(|e| e.to_string())?;
    r
}

/// Whether the client has closed its connection (end of stream or an error; data it sent ahead
/// stays unread).
fn client_gone(client: &TcpStream) -> bool {
    if client.set_nonblocking(true).is_err() {
        return true;
    }
    let gone = match client.peek(&mut [0u8; 1]) {
        Ok(0) => true,
        Ok(_) => false,
        Err(e) => e.kind() != std::io::ErrorKind::WouldBlock,
    };
    client.set_nonblocking(false).is_err() || gone
}

impl UpstreamConnection {
    /// Makes sure a connection is ready (waiting for the one being opened, or opening one);
    /// returns the metadata of a connection opened now or on the thread (Nil when one was ready).
    fn ensure(
        &mut self,
        up: &PolicyServer,
        cfg: &WebSocketConfig,
        timeout: Duration,
    ) -> std::result::Result<Value, String> {
        let opened = match std::mem::take(&mut self.spare) {
            Spare::Ready(ws) => {
                self.spare = Spare::Ready(ws);
                return Ok(Value::Nil);
            }
            Spare::Opening(h) => {
                h.join().unwrap_or_else(|_| Err("the thread opening it panicked".into()))
            }
            Spare::None => up.connect(cfg, timeout),
        };
        let (ws, meta) = opened?;
        self.spare = Spare::Ready(Box::new(ws));
        Ok(meta)
    }

    /// Starts opening the next observation's connection on a thread of its own (a failure is
    /// left for that observation to report).
    fn open_next(&mut self, up: &PolicyServer, cfg: &WebSocketConfig, timeout: Duration) {
        if !matches!(self.spare, Spare::None) {
            return;
        }
        let (up, cfg) = (up.clone(), *cfg);
        match std::thread::Builder::new()
            .name("proxy-upstream".into())
            .spawn(move || up.connect(&cfg, timeout))
        {
            Ok(h) => self.spare = Spare::Opening(h),
            Err(e) => tracing::debug!("no thread to open the next upstream connection: {e}"),
        }
    }

    /// Sends one observation on a connection of its own and returns the upstream's answer to it,
    /// within `timeout` (pings answered on the way do not extend it); the connection is closed
    /// after, whatever happened. A spare that sent a data frame before it carried anything is
    /// replaced first. The client going away (`client`) ends the wait.
    fn exchange(
        &mut self,
        up: &PolicyServer,
        cfg: &WebSocketConfig,
        obs: &[u8],
        timeout: Duration,
        client: &TcpStream,
    ) -> std::result::Result<Message, Failure> {
        let reply = |m: String| Failure::Reply(refusal(m));
        let deadline = Instant::now() + timeout;
        // The connection being opened: waited for while the client is there.
        while let Spare::Opening(h) = &self.spare
            && !h.is_finished()
        {
            if client_gone(client) {
                return Err(Failure::ClientGone);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        self.ensure(up, cfg, timeout)
            .map_err(|e| reply(format!("{e} (will retry on the next observation)")))?;
        self.keepalive();
        self.ensure(up, cfg, timeout)
            .map_err(|e| reply(format!("{e} (will retry on the next observation)")))?;
        let Spare::Ready(mut ws) = std::mem::take(&mut self.spare) else {
            return Err(reply("no upstream connection".into()));
        };
        let sent = ws.send(Message::Binary(obs.to_vec().into()));
        self.open_next(up, cfg, timeout);
        let result = sent
            .map_err(|e| reply(format!("sending to the upstream: {e}")))
            .and_then(|()| {
                let mut checked = Instant::now();
                loop {
                    if checked.elapsed() >= UPSTREAM_POLL {
                        if client_gone(client) {
                            break Err(Failure::ClientGone);
                        }
                        checked = Instant::now();
                    }
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        break Err(reply(format!(
                            "the upstream {up} did not answer within {} s (--upstream-timeout); its connection is closed, so a late answer is never passed on",
                            timeout.as_secs_f64()
                        )));
                    }
                    if let Err(e) = ws.get_ref().set_read_timeout(Some(left.min(UPSTREAM_POLL))) {
                        break Err(reply(e.to_string()));
                    }
                    match ws.read() {
                        Ok(m @ (Message::Binary(_) | Message::Text(_))) => break Ok(m),
                        Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
                        Ok(Message::Close(c)) => {
                            break Err(reply(format!(
                                "the upstream closed the connection ({c:?})"
                            )));
                        }
                        Err(tungstenite::Error::Io(e)) if retryable(&e) => {}
                        Err(e) => break Err(reply(format!("reading from the upstream: {e}"))),
                    }
                }
            });
        // Done with: whatever the upstream still sends on it (a second answer, a late one) goes
        // nowhere. A close frame without waiting for the upstream's.
        let _ = ws.get_ref().set_write_timeout(Some(UPSTREAM_POLL));
        let _ = ws.close(None);
        let _ = ws.flush();
        let _ = ws.get_ref().shutdown(std::net::Shutdown::Both);
        result.map_err(|f| match f {
            Failure::Reply(m) => {
                Failure::Reply(format!("{m}; reconnecting on the next observation"))
            }
            gone => gone,
        })
    }

    /// While the client is idle: answer the spare's pings (OpenPI's server pings every 20 s and
    /// drops a connection that does not answer). A data frame or a close drops it.
    fn keepalive(&mut self) {
        if let Spare::Opening(h) = &self.spare
            && h.is_finished()
            && let Spare::Opening(h) = std::mem::take(&mut self.spare)
        {
            match h.join() {
                Ok(Ok((ws, _))) => self.spare = Spare::Ready(Box::new(ws)),
                Ok(Err(e)) => tracing::debug!("the next upstream connection: {e}"),
                Err(_) => {
                    tracing::warn!("the thread opening the next upstream connection panicked")
                }
            }
        }
        if let Spare::Ready(ws) = &mut self.spare
            && let Err(e) = quiet(ws)
        {
            tracing::warn!("{e} before carrying an observation; opening another");
            self.spare = Spare::None;
        }
    }
}

/// One observation: forward, receive, calibrate. Errors become text frames (as OpenPI does).
fn forward(
    up: &mut UpstreamConnection,
    sh: &Shared,
    obs: &[u8],
    chunk: u64,
    client: &TcpStream,
) -> std::result::Result<Vec<u8>, Failure> {
    let t0 = Instant::now();
    let prompt = observation_prompt(obs).map_err(Failure::Reply)?;
    let t1 = Instant::now();
    let resp = match up.exchange(&sh.upstream, &sh.ws_config, obs, sh.upstream_timeout, client)? {
        Message::Binary(b) => b,
        // The upstream's own error, passed on.
        Message::Text(t) => return Err(Failure::Reply(t.to_string())),
        other => {
            return Err(Failure::Reply(refusal(format!("the upstream sent {}", kind(&other)))));
        }
    };
    let t2 = Instant::now();
    let mut v =
        calibrated_response(&resp, &prompt, &sh.cal, sh.mode, chunk).map_err(Failure::Reply)?;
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

fn value_kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "boolean",
        Value::Integer(_) => "integer",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "string",
        Value::Binary(_) => "binary",
        Value::Array(_) => "array",
        Value::Map(_) => "map",
        Value::Ext(..) => "extension",
    }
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
    let mut v = mnp::unpack(resp)
        .map_err(|e| refusal(format!("the upstream's response is not msgpack-numpy ({e})")))?;
    if !matches!(v, Value::Map(_)) {
        return Err(refusal(format!(
            "the upstream's response is a msgpack {}, not a map with `actions`",
            value_kind(&v)
        )));
    }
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
        let u = PolicyServer::parse("ws://127.0.0.1:8000", "--upstream", "upstream").unwrap();
        assert_eq!(u.to_string(), "ws://127.0.0.1:8000/");
        assert_eq!(
            PolicyServer::parse("127.0.0.1:9/policy", "--upstream", "upstream")
                .unwrap()
                .to_string(),
            "ws://127.0.0.1:9/policy"
        );
        let e = PolicyServer::parse("wss://example.org:443", "--upstream", "upstream")
            .unwrap_err()
            .to_string();
        assert!(e.contains("expected ws://HOST:PORT"), "{e}");
        let e = PolicyServer::parse("ws://no-port-here", "--upstream", "upstream")
            .unwrap_err()
            .to_string();
        assert!(e.contains("HOST:PORT"), "{e}");
    }

    #[test]
    fn an_upstream_reply_that_is_not_msgpack_is_reported_as_such() {
        let cal = Calibrator::preserving_only(bas_gate::GateConfig::default()).unwrap();
        let answer = |b: &[u8]| calibrated_response(b, "x", &cal, Mode::Core, 0).unwrap_err();
        let e = answer(b"hello, I am not msgpack");
        assert!(e.contains("the upstream's response is not msgpack-numpy (not msgpack"), "{e}");
        let e = answer(&mnp::pack(&Value::from(7)));
        assert!(e.contains("is a msgpack integer, not a map with `actions`"), "{e}");
        let e = answer(&mnp::pack(&Value::Map(vec![])));
        assert!(e.contains("has no `actions`"), "{e}");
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
