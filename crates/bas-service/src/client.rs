//! The Rust client: one request at a time, request ids, timeouts, and reconnection when the
//! server restarts. A request is waited for as long as the server that took it is alive, however
//! long it computes; it is sent again (to the restarted server) only when that server is gone.
//! Responses to older ids are ignored.

use crate::doorbell::Doorbell;
use crate::error::{Result, ServiceError};
use crate::ipc::{self, Rpc, Svc};
use crate::wire::{
    self, RequestHeader, ResponseHeader, WireTrace, kind, mask_kind, section, status,
};
use bas_core::ActionChunk;
use bas_gate::{BoxError, Calibrate, CalibrateResult, ProbeMask, ProbeView, Request};
use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::node::NodeState;
use iceoryx2::port::client::Client as IoxClient;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Longest wait for one answer, reconnection included.
    pub timeout: Duration,
    /// While waiting, how often to check that the server which took the request is still alive;
    /// when it is not (killed, crashed), the request goes to the next server on the service.
    pub liveness_check: Duration,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self { timeout: Duration::from_secs(2), liveness_check: Duration::from_millis(100) }
    }
}

#[derive(Clone, Debug)]
pub struct Calibrated {
    pub action: Vec<f32>,
    pub horizon: usize,
    pub dim: usize,
    pub trace: WireTrace,
}

/// A raw response, for callers that speak the wire format themselves.
#[derive(Clone, Debug)]
pub struct RawResponse {
    pub header: ResponseHeader,
    pub payload: Vec<u8>,
}

struct Connection {
    rpc: Rpc,
    port: IoxClient<Svc, [u8], RequestHeader, [u8], ResponseHeader>,
    /// The server's doorbell, rung after each request (None: not there yet, or this user may not
    /// open it; the server then finds the request within its poll interval). Looked for again
    /// at most every `BELL_RETRY`.
    bell: Option<Doorbell>,
    bell_retry: Instant,
    /// The nodes of the servers this connection's requests reach, read at the first request that
    /// found one (the liveness check asks about exactly these).
    servers: Vec<UniqueNodeId>,
}

pub struct Client {
    node: Node<Svc>,
    service: String,
    opts: ClientOptions,
    conn: Option<Connection>,
    next_id: u64,
    /// The last `prepare` hint's pending answer (none comes): held so the hint stays live until
    /// the server has taken it, which the next request's answer proves (requests are in order).
    hint: Option<HeldHint>,
    /// The last request's ring woke a sleeping server (`exchange` then sleeps, not spins).
    woke_server: bool,
}

