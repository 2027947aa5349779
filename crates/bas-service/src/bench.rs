//! The reference's latency protocol (warm-up excluded, >= 200 chunks in each of >= 3 passes,
//! p50/p95 pooled over all chunks, per stage and end to end) over the in-process calibrator, the
//! shared-memory service and the WebSocket baseline. `bas bench latency` runs it side by side.

use crate::process::{Servers, cpu_seconds};
use crate::stats::percentile;
use crate::websocket::WsClient;
use crate::{Client, ClientOptions, Result, ServiceError, WaitStrategy};
use bas_core::ActionChunk;
use bas_gate::{Calibrator, Instruction, Mode, Probe, ProbeMask, Request, VisualFeatures};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// How many chunks are measured, and at what cadence.
#[derive(Clone, Copy, Debug, Default)]
pub struct Protocol {
    pub chunks_per_pass: usize,
    pub passes: usize,
    /// Chunks before each pass that are not counted.
    pub warmup_per_pass: usize,
    /// None: back to back. Some(P): one chunk every P (a robot's chunk rate), and after each
    /// counted chunk, on the next tick, the same trivial operation (stage `trivial_after_sleep`):
    /// what the machine's own wake-up costs a client, measured alternately in the same run.
    pub period: Option<Duration>,
}

/// The trivial operation timed after the same sleep: a sum over a chunk-sized array.
fn trivial_after_sleep() -> Sample {
    let chunk = [0.5f32; 70];
    let t0 = Instant::now();
    std::hint::black_box(std::hint::black_box(&chunk).iter().sum::<f32>());
    Sample::from([("trivial_after_sleep", t0.elapsed().as_secs_f64() * 1e6)])
}

impl Protocol {
    /// The reference's minimum: 200 chunks in each of 3 passes.
    pub fn is_complete(&self) -> bool {
        self.chunks_per_pass >= 200 && self.passes >= 3
    }

    /// Runs `one` (one chunk's sample) `passes x (warmup + chunks)` times, keeping the counted;
    /// with a period, each call waits for its tick and each counted chunk is followed by a
    /// trivial-operation sample on the next tick.
    pub fn run(&self, mut one: impl FnMut() -> Result<Sample>) -> Result<Vec<Sample>> {
        let mut all = Vec::with_capacity(self.chunks_per_pass.saturating_mul(self.passes));
        let mut next = Instant::now();
        let mut tick = || {
            if let Some(p) = self.period {
                next += p;
                // A late tick is not made up for: the next one is a period from now.
                match next.checked_duration_since(Instant::now()) {
                    Some(wait) => std::thread::sleep(wait),
                    None => next = Instant::now(),
                }
            }
        };
        for _ in 0..self.passes {
            for _ in 0..self.warmup_per_pass {
                tick();
                one()?;
            }
            for _ in 0..self.chunks_per_pass {
                tick();
                all.push(one()?);
                if self.period.is_some() {
                    tick();
                    all.push(trivial_after_sleep());
                }
            }
        }
        Ok(all)
    }
}

/// One measured chunk: stage -> microseconds.
pub type Sample = BTreeMap<&'static str, f64>;

/// A fixed, deterministic chunk and its features (and a probe image for pres/full).
pub struct Workload {
    pub horizon: usize,
    pub dim: usize,
    pub mode: Mode,
    pub instruction: &'static str,
    base: ActionChunk,
    probe_action: ActionChunk,
    mid: Vec<f32>,
    late: Vec<f32>,
    probe_mid: Vec<f32>,
    image: Vec<u8>,
    mask: Vec<u8>,
    side: usize,
}

