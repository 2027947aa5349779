//! The server loop: take requests from shared memory, hand them to the `Handler`, loan the
//! response, repeat; wait for work the configured way; reload the checkpoint on request without
//! dropping what is queued; stop on request.

use crate::cadence::{Cadence, Next};
use crate::doorbell::Doorbell;
use crate::error::{Result, ServiceError};
use crate::handler::{Handler, ResponseSink};
use crate::ipc::{self, Rpc, Svc};
use crate::wire::{self, kind};
use bas_gate::Calibrator;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::port::server::Server as IoxServer;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

/// How the server waits for the next request.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WaitStrategy {
    /// Busy-poll: the lowest latency, one core at 100%.
    Spin,
    /// Block on the wake event between requests: ~no idle CPU, a wake-up (~tens of us) per request.
    Event,
    /// Spin for `spin_window_us` after each request, then block: microseconds under load, ~no CPU
    /// when idle.
    Hybrid,
    /// Hybrid, and learn each client's period: block until shortly before its next chunk is
    /// due, then spin until it comes, so a robot at 5-50 Hz finds the server awake. A client
    /// that sends `prepare` hints is expected at its hints instead.
    Cadence,
    /// Hybrid, and learn each client's period as `cadence` does, but instead of spinning wake
    /// shortly before its next chunk is due only to compute its last request again (the forward
    /// back in cache), then block until the chunk comes: one extra wake-up per chunk.
    Warm,
}

impl WaitStrategy {
    /// Whether the server learns each client's cadence (and keeps a request to warm up with).
    pub fn learns_cadence(self) -> bool {
        matches!(self, WaitStrategy::Cadence | WaitStrategy::Warm)
    }

    /// The name `--wait` takes and `bas info` shows.
    pub fn as_str(self) -> &'static str {
        match self {
            WaitStrategy::Spin => "spin",
            WaitStrategy::Event => "event",
            WaitStrategy::Hybrid => "hybrid",
            WaitStrategy::Cadence => "cadence",
            WaitStrategy::Warm => "warm",
        }
    }
}

impl std::str::FromStr for WaitStrategy {
    type Err = ServiceError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "spin" => Ok(WaitStrategy::Spin),
            "event" => Ok(WaitStrategy::Event),
            "hybrid" => Ok(WaitStrategy::Hybrid),
            "cadence" => Ok(WaitStrategy::Cadence),
            "warm" => Ok(WaitStrategy::Warm),
            _ => Err(ServiceError::Invalid(format!(
                "unknown wait strategy `{s}`, expected spin, event, hybrid, cadence or warm"
            ))),
        }
    }
}

#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub service: String,
    pub max_clients: usize,
    pub wait: WaitStrategy,
    pub spin_window: Duration,
    /// Longest block on the wake event, so that stop and reload requests are seen promptly.
    pub poll_interval: Duration,
}

/// Flags the signal handlers (or a test) set.
#[derive(Clone, Default)]
pub struct Control {
    pub shutdown: Arc<AtomicBool>,
    pub reload: Arc<AtomicBool>,
}

/// Builds a fresh calibrator (and its `info` description) for a reload.
pub type Reloader = Arc<
    dyn Fn() -> std::result::Result<(Arc<Calibrator>, serde_json::Value), String> + Send + Sync,
>;

pub struct Server {
    node: Node<Svc>,
    _rpc: Rpc,
    port: IoxServer<Svc, [u8], crate::wire::RequestHeader, [u8], crate::wire::ResponseHeader>,
    /// What a blocked server sleeps on; clients ring it after each request.
    bell: Doorbell,
    handler: Handler,
    cfg: ServerConfig,
    cadence: Cadence<UniqueClientId>,
    /// Whether requests taken now were waited for by spinning (their arrival time is exact).
    spinning: bool,
    /// The last block on the wake event: asked to end at, returned at, woken by an event.
    last_block: Option<(Instant, Instant, bool)>,
    /// Cadence and warm: the forward was warmed since the last request served.
    warmed: bool,
}

/// The cadence wait starts spinning at least this long before a chunk is due.
const MIN_MARGIN: Duration = Duration::from_millis(1);
/// The furthest a `prepare` hint may point ahead (10 s); a later one counts as this.
const MAX_HINT_NS: u64 = 10_000_000_000;