/// A held hint. Nothing reads it: it only has to live.
struct HeldHint(#[allow(dead_code)] Pending);

// SAFETY: a `HeldHint` has no method, so a shared `&HeldHint` (all that `Sync` hands to other
// threads) gives no access to the pending response inside; it is only moved and dropped through
// `&mut Client`.
unsafe impl Sync for HeldHint {}

/// How a client waits for an answer: spin first (answers come in microseconds), then yield,
/// then sleep between looks.
const SPINS_UNTIL: u32 = 20_000;
const YIELDS_UNTIL: u32 = 40_000;
/// After a ring woke the server the client blocks on the doorbell's answer count, at most this
/// long before it looks again (liveness, timeout).
const WOKEN_LOOK: Duration = Duration::from_millis(5);

/// How often a client without a doorbell looks for one.
const BELL_RETRY: Duration = Duration::from_millis(100);

type Pending =
    iceoryx2::pending_response::PendingResponse<Svc, [u8], RequestHeader, [u8], ResponseHeader>;

impl Client {
    /// Connects to `service`, waiting up to the timeout for a server.
    pub fn connect(service: &str, opts: ClientOptions) -> Result<Self> {
        let node = ipc::node(&format!("bas-client-{}", std::process::id()))?;
        // Request ids start from a per-process value so two clients' ids rarely coincide.
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let next_id = (u64::from(std::process::id()) << 32) | u64::from(nanos & 0xffff) << 16;
        let mut c = Self {
            node,
            service: service.into(),
            opts,
            conn: None,
            next_id,
            hint: None,
            woke_server: false,
        };
        let deadline = Instant::now() + c.opts.timeout;
        loop {
            match c.connection() {
                Ok(_) => return Ok(c),
                Err(e @ ServiceError::Limit(_)) => return Err(e),
                Err(e) if Instant::now() >= deadline => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(10)),
            }
        }
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    fn connection(&mut self) -> Result<&mut Connection> {
        if self.conn.is_none() {
            let rpc = ipc::open_rpc(&self.node, &self.service)?;
            let port = rpc
                .client_builder()
                .initial_max_slice_len(ipc::INITIAL_SLICE)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(|e| match e {
                    iceoryx2::service::port_factory::client::ClientCreateError::ExceedsMaxSupportedClients => ServiceError::Limit(format!(
                        "service `{}` already has its maximum number of clients (bas serve --max-clients)",
                        self.service
                    )),
                    other => ServiceError::ipc("creating the client port")(other),
                })?;
            let bell = Doorbell::open(&self.service)
                .inspect_err(|e| tracing::warn!("no doorbell, the server wakes by polling: {e}"))
                .ok();
            let bell_retry = Instant::now() + BELL_RETRY;
            self.conn = Some(Connection { rpc, port, bell, bell_retry, servers: Vec::new() });
        }
        Ok(self.conn.as_mut().expect("connection was just opened"))
    }

    /// Calibrates `req` on the server (the same request the in-process `Calibrator` takes).
    pub fn calibrate(&mut self, req: &Request<'_>) -> Result<Calibrated> {
        let mut action = vec![0f32; req.base.as_slice().len()];
        let trace = self.calibrate_into(req, &mut action)?;
        Ok(Calibrated { action, horizon: req.base.horizon(), dim: req.base.dim(), trace })
    }

    /// `calibrate` with the action written into `out` (H x D slots): the request goes straight
    /// into this client's shared-memory loan and the answer is read once, out of the server's.
    pub fn calibrate_into(&mut self, req: &Request<'_>, out: &mut [f32]) -> Result<WireTrace> {
        let (h, len) = wire::calibrate_header(req).map_err(|e| ServiceError::Invalid(e.message))?;
        let (horizon, dim) = (req.base.horizon(), req.base.dim());
        if out.len() != horizon * dim {
            return Err(ServiceError::Invalid(format!(
                "{} output slots for a {horizon} x {dim} chunk",
                out.len()
            )));
        }
        self.exchange(
            h,
            len,
            |dst| wire::write_calibrate(req, dst),
            |resp, payload| {
                if resp.status != status::OK {
                    return Err(refused(resp, payload));
                }
                let want = out.len() * 4;
                if (resp.rows as usize, resp.cols as usize) != (horizon, dim)
                    || payload.len() < want
                {
                    return Err(ServiceError::Response(format!(
                        "it holds a {} x {} action in {} bytes, expected {horizon} x {dim}",
                        resp.rows,
                        resp.cols,
                        payload.len()
                    )));
                }
                wire::read_f32s(&payload[..want], out);
                Ok(resp.trace)
            },
        )?
    }

    /// The probe view of an RGB u8 image (width x height x 3). `reference` picks the reference
    /// attenuation instead of the default canonicaliser.
    pub fn probe(
        &mut self,
        image: &[u8],
        width: usize,
        height: usize,
        mask: ProbeMaskArg<'_>,
        reference: bool,
    ) -> Result<Vec<u8>> {
        let mut h = RequestHeader {
            kind: kind::PROBE,
            rows: height as u32,
            cols: width as u32,
            attenuation: u32::from(reference),
            ..Default::default()
        };
        let mut payload = Vec::with_capacity(image.len() * 2);
        payload.extend_from_slice(image);
        h.sections[section::IMAGE] = image.len() as u32;
        match mask {
            ProbeMaskArg::None => h.mask_kind = mask_kind::NONE,
            ProbeMaskArg::Binary(m) => {
                h.mask_kind = mask_kind::BINARY;
                payload.extend_from_slice(m);
                h.sections[section::MASK] = m.len() as u32;
            }
            ProbeMaskArg::Ids { ids, keep } => {
                h.mask_kind = mask_kind::IDS;
                ids.iter().for_each(|v| payload.extend_from_slice(&v.to_le_bytes()));
                keep.iter().for_each(|v| payload.extend_from_slice(&v.to_le_bytes()));
                h.sections[section::MASK] = (ids.len() * 4) as u32;
                h.sections[section::KEEP_IDS] = (keep.len() * 4) as u32;
            }
        }
        Ok(ok(self.request(h, &payload)?)?.payload)
    }

    pub fn info(&mut self) -> Result<serde_json::Value> {
        let r = ok(self.request(RequestHeader { kind: kind::INFO, ..Default::default() }, &[])?)?;
        serde_json::from_slice(&r.payload)
            .map_err(|e| ServiceError::Response(format!("info is not JSON: {e}")))
    }

    /// Says that this client's next request comes in about `within` (send it when the carrier's
    /// inference starts: the adapters do). A `--wait cadence` server then blocks until shortly
    /// before it and spins only then; other servers ignore it. Nothing is answered, so this
    /// returns as soon as the hint is in shared memory; no server, no hint.
    pub fn prepare(&mut self, within: Duration) -> Result<()> {
        self.next_id = self.next_id.wrapping_add(1);
        let header = RequestHeader {
            kind: kind::PREPARE,
            request_id: self.next_id,
            step: wire::monotonic_ns()
                .saturating_add(u64::try_from(within.as_nanos()).unwrap_or(u64::MAX)),
            ..Default::default()
        };
        // Dropped before the server takes it, the hint would be withdrawn: keep it until the
        // next request is answered (the previous hint's goes now; it was taken before this one).
        self.hint = self.send(&header, 0, &|_| {})?.map(HeldHint);
        Ok(())
    }

    /// Sends any header and payload (the request id is set here) and returns the raw answer;
    /// for tools and fault tests that need to send what the typed calls would not.
    pub fn request(&mut self, header: RequestHeader, payload: &[u8]) -> Result<RawResponse> {
        self.exchange(
            header,
            payload.len(),
            |dst| dst.copy_from_slice(payload),
            |h, p| RawResponse { header: *h, payload: p.to_vec() },
        )
    }

    /// One request: `write` fills the loan's `len` payload bytes (again on each resend), `read`
    /// takes the answer while it is still in shared memory.
    fn exchange<R>(
        &mut self,
        mut header: RequestHeader,
        len: usize,
        write: impl Fn(&mut [u8]),
        read: impl FnOnce(&ResponseHeader, &[u8]) -> R,
    ) -> Result<R> {
        let start = Instant::now();
        let deadline = start + self.opts.timeout;
        loop {
            self.next_id = self.next_id.wrapping_add(1);
            header.request_id = self.next_id;
            let pending = match self.send(&header, len, &write) {
                Ok(Some(p)) => p,
                Ok(None) | Err(ServiceError::Unavailable(_)) => {
                    if Instant::now() >= deadline {
                        return Err(ServiceError::Unavailable(format!(
                            "no server answered on `{}` within {} ms",
                            self.service,
                            self.opts.timeout.as_millis()
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
                Err(e) => return Err(e),
            };
            let mut next_check = Instant::now() + self.opts.liveness_check;
            // A server this request woke from its futex is often put on this thread's core
            // (the kernel's wake-affine placement): spinning or yielding here then keeps it
            // off that core for the rest of the slice, 2-4 ms measured (`perf sched timehist`,
            // docs/performance.md). So after waking it the client blocks until the server answers.
            let mut spins = if self.woke_server { YIELDS_UNTIL } else { 0 };
            loop {
                // Read before receiving: a server that answers and then drops the request between
                // a receive and this check would otherwise look like one that dropped it unanswered,
                // and the answer was thrown away and the request sent again (43 of 129 chunks at a
                // 50 ms cadence on a slow VM).
                let connected = pending.is_connected();
                match pending.receive() {
                    Ok(Some(resp)) => {
                        if resp.user_header().request_id == header.request_id {
                            self.hint = None; // taken: it came before this request
                            return Ok(read(resp.user_header(), resp.payload()));
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        return Err(ServiceError::ipc("receiving the response")(e));
                    }
                }
                let now = Instant::now();
                if now >= deadline {
                    return Err(ServiceError::Timeout {
                        request_id: header.request_id,
                        ms: (now - start).as_millis(),
                    });
                }
                if !connected {
                    break; // the server dropped the request unanswered or went away cleanly
                }
                if now >= next_check {
                    if !self.server_alive() {
                        break; // killed or crashed: send to the next server
                    }
                    next_check = now + self.opts.liveness_check;
                }
                // Spin first (answers come in microseconds), then give the core back.
                spins = spins.saturating_add(1);
                if spins < SPINS_UNTIL {
                    std::hint::spin_loop();
                } else if spins < YIELDS_UNTIL {
                    std::thread::yield_now();
                } else if let Some(bell) =
                    self.conn.as_ref().and_then(|c| c.bell.as_ref()).filter(|_| self.woke_server)
                {
                    bell.await_answer(|| pending.has_response(), WOKEN_LOOK);
                } else {
                    std::thread::sleep(Duration::from_micros(50));
                }
            }
            // Forget the connection so the next send sees a restarted server.
            self.hint = None;
            self.conn = None;
        }
    }

    /// Whether a server that took this connection's requests still runs. A server whose process
    /// died leaves its node behind as dead; that is cleaned up here so a restarted server is seen.
    fn server_alive(&self) -> bool {
        let Some(conn) = &self.conn else { return false };
        let mut alive = false;
        for id in &conn.servers {
            match Node::<Svc>::state_of(self.node.config(), *id) {
                Ok(Some(NodeState::Dead(dead))) => {
                    let _ = dead.try_remove_stale_resources();
                }
                Ok(None) => {}
                // Alive, or a state this process cannot read: keep waiting (the timeout bounds it).
                Ok(Some(_)) | Err(_) => alive = true,
            }
        }
        alive
    }

    /// One send of `len` payload bytes that `write` puts straight into the loan; `None` when no
    /// server is connected to receive it.
    fn send(
        &mut self,
        header: &RequestHeader,
        len: usize,
        write: &dyn Fn(&mut [u8]),
    ) -> Result<Option<Pending>> {
        let conn = self.connection()?;
        // A loan needs at least one byte; the sections in the header say how many are meant.
        let mut loan = conn
            .port
            .loan_slice(len.max(1))
            .map_err(|e| ServiceError::ipc(format!("loaning {len} bytes of shared memory"))(e))?;
        *loan.user_header_mut() = *header;
        write(&mut loan.payload_mut()[..len]);
        let pending = loan.send().map_err(ServiceError::ipc("sending the request"))?;
        if pending.number_of_server_connections() == 0 {
            return Ok(None);
        }
        if conn.servers.is_empty() {
            conn.rpc.dynamic_config().list_servers(|d| {
                conn.servers.push(d.node_id);
                CallbackProgression::Continue
            });
        }
        let (look_again, woke) = match &conn.bell {
            // closed: that server stopped, another took the service
            Some(bell) => {
                let r = bell.ring();
                (r.closed, r.woke)
            }
            None => (Instant::now() >= conn.bell_retry, false),
        };
        self.woke_server = woke;
        if look_again {
            let bell = Doorbell::open(&self.service).ok();
            if let Some(b) = &bell {
                self.woke_server = b.ring().woke;
            }
            if let Some(conn) = self.conn.as_mut() {
                conn.bell = bell;
                conn.bell_retry = Instant::now() + BELL_RETRY;
            }
        }
        Ok(Some(pending))
    }
}

/// Mask argument of `Client::probe`: the probe's own mask type.
pub type ProbeMaskArg<'a> = bas_gate::ProbeMask<'a>;

/// The service as a `Calibrate`: the same requests and results as the in-process `Calibrator`.
impl Calibrate for Client {
    fn calibrate(&mut self, req: &Request<'_>) -> std::result::Result<CalibrateResult, BoxError> {
        let r = Client::calibrate(self, req)?;
        let trace =
            r.trace.to_trace(req.step, req.chunk_index, req.episode_seed).ok_or_else(|| {
                ServiceError::Response(format!(
                    "it names mode code {}, which this client does not know",
                    r.trace.mode
                ))
            })?;
        Ok(CalibrateResult { action: ActionChunk::new(r.horizon, r.dim, r.action)?, trace })
    }

    fn probe(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        mask: ProbeMask<'_>,
        view: ProbeView,
    ) -> std::result::Result<Vec<u8>, BoxError> {
        Ok(Client::probe(self, rgb, width, height, mask, view == ProbeView::Reference)?)
    }
}

/// An error status becomes `ServiceError::Refused` with the server's message.
fn ok(r: RawResponse) -> Result<RawResponse> {
    if r.header.status == status::OK { Ok(r) } else { Err(refused(&r.header, &r.payload)) }
}

fn refused(h: &ResponseHeader, payload: &[u8]) -> ServiceError {
    ServiceError::Refused {
        status: h.status,
        status_name: status::name(h.status),
        message: String::from_utf8_lossy(payload).into_owned(),
    }
}