impl Workload {
    /// An H x D chunk in `mode`; pres and full also probe a `side` x `side` image.
    pub fn new(horizon: usize, dim: usize, side: usize, mode: Mode) -> Result<Self> {
        let pixels = side.checked_mul(side).and_then(|p| p.checked_mul(3));
        let n = horizon.checked_mul(dim).filter(|&n| n > 0);
        let (Some(n), Some(pixels)) = (n, pixels) else {
            return Err(ServiceError::Config(format!(
                "a {horizon} x {dim} chunk with a {side} px probe image: expected a non-empty chunk and an image that fits in memory"
            )));
        };
        let base: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.37).sin() * 0.5).collect();
        let probe_action = base.iter().map(|v| v + 0.02).collect();
        Ok(Self {
            horizon,
            dim,
            mode,
            instruction: "pick up the milk and place it in the basket",
            probe_action: ActionChunk::new(horizon, dim, probe_action)?,
            base: ActionChunk::new(horizon, dim, base)?,
            mid: (0..2048).map(|i| ((i as f32) * 0.01).cos()).collect(),
            late: (0..2048).map(|i| ((i as f32) * 0.02).sin()).collect(),
            probe_mid: (0..2048).map(|i| ((i as f32) * 0.01).cos() + 0.01).collect(),
            image: (0..pixels).map(|i| (i.wrapping_mul(2_654_435_761) >> 11) as u8).collect(),
            mask: (0..side * side)
                .map(|i| u8::from(i % side > side / 3 && i / side > side / 2))
                .collect(),
            side,
        })
    }

    pub fn needs_probe(&self) -> bool {
        matches!(self.mode, Mode::Pres | Mode::Full)
    }

    fn visual(&self) -> VisualFeatures<'_> {
        VisualFeatures {
            mid: &self.mid,
            late: &self.late,
            probe_mid: &self.probe_mid,
            probe_late: &self.late,
        }
    }

    /// The chunk's request, the same for every transport.
    fn request(&self) -> Request<'_> {
        Request {
            mode: self.mode,
            step: 0,
            chunk_index: 0,
            episode_seed: 0,
            base: self.base.view(),
            instruction: Some(Instruction::Text(self.instruction)),
            probe_action: self.needs_probe().then_some(self.probe_action.view()),
            visual: self.needs_probe().then(|| self.visual()),
        }
    }

    /// One chunk through the calibrator in this process.
    pub fn inproc(&self, cal: &Calibrator) -> Result<Sample> {
        let mut s = Sample::new();
        let t0 = Instant::now();
        if self.needs_probe() {
            let view = Probe::default().apply(
                &self.image,
                self.side,
                self.side,
                ProbeMask::Binary(&self.mask),
            )?;
            std::hint::black_box(view);
            s.insert("probe", t0.elapsed().as_secs_f64() * 1e6);
        }
        let r = cal.calibrate(&self.request())?;
        s.insert("end_to_end", t0.elapsed().as_secs_f64() * 1e6);
        s.insert("calibration", r.trace.timing_ms.calibration * 1e3);
        s.insert("gate_fusion", r.trace.timing_ms.gate_fusion * 1e3);
        Ok(s)
    }

    /// One chunk over the shared-memory service (the probe request first in pres/full), after
    /// `infer` of computing (a busy loop: the carrier's inference stand-in), hinted to the
    /// server with `prepare` when that starts if `hint`; the timing starts after it.
    pub fn ipc(&self, c: &mut Client, infer: Option<Duration>, hint: bool) -> Result<Sample> {
        if let Some(lead) = infer {
            if hint {
                c.prepare(lead)?;
            }
            let end = Instant::now() + lead;
            while Instant::now() < end {
                std::hint::spin_loop();
            }
        }
        let mut s = Sample::new();
        let t0 = Instant::now();
        if self.needs_probe() {
            let view =
                c.probe(&self.image, self.side, self.side, ProbeMask::Binary(&self.mask), false)?;
            std::hint::black_box(view);
            s.insert("probe", t0.elapsed().as_secs_f64() * 1e6);
        }
        let t1 = Instant::now();
        let r = c.calibrate(&self.request())?;
        let now = Instant::now();
        let rt = (now - t1).as_secs_f64() * 1e6;
        s.insert("end_to_end", (now - t0).as_secs_f64() * 1e6);
        s.insert("calibrate_round_trip", rt);
        s.insert("server", f64::from(r.trace.server_us));
        s.insert("calibration", f64::from(r.trace.calibration_us));
        s.insert("transport", rt - f64::from(r.trace.server_us));
        Ok(s)
    }

    /// One chunk over the WebSocket + msgpack-numpy baseline (no probe path).
    pub fn websocket(&self, c: &mut WsClient) -> Result<Sample> {
        let t0 = Instant::now();
        let r =
            c.calibrate(self.base.as_slice(), self.horizon, self.dim, self.instruction, self.mode)?;
        let e2e = t0.elapsed().as_secs_f64() * 1e6;
        Ok(Sample::from([
            ("end_to_end", e2e),
            ("server", r.server_us),
            ("calibration", r.calibration_us),
            ("transport", e2e - r.server_us),
        ]))
    }
}