impl Server {
    /// Cleans up after crashed processes, opens the services and claims the single server slot.
    pub fn start(cfg: ServerConfig, mut handler: Handler) -> Result<Self> {
        if cfg.wait.learns_cadence() {
            handler.keep_for_warmup();
        }
        let node = ipc::node(&format!("bas-serve-{}", std::process::id()))?;
        let removed = ipc::cleanup_dead_nodes(&node);
        let bells = Doorbell::remove_dead();
        if removed + bells > 0 {
            tracing::info!(removed, bells, "cleaned up dead nodes and their doorbells");
        }
        let rpc = ipc::serve_rpc(&node, &cfg.service, cfg.max_clients)?;
        let port = rpc
            .server_builder()
            .initial_max_slice_len(ipc::INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_responses_per_request(1)
            .create()
            .map_err(|e| match e {
                iceoryx2::service::port_factory::server::ServerCreateError::ExceedsMaxSupportedServers => ServiceError::Limit(format!(
                    "service `{}` is already being served by another `bas serve`; stop it or pick another --service name",
                    cfg.service
                )),
                other => ServiceError::ipc("creating the server port")(other),
            })?;
        // Made after the server slot is claimed, so a refused second server leaves it alone.
        let bell = Doorbell::create(&cfg.service)?;
        Ok(Self {
            node,
            _rpc: rpc,
            port,
            bell,
            handler,
            cadence: Cadence::new(cfg.max_clients),
            spinning: false,
            last_block: None,
            warmed: false,
            cfg,
        })
    }

    pub fn handler(&self) -> &Handler {
        &self.handler
    }

    /// Answers every request waiting now; returns how many.
    pub fn drain(&mut self) -> usize {
        let n = self.answer_all();
        if n > 0 {
            self.bell.answered();
        }
        n
    }

    /// Receives and answers every request in the queue; returns how many were answered.
    fn answer_all(&mut self) -> usize {
        let mut n = 0;
        loop {
            let req = match self.port.receive() {
                Ok(Some(r)) => r,
                Ok(None) => return n,
                Err(e) => {
                    tracing::warn!("receive failed: {e:?}");
                    return n;
                }
            };
            let header = *req.user_header();
            if header.kind == kind::PREPARE
                && header.magic == wire::MAGIC
                && header.version == wire::PROTOCOL_VERSION
            {
                // A hint, not a request: nothing is answered, and only `bas info` counts it.
                self.handler.hinted();
                if self.cfg.wait.learns_cadence() {
                    // On the client's clock: not late by however long this server took to wake.
                    let (now, now_ns) = (Instant::now(), wire::monotonic_ns());
                    let within = header.step.saturating_sub(now_ns).min(MAX_HINT_NS);
                    self.cadence.expect(req.origin(), now, now + Duration::from_nanos(within));
                }
                continue;
            }
            n += 1;
            let warmed = std::mem::replace(&mut self.warmed, false);
            if self.cfg.wait.learns_cadence() {
                // Caught: found spinning (cadence) or after the warm-up (warm); a miss widens
                // the client's margin.
                let caught =
                    if self.cfg.wait == WaitStrategy::Warm { warmed } else { self.spinning };
                let now = Instant::now();
                if !caught {
                    self.log_miss(req.origin(), &header, now);
                }
                self.cadence.arrived(req.origin(), now, caught);
            }
            // The response is written straight into its loan.
            let mut sink = LoanSink { request: &req, loan: None, failed: None };
            let resp = self.handler.handle(&header, req.payload(), &mut sink);
            let loan = match (sink.loan, sink.failed) {
                (Some(loan), _) => Ok(loan),
                (None, Some(e)) => Err(e),
                (None, None) => req.loan_slice(1).map_err(|e| format!("{e:?}")), // nothing to say
            };
            match loan {
                Ok(mut loan) => {
                    *loan.user_header_mut() = resp;
                    if let Err(e) = loan.send() {
                        tracing::warn!(
                            request_id = header.request_id,
                            "sending the response failed: {e:?}"
                        );
                    }
                }
                Err(e) => tracing::warn!(
                    request_id = header.request_id,
                    "no shared memory for the response, the request goes unanswered: {e}"
                ),
            }
        }
    }

    /// Serves until `control.shutdown` is set. `reloader` runs on a worker thread when
    /// `control.reload` is set; requests keep being served meanwhile and the new calibrator takes
    /// over between two requests.
    pub fn run(&mut self, control: &Control, reloader: Option<Reloader>) -> Result<()> {
        let (tx, rx) = mpsc::channel();
        tracing::info!(service = %self.cfg.service, wait = ?self.cfg.wait, max_clients = self.cfg.max_clients, "serving");
        while !control.shutdown.load(Ordering::Relaxed) {
            if control.reload.swap(false, Ordering::Relaxed) {
                match &reloader {
                    Some(r) => {
                        let (r, tx) = (r.clone(), tx.clone());
                        std::thread::spawn(move || {
                            let _ = tx.send(r());
                        });
                        tracing::info!("reloading the checkpoint");
                    }
                    None => tracing::warn!(
                        "reload requested, but this server has nothing to reload from"
                    ),
                }
            }
            if let Ok(result) = rx.try_recv() {
                match result {
                    Ok((cal, info)) => {
                        self.handler.replace(cal, info);
                        tracing::info!("checkpoint reloaded");
                    }
                    Err(e) => {
                        tracing::error!(
                            "reload failed, still serving the previous checkpoint: {e}"
                        );
                        self.handler.reload_failed(&e);
                    }
                }
            }
            let served = self.drain();
            match self.cfg.wait {
                WaitStrategy::Spin => std::hint::spin_loop(),
                WaitStrategy::Event => self.block(),
                WaitStrategy::Hybrid | WaitStrategy::Cadence | WaitStrategy::Warm if served > 0 => {
                    self.spin_for(self.cfg.spin_window)
                }
                WaitStrategy::Hybrid => self.block(),
                WaitStrategy::Cadence | WaitStrategy::Warm => {
                    match self.cadence.next(Instant::now(), MIN_MARGIN, self.cfg.spin_window) {
                        Next::SpinUntil(end) => {
                            // The chunk is due: bring the forward back into cache first.
                            if !self.warmed {
                                self.handler.warm();
                                self.warmed = true;
                            }
                            if self.cfg.wait == WaitStrategy::Warm {
                                self.block_until(Some(end));
                            } else if self.spin_until(end) {
                                // A request that came may have another right behind it.
                                self.spin_for(self.cfg.spin_window);
                            }
                        }
                        Next::BlockUntil(start) => self.block_until(Some(start)),
                        Next::Block => self.block_until(None),
                    }
                }
            }
        }
        let _ = self.drain();
        tracing::info!("stopped");
        Ok(())
    }

    /// Busy-polls for `window`, answering what arrives (and extending the window on each).
    fn spin_for(&mut self, window: Duration) {
        self.spinning = true;
        let mut until = Instant::now() + window;
        while Instant::now() < until {
            if self.drain() > 0 {
                until = Instant::now() + window;
            }
            std::hint::spin_loop();
        }
        self.spinning = false;
    }

    /// Busy-polls until `end` or the first request; returns whether one came.
    fn spin_until(&mut self, end: Instant) -> bool {
        self.spinning = true;
        let mut served = false;
        while !served && Instant::now() < end {
            served = self.drain() > 0;
            std::hint::spin_loop();
        }
        self.spinning = false;
        served
    }

    fn block(&mut self) {
        self.block_until(None);
    }

    /// Sleeps on the doorbell until `deadline` (at most the poll interval). Marked asleep first,
    /// then the queue checked once more, so a request that arrived in between is never left
    /// waiting for the next one (`doorbell`). A sleep that ran to its deadline tells the cadence
    /// model how late the wake-up came.
    fn block_until(&mut self, deadline: Option<Instant>) {
        let armed = self.bell.arm();
        if self.drain() > 0 {
            self.bell.disarm();
            return;
        }
        let now = Instant::now();
        let poll_end = now + self.cfg.poll_interval;
        let end = deadline.map_or(poll_end, |d| d.min(poll_end));
        let woken = self.bell.sleep(armed, end.saturating_duration_since(now));
        let returned = Instant::now();
        self.last_block = Some((end, returned, woken));
        if !woken && deadline.is_some_and(|d| d <= poll_end) {
            self.cadence.woke(end, returned);
        }
    }

    /// `RUST_LOG=bas_service=debug`: a request the cadence wait did not catch spinning, against
    /// its hint and the block the server was in.
    fn log_miss(&self, client: UniqueClientId, header: &wire::RequestHeader, now: Instant) {
        if !tracing::enabled!(tracing::Level::DEBUG) {
            return;
        }
        let us = |a: Instant, b: Instant| match a.checked_duration_since(b) {
            Some(d) => d.as_secs_f64() * 1e6,
            None => -(b.duration_since(a).as_secs_f64() * 1e6),
        };
        let hint = self.cadence.hint(&client);
        let (until, returned, woken) = match self.last_block {
            Some((u, r, w)) => (Some(u), Some(r), w),
            None => (None, None, false),
        };
        tracing::debug!(
            kind = header.kind,
            request_id = header.request_id,
            after_hint_us = hint.map(|h| us(now, h)),
            block_end_before_hint_us = hint.zip(until).map(|(h, u)| us(h, u)),
            block_returned_late_us = until.zip(returned).map(|(u, r)| us(r, u)),
            woken_by_event = woken,
            "cadence: a request taken after a block"
        );
    }

    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }
}

type ActiveRequest = iceoryx2::active_request::ActiveRequest<
    Svc,
    [u8],
    wire::RequestHeader,
    [u8],
    wire::ResponseHeader,
>;
type ResponseLoan = iceoryx2::response_mut::ResponseMut<Svc, [u8], wire::ResponseHeader>;

/// The response's shared memory, loaned when the handler knows its size (one loan per request at
/// a time: asking again gives the first back).
struct LoanSink<'r> {
    request: &'r ActiveRequest,
    loan: Option<ResponseLoan>,
    failed: Option<String>,
}

impl ResponseSink for LoanSink<'_> {
    fn payload(&mut self, len: usize) -> std::result::Result<&mut [u8], wire::WireError> {
        self.loan = None;
        // A loan needs at least one byte; the header says how many are meant.
        match self.request.loan_slice(len.max(1)) {
            Ok(loan) => Ok(&mut self.loan.insert(loan).payload_mut()[..len]),
            Err(e) => {
                let m = format!("no shared memory for a {len}-byte response: {e:?}");
                self.failed = Some(m.clone());
                Err(wire::WireError::new(wire::status::INTERNAL, m))
            }
        }
    }
}