/// The shared-memory service: a `bas serve` child of `exe` on a private service name, measured
/// by the Rust client; with `idle_secs` > 0 also the idle server's CPU afterwards.
pub fn ipc(
    exe: &Path,
    checkpoint: Option<&Path>,
    wait: WaitStrategy,
    p: &Protocol,
    w: &Workload,
    idle_secs: f64,
    infer: Option<Duration>,
    hint: bool,
) -> Result<serde_json::Value> {
    let service = format!("bas/bench-{}", std::process::id());
    let wait_name = wait.as_str();
    let mut servers = Servers::default();
    let pid = servers
        .spawn(exe, &service, checkpoint, &["--wait".as_ref(), wait_name.as_ref()])
        .map_err(|source| ServiceError::Io { what: "starting bas serve".into(), source })?;
    let opts = ClientOptions { timeout: Duration::from_secs(20), ..ClientOptions::default() };
    let mut client = Client::connect(&service, opts)?;
    let io = |source| ServiceError::Io { what: "reading the server's CPU time".into(), source };
    let (c0, t0) = (cpu_seconds(pid).map_err(io)?, Instant::now());
    let mut s = summarize(&p.run(|| w.ipc(&mut client, infer, hint))?);
    s["wait"] = wait_name.into();
    s["infer_ms"] = infer.map(|d| d.as_secs_f64() * 1e3).into();
    s["prepare"] = hint.into();
    // The server's CPU while a client calls (at a cadence: what the waiting costs).
    let used = cpu_seconds(pid).map_err(io)? - c0;
    s["run_cpu_percent"] = (100.0 * used / t0.elapsed().as_secs_f64()).into();
    if idle_secs > 0.0 {
        let (c0, t0) = (cpu_seconds(pid).map_err(io)?, Instant::now());
        std::thread::sleep(Duration::from_secs_f64(idle_secs));
        let used = cpu_seconds(pid).map_err(io)? - c0;
        s["idle_cpu_percent"] = (100.0 * used / t0.elapsed().as_secs_f64()).into();
    }
    Ok(s)
}

/// The WebSocket baseline server on an ephemeral port, measured by the Rust client, or with
/// `openpi_script` by openpi-client's own Python `WebsocketClientPolicy` (the script runs the
/// same protocol and prints its samples as JSON).
pub fn websocket(
    cal: &Arc<Calibrator>,
    p: &Protocol,
    w: &Workload,
    openpi_script: Option<&Path>,
) -> Result<serde_json::Value> {
    if w.needs_probe() {
        return Err(ServiceError::Config("the websocket baseline serves frozen, core and random (no probe path); use --mode core".into()));
    }
    let io = |what: &str| {
        let what = what.to_string();
        move |source| ServiceError::Io { what, source }
    };
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(io("binding 127.0.0.1"))?;
    let addr = listener.local_addr().map_err(io("the listener's address"))?.to_string();
    let stop = Arc::new(AtomicBool::new(false));
    let (server_cal, server_stop) = (cal.clone(), stop.clone());
    let meta = rmpv::Value::Map(vec![("server".into(), "bas websocket baseline".into())]);
    let server = std::thread::spawn(move || {
        crate::websocket::serve(listener, server_cal, meta, server_stop)
    });
    let s = match openpi_script {
        None => WsClient::connect(&addr)
            .and_then(|mut c| p.run(|| w.websocket(&mut c)))
            .map(|v| summarize(&v)),
        Some(script) => openpi_client(script, p, w, &addr),
    };
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = server.join();
    s
}

fn openpi_client(
    script: &Path,
    p: &Protocol,
    w: &Workload,
    addr: &str,
) -> Result<serde_json::Value> {
    let count = |n: usize| n.to_string();
    let period_ms = p.period.map_or(0.0, |d| d.as_secs_f64() * 1e3).to_string();
    let out = std::process::Command::new("python3")
        .arg(script)
        .args(["--url", &format!("ws://{addr}"), "--chunks", &count(p.chunks_per_pass)])
        .args(["--passes", &count(p.passes), "--warmup", &count(p.warmup_per_pass)])
        .args(["--horizon", &count(w.horizon), "--dim", &count(w.dim), "--mode", w.mode.as_str()])
        .args(["--period-ms", &period_ms])
        .output()
        .map_err(|source| ServiceError::Io {
            what: format!("running {}", script.display()),
            source,
        })?;
    if !out.status.success() {
        return Err(ServiceError::Config(format!(
            "{} failed (is openpi-client installed? pip install openpi-client):\n{}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).map_err(|e| {
        ServiceError::Config(format!("{}: output is not JSON: {e}", script.display()))
    })?;
    let get = |k: &str| {
        v[k].as_array()
            .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect::<Vec<f64>>())
            .unwrap_or_default()
    };
    let mut samples: Vec<Sample> = get("end_to_end")
        .into_iter()
        .zip(get("server"))
        .map(|(e, s)| Sample::from([("end_to_end", e), ("server", s), ("transport", e - s)]))
        .collect();
    samples.extend(
        get("trivial_after_sleep").into_iter().map(|t| Sample::from([("trivial_after_sleep", t)])),
    );
    Ok(summarize(&samples))
}

/// `bas bench latency`: the transports, the workload and the protocol of one run.
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct LatencyOptions {
    /// Checkpoint directory (default: the embedded default).
    #[cfg_attr(feature = "cli", arg(long))]
    pub checkpoint: Option<std::path::PathBuf>,
    /// Comma-separated: inproc, ipc, websocket (Rust client and server, WebSocket +
    /// msgpack-numpy), openpi (openpi-client's own Python WebsocketClientPolicy against the same
    /// server; needs `pip install openpi-client`), floor (8 bytes to another process blocked
    /// in read() on a pipe and back: the machine's own cross-process wake-up, the floor a
    /// cadence figure is divided by).
    #[cfg_attr(feature = "cli", arg(long, default_value = "inproc,ipc,websocket"))]
    pub transport: String,
    /// frozen | core | random | pres | full (pres and full include a probe request per chunk).
    #[cfg_attr(feature = "cli", arg(long, default_value = "core"))]
    pub mode: Mode,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 200))]
    pub chunks: usize,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 3))]
    pub passes: usize,
    /// Chunks before each pass that are not counted.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 20))]
    pub warmup: usize,
    /// H x D of the chunk.
    #[cfg_attr(feature = "cli", arg(long, default_value = "10x7"))]
    pub shape: String,
    /// Side of the square probe image (pres, full).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 224))]
    pub image: usize,
    /// Wait strategy of the ipc server: spin | event | hybrid | cadence | warm.
    #[cfg_attr(feature = "cli", arg(long, default_value = "hybrid"))]
    pub wait: WaitStrategy,
    /// After the ipc run, measure the idle server's CPU over this many seconds (0 = skip).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0.0))]
    pub idle_secs: f64,
    /// One chunk every this many ms (a robot's chunk rate; default: back to back), each transport
    /// reported beside the same client's trivial operation after the same sleep.
    #[cfg_attr(feature = "cli", arg(long))]
    pub period_ms: Option<f64>,
    /// ipc: before each chunk the client computes this long (a busy loop, the carrier's
    /// inference stand-in); the chunk's timing starts after it.
    #[cfg_attr(feature = "cli", arg(long))]
    pub infer_ms: Option<f64>,
    /// ipc, with --infer-ms: the client sends `prepare` (the chunk comes in infer-ms) as its
    /// inference starts, as the bas_py adapters do.
    #[cfg_attr(feature = "cli", arg(long))]
    pub prepare: bool,
}

impl LatencyOptions {
    /// Runs every transport in turn (`exe` serves the ipc run, `openpi_script` is the
    /// openpi-client baseline) and returns the report: protocol, per-transport stages, ratios.
    pub fn run(&self, exe: &Path, openpi_script: &Path) -> Result<serde_json::Value> {
        let period = millis("--period-ms", self.period_ms, 10_000.0)?;
        if self.prepare && self.infer_ms.is_none() {
            return Err(ServiceError::Config(
                "--prepare hints the inference's end: give its length with --infer-ms".into(),
            ));
        }
        let infer = millis("--infer-ms", self.infer_ms, 1_000.0)?;
        let p = Protocol {
            chunks_per_pass: self.chunks,
            passes: self.passes,
            warmup_per_pass: self.warmup,
            period,
        };
        if !p.is_complete() {
            tracing::warn!(
                "fewer than 200 chunks x 3 passes: not a complete run of the reference's protocol"
            );
        }
        let (h, d) = self
            .shape
            .split_once('x')
            .and_then(|(h, d)| Some((h.parse().ok()?, d.parse().ok()?)))
            .filter(|&(h, d): &(usize, usize)| h > 0 && d > 0)
            .ok_or_else(|| ServiceError::Config("--shape must look like 10x7".into()))?;
        let w = Workload::new(h, d, self.image, self.mode)?;
        let (ckpt, _) = crate::config::load_checkpoint(self.checkpoint.as_deref())?;
        let cal = Arc::new(Calibrator::new(ckpt, None, bas_gate::GateConfig::default())?);
        let mut transports = serde_json::Map::new();
        let names: Vec<&str> =
            self.transport.split(',').map(str::trim).filter(|s| !s.is_empty()).collect();
        for &name in &names {
            let summary = match name {
                "inproc" => summarize(&p.run(|| w.inproc(&cal))?),
                "ipc" => ipc(
                    exe,
                    self.checkpoint.as_deref(),
                    self.wait,
                    &p,
                    &w,
                    self.idle_secs,
                    infer,
                    self.prepare,
                )?,
                "websocket" => websocket(&cal, &p, &w, None)?,
                "openpi" => websocket(&cal, &p, &w, Some(openpi_script))?,
                "floor" => floor(exe, &p)?,
                other => {
                    return Err(ServiceError::Config(format!(
                        "unknown transport `{other}`, expected inproc, ipc, websocket, openpi or floor"
                    )));
                }
            };
            transports.insert(name.to_string(), with_added(summary));
        }
        let ratios = ratios(&transports);
        let first = names.first().and_then(|n| transports.get(*n)).cloned().unwrap_or_default();
        Ok(serde_json::json!({
            "protocol": { "chunks_per_pass": self.chunks, "passes": self.passes, "warmup_per_pass": self.warmup, "period_ms": self.period_ms, "infer_ms": self.infer_ms, "prepare": self.prepare, "shape": [h, d], "mode": w.mode, "image": if w.needs_probe() { Some(self.image) } else { None }, "complete": p.is_complete() },
            "machine": { "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0) },
            "end_to_end": first["end_to_end"],
            "transports": transports,
            "ratios": ratios,
        }))
    }
}

/// The floor: the protocol's chunks as 8 bytes written to a pipe that another process (`bas
/// bench pipe-echo`) is blocked reading, and its 8 bytes back, timed by the sender: what this
/// machine's scheduler takes to wake a process and answer, at the same cadence as the others.
pub fn floor(exe: &Path, p: &Protocol) -> Result<serde_json::Value> {
    use std::io::{Read, Write};
    use std::process::{Command, Stdio};
    let io = |what: &'static str| move |source| ServiceError::Io { what: what.into(), source };
    let mut child = Command::new(exe)
        .args(["bench", "pipe-echo"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .map_err(io("starting bas bench pipe-echo"))?;
    let (mut to, mut from) =
        (child.stdin.take().expect("piped"), child.stdout.take().expect("piped"));
    let mut buf = [0u8; 8];
    let result = p.run(|| {
        let t0 = Instant::now();
        to.write_all(&buf)
            .and_then(|()| to.flush())
            .and_then(|()| from.read_exact(&mut buf))
            .map_err(io("the floor's pipe"))?;
        Ok(Sample::from([("end_to_end", t0.elapsed().as_secs_f64() * 1e6)]))
    });
    drop(to); // EOF: the echo ends
    let _ = child.wait();
    Ok(summarize(&result?))
}

/// `bas bench pipe-echo`: each 8 bytes from stdin back to stdout, until stdin closes.
pub fn pipe_echo() -> Result<()> {
    use std::io::{Read, Write};
    let io = |source| ServiceError::Io { what: "the floor's pipe".into(), source };
    let (mut i, mut o) = (std::io::stdin().lock(), std::io::stdout().lock());
    let mut buf = [0u8; 8];
    loop {
        match i.read_exact(&mut buf) {
            Ok(()) => o.write_all(&buf).and_then(|()| o.flush()).map_err(io)?,
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(()),
            Err(e) => return Err(io(e)),
        }
    }
}

/// A flag's milliseconds as a duration, refused unless in (0, max].
fn millis(flag: &str, ms: Option<f64>, max: f64) -> Result<Option<Duration>> {
    match ms {
        None => Ok(None),
        Some(ms) if ms.is_finite() && ms > 0.0 && ms <= max => {
            Ok(Some(Duration::from_secs_f64(ms / 1e3)))
        }
        Some(ms) => Err(ServiceError::Config(format!(
            "{flag} {ms}: expected a number of milliseconds in (0, {max}]"
        ))),
    }
}

/// The report as a markdown table (transport, stage, p50, p95), then the ratios.
pub fn table(report: &serde_json::Value) -> String {
    use std::fmt::Write;
    let mut out = String::from("| transport | stage | p50 us | p95 us |\n|---|---|---|---|\n");
    for (name, t) in report["transports"].as_object().into_iter().flatten() {
        for (stage, v) in t.as_object().into_iter().flatten().filter(|(_, v)| v.is_object()) {
            let us = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            let _ =
                writeln!(out, "| {name} | {stage} | {:.1} | {:.1} |", us("p50_us"), us("p95_us"));
        }
        for (key, what) in
            [("run_cpu_percent", "server CPU while called"), ("idle_cpu_percent", "idle CPU")]
        {
            if let Some(c) = t.get(key).and_then(|v| v.as_f64()) {
                let _ = writeln!(out, "| {name} | {what} | {c:.2}% | |");
            }
        }
        if let Some(a) = t.get("added_over_trivial_p50_us").and_then(|v| v.as_f64()) {
            let p95 = t["added_over_trivial_p95_us"].as_f64().unwrap_or(f64::NAN);
            let _ = writeln!(out, "| {name} | added over the trivial op | {a:.1} | {p95:.1} |");
        }
    }
    for (k, v) in report["ratios"].as_object().into_iter().flatten() {
        let _ = writeln!(out, "{k}: {:.1}", v.as_f64().unwrap_or(f64::NAN));
    }
    out
}

/// Per stage: p50, p95 and mean in microseconds, and the number of samples.
pub fn summarize(samples: &[Sample]) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    let stages: std::collections::BTreeSet<&str> =
        samples.iter().flat_map(|s| s.keys().copied()).collect();
    for stage in stages {
        let v: Vec<f64> = samples.iter().filter_map(|s| s.get(stage).copied()).collect();
        out.insert(
            stage.into(),
            serde_json::json!({
                "p50_us": percentile(&v, 50.0),
                "p95_us": percentile(&v, 95.0),
                "mean_us": v.iter().sum::<f64>() / v.len().max(1) as f64,
                "n": v.len(),
            }),
        );
    }
    serde_json::Value::Object(out)
}

/// At a cadence: what the transport adds over the trivial operation after the same sleep
/// (p50 and p95 of each, subtracted).
fn with_added(mut s: serde_json::Value) -> serde_json::Value {
    for q in ["p50_us", "p95_us"] {
        if let (Some(e), Some(t)) =
            (s["end_to_end"][q].as_f64(), s.get("trivial_after_sleep").and_then(|t| t[q].as_f64()))
        {
            s[format!("added_over_trivial_{q}")] = (e - t).into();
        }
    }
    s
}

/// End-to-end p50 of each baseline (websocket, openpi) over each fast path (ipc, inproc) measured
/// in the same run, keyed `BASELINE_p50_over_FAST_p50`; with the `floor` transport, what each
/// transport adds at the cadence over the floor's p50 and p95, `T_added_p50_over_floor_p50`.
pub fn ratios(
    transports: &serde_json::Map<String, serde_json::Value>,
) -> serde_json::Map<String, serde_json::Value> {
    let p50 = |t: &str| transports.get(t).and_then(|v| v["end_to_end"]["p50_us"].as_f64());
    let mut out = serde_json::Map::new();
    for baseline in ["websocket", "openpi"] {
        for fast in ["ipc", "inproc"] {
            if let (Some(b), Some(f)) = (p50(baseline), p50(fast)) {
                out.insert(format!("{baseline}_p50_over_{fast}_p50"), (b / f).into());
            }
        }
    }
    // At a cadence: what each transport adds over the trivial operation, in floors.
    let floor = |q: &str| transports.get("floor").and_then(|v| v["end_to_end"][q].as_f64());
    for (name, t) in transports.iter().filter(|(n, _)| n.as_str() != "floor") {
        for q in ["p50_us", "p95_us"] {
            if let (Some(a), Some(f)) = (t[format!("added_over_trivial_{q}")].as_f64(), floor(q)) {
                let q = q.trim_end_matches("_us");
                out.insert(format!("{name}_added_{q}_over_floor_{q}"), (a / f).into());
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_protocol_counts_only_measured_chunks_and_the_summary_pools_them() {
        let p = Protocol { chunks_per_pass: 5, passes: 3, warmup_per_pass: 2, period: None };
        let mut calls = 0;
        let samples = p
            .run(|| {
                calls += 1;
                Ok(Sample::from([("end_to_end", calls as f64)]))
            })
            .unwrap();
        assert_eq!((calls, samples.len()), (21, 15));
        // Warm-up chunks (1, 2, 8, 9, 15, 16) are not among the samples.
        assert!(
            samples.iter().all(|s| ![1.0, 2.0, 8.0, 9.0, 15.0, 16.0].contains(&s["end_to_end"]))
        );
        let s = summarize(&samples);
        assert_eq!(s["end_to_end"]["n"], 15);
        assert!(
            !p.is_complete()
                && Protocol { chunks_per_pass: 200, passes: 3, warmup_per_pass: 0, period: None }
                    .is_complete()
        );
        // At a cadence every counted chunk is followed by the trivial operation, a period apart.
        let period = Duration::from_millis(3);
        let paced =
            Protocol { chunks_per_pass: 4, passes: 1, warmup_per_pass: 1, period: Some(period) };
        let t0 = Instant::now();
        let samples = paced.run(|| Ok(Sample::from([("end_to_end", 1.0)]))).unwrap();
        assert!(t0.elapsed() >= 9 * period, "9 ticks, {:?}", t0.elapsed());
        let s = summarize(&samples);
        assert_eq!(
            (s["end_to_end"]["n"].as_u64(), s["trivial_after_sleep"]["n"].as_u64()),
            (Some(4), Some(4))
        );
        let t = serde_json::Map::from_iter([
            ("ipc".to_string(), serde_json::json!({"end_to_end": {"p50_us": 20.0}})),
            ("websocket".to_string(), serde_json::json!({"end_to_end": {"p50_us": 1000.0}})),
        ]);
        assert_eq!(ratios(&t)["websocket_p50_over_ipc_p50"], 50.0);
    }

    #[test]
    fn a_workload_whose_image_cannot_exist_is_refused() {
        let e = Workload::new(10, 7, usize::MAX / 2, Mode::Pres).err().unwrap().to_string();
        assert!(e.contains("expected a non-empty chunk"), "{e}");
        assert!(Workload::new(0, 7, 8, Mode::Core).is_err());
    }
}
