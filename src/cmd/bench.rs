//! `bas bench latency`: the reference's latency protocol (warm-up excluded, >= 200 chunks in each
//! of >= 3 passes, p50/p95 pooled over all chunks, per stage and end to end) over the in-process
//! calibrator, the shared-memory service and the WebSocket baseline, side by side in one run.

use super::serve::load_checkpoint;
use anyhow::{Context, Result, bail};
use bas_gate::{
    Calibrator, GateConfig, Instruction, Mode, Probe, ProbeMask, Request, VisualFeatures,
};
use bas_service::stats::percentile;
use bas_service::{CalibrateCall, Client, ClientOptions, ProbeMaskArg};
use clap::{Args, Subcommand};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// p50/p95 latency per stage and end to end, per transport.
    Latency(LatencyArgs),
}

#[derive(Args, Clone, Debug)]
pub struct LatencyArgs {
    /// Checkpoint directory (default: the embedded default).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Comma-separated: inproc, ipc, websocket (Rust client and server, WebSocket +
    /// msgpack-numpy), openpi (openpi-client's own Python WebsocketClientPolicy against the same
    /// server; needs `pip install openpi-client`).
    #[arg(long, default_value = "inproc,ipc,websocket")]
    pub transport: String,
    /// frozen | core | random | pres | full (pres and full include a probe request per chunk).
    #[arg(long, default_value = "core")]
    pub mode: String,
    #[arg(long, default_value_t = 200)]
    pub chunks: usize,
    #[arg(long, default_value_t = 3)]
    pub passes: usize,
    /// Chunks before each pass that are not counted.
    #[arg(long, default_value_t = 20)]
    pub warmup: usize,
    /// H x D of the chunk.
    #[arg(long, default_value = "10x7")]
    pub shape: String,
    /// Side of the square probe image (pres, full).
    #[arg(long, default_value_t = 224)]
    pub image: usize,
    /// Wait strategy of the ipc server: spin | event | hybrid.
    #[arg(long, default_value = "hybrid")]
    pub wait: String,
    /// After the ipc run, measure the idle server's CPU over this many seconds (0 = skip).
    #[arg(long, default_value_t = 0.0)]
    pub idle_secs: f64,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One measured chunk: stage -> microseconds.
type Sample = BTreeMap<&'static str, f64>;

struct Workload {
    h: usize,
    d: usize,
    base: Vec<f32>,
    probe_action: Vec<f32>,
    mid: Vec<f32>,
    late: Vec<f32>,
    probe_mid: Vec<f32>,
    image: Vec<u8>,
    mask: Vec<u8>,
    side: usize,
    instruction: &'static str,
    mode: Mode,
}

impl Workload {
    fn new(a: &LatencyArgs) -> Result<Self> {
        let (h, d) = a
            .shape
            .split_once('x')
            .and_then(|(h, d)| Some((h.parse().ok()?, d.parse().ok()?)))
            .filter(|&(h, d): &(usize, usize)| h > 0 && d > 0)
            .context("--shape must look like 10x7")?;
        let base: Vec<f32> = (0..h * d).map(|i| ((i as f32) * 0.37).sin() * 0.5).collect();
        let side = a.image;
        Ok(Self {
            h,
            d,
            probe_action: base.iter().map(|v| v + 0.02).collect(),
            base,
            mid: (0..2048).map(|i| ((i as f32) * 0.01).cos()).collect(),
            late: (0..2048).map(|i| ((i as f32) * 0.02).sin()).collect(),
            probe_mid: (0..2048).map(|i| ((i as f32) * 0.01).cos() + 0.01).collect(),
            image: (0..side * side * 3)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 11) as u8)
                .collect(),
            mask: (0..side * side)
                .map(|i| u8::from(i % side > side / 3 && i / side > side / 2))
                .collect(),
            side,
            instruction: "pick up the milk and place it in the basket",
            mode: a.mode.parse()?,
        })
    }
    fn needs_probe(&self) -> bool {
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
}

fn inproc(w: &Workload, cal: &Calibrator) -> Result<Sample> {
    let base = bas_core::ActionChunk::new(w.h, w.d, w.base.clone())?;
    let probe_action = bas_core::ActionChunk::new(w.h, w.d, w.probe_action.clone())?;
    let mut s = Sample::new();
    let t0 = Instant::now();
    if w.needs_probe() {
        let view = Probe::default().apply(&w.image, w.side, w.side, ProbeMask::Binary(&w.mask))?;
        std::hint::black_box(view);
        s.insert("probe", t0.elapsed().as_secs_f64() * 1e6);
    }
    let req = Request {
        mode: w.mode,
        step: 0,
        chunk_index: 0,
        base: &base,
        instruction: Some(Instruction::Text(w.instruction)),
        probe_action: w.needs_probe().then_some(&probe_action),
        visual: w.needs_probe().then(|| w.visual()),
    };
    let r = cal.calibrate(&req)?;
    s.insert("end_to_end", t0.elapsed().as_secs_f64() * 1e6);
    s.insert("calibration", r.trace.timing_ms.calibration * 1e3);
    s.insert("gate_fusion", r.trace.timing_ms.gate_fusion * 1e3);
    Ok(s)
}

fn ipc(w: &Workload, c: &mut Client) -> Result<Sample> {
    let mut s = Sample::new();
    let t0 = Instant::now();
    if w.needs_probe() {
        let view = c.probe(&w.image, w.side, w.side, ProbeMaskArg::Binary(&w.mask), false)?;
        std::hint::black_box(view);
        s.insert("probe", t0.elapsed().as_secs_f64() * 1e6);
    }
    let t1 = Instant::now();
    let call = CalibrateCall {
        mode: w.mode,
        step: 0,
        chunk_index: 0,
        base: &w.base,
        horizon: w.h,
        dim: w.d,
        instruction: Some(w.instruction),
        features: None,
        probe_action: w.needs_probe().then_some(&w.probe_action[..]),
        visual: w.needs_probe().then(|| w.visual()),
    };
    let r = c.calibrate(&call)?;
    let now = Instant::now();
    let rt = (now - t1).as_secs_f64() * 1e6;
    s.insert("end_to_end", (now - t0).as_secs_f64() * 1e6);
    s.insert("calibrate_round_trip", rt);
    s.insert("server", f64::from(r.trace.server_us));
    s.insert("calibration", f64::from(r.trace.calibration_us));
    s.insert("transport", rt - f64::from(r.trace.server_us));
    Ok(s)
}

fn websocket(w: &Workload, c: &mut bas_service::websocket::WsClient) -> Result<Sample> {
    let t0 = Instant::now();
    let r = c.calibrate(&w.base, w.h, w.d, w.instruction, w.mode)?;
    let e2e = t0.elapsed().as_secs_f64() * 1e6;
    Ok(Sample::from([
        ("end_to_end", e2e),
        ("server", r.server_us),
        ("calibration", r.calibration_us),
        ("transport", e2e - r.server_us),
    ]))
}

/// openpi-client (Python) against the WebSocket server at `addr`: the script runs the same
/// protocol and returns its samples.
fn openpi_client(a: &LatencyArgs, w: &Workload, addr: &str) -> Result<serde_json::Value> {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/openpi_client_baseline.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args([
            "--url",
            &format!("ws://{addr}"),
            "--chunks",
            &a.chunks.to_string(),
            "--passes",
            &a.passes.to_string(),
            "--warmup",
            &a.warmup.to_string(),
        ])
        .args(["--horizon", &w.h.to_string(), "--dim", &w.d.to_string(), "--mode", w.mode.as_str()])
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed (is openpi-client installed? pip install openpi-client):\n{}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("openpi baseline output")?;
    let get = |k: &str| {
        v[k].as_array()
            .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect::<Vec<f64>>())
            .unwrap_or_default()
    };
    let samples: Vec<Sample> = get("end_to_end")
        .into_iter()
        .zip(get("server"))
        .map(|(e, s)| Sample::from([("end_to_end", e), ("server", s), ("transport", e - s)]))
        .collect();
    Ok(summarize(&samples))
}

/// Runs the protocol with `one` producing one chunk's sample.
fn protocol(a: &LatencyArgs, mut one: impl FnMut() -> Result<Sample>) -> Result<Vec<Sample>> {
    let mut all = Vec::with_capacity(a.chunks * a.passes);
    for _ in 0..a.passes {
        for _ in 0..a.warmup {
            one()?;
        }
        for _ in 0..a.chunks {
            all.push(one()?);
        }
    }
    Ok(all)
}

fn summarize(samples: &[Sample]) -> serde_json::Value {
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

/// CPU seconds (user + system) a process has used so far.
fn cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    let after = stat.rsplit_once(')').map(|(_, r)| r).context("unexpected /proc stat format")?;
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|u| u.parse::<f64>().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|s| s.parse::<f64>().ok()).unwrap_or(0.0);
    let hz = std::process::Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse::<f64>().ok())
        .unwrap_or(100.0);
    Ok(ticks / hz)
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    let BenchCommand::Latency(a) = cmd;
    if a.chunks < 200 || a.passes < 3 {
        tracing::warn!(
            "fewer than 200 chunks x 3 passes: not a complete run of the reference's protocol"
        );
    }
    let w = Workload::new(&a)?;
    let (ckpt, _) = load_checkpoint(a.checkpoint.as_deref())?;
    let cal = Arc::new(Calibrator::new(ckpt, None, GateConfig::default())?);
    let mut transports = serde_json::Map::new();
    let names: Vec<String> =
        a.transport.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
    for name in &names {
        let summary = match name.as_str() {
            "inproc" => summarize(&protocol(&a, || inproc(&w, &cal))?),
            "ipc" => {
                let service = format!("bas/bench-{}", std::process::id());
                let exe = std::env::current_exe()?;
                let mut cmd = std::process::Command::new(exe);
                cmd.args(["serve", "--service", &service, "--wait", &a.wait])
                    .stderr(std::process::Stdio::null());
                if let Some(c) = &a.checkpoint {
                    cmd.arg("--checkpoint").arg(c);
                }
                let mut child = cmd.spawn().context("starting bas serve")?;
                let result = (|| -> Result<serde_json::Value> {
                    let mut client = Client::connect(
                        &service,
                        ClientOptions {
                            timeout: Duration::from_secs(20),
                            ..ClientOptions::default()
                        },
                    )?;
                    let mut s = summarize(&protocol(&a, || ipc(&w, &mut client))?);
                    s["wait"] = a.wait.clone().into();
                    if a.idle_secs > 0.0 {
                        let c0 = cpu_seconds(child.id())?;
                        let t0 = Instant::now();
                        std::thread::sleep(Duration::from_secs_f64(a.idle_secs));
                        let used = cpu_seconds(child.id())? - c0;
                        s["idle_cpu_percent"] = (100.0 * used / t0.elapsed().as_secs_f64()).into();
                    }
                    Ok(s)
                })();
                let _ = std::process::Command::new("kill")
                    .args(["-TERM", &child.id().to_string()])
                    .status();
                let _ = child.wait();
                result?
            }
            "websocket" | "openpi" => {
                if w.needs_probe() {
                    bail!(
                        "the websocket baseline serves frozen, core and random (no probe path); use --mode core"
                    );
                }
                let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
                let addr = listener.local_addr()?.to_string();
                let stop = Arc::new(AtomicBool::new(false));
                let (cal2, stop2) = (cal.clone(), stop.clone());
                let meta = rmpv::Value::Map(vec![(
                    rmpv::Value::from("server"),
                    rmpv::Value::from("bas websocket baseline"),
                )]);
                let server = std::thread::spawn(move || {
                    bas_service::websocket::serve(listener, cal2, meta, stop2)
                });
                let s = if name == "websocket" {
                    (|| -> Result<serde_json::Value> {
                        let mut client = bas_service::websocket::WsClient::connect(&addr)?;
                        Ok(summarize(&protocol(&a, || websocket(&w, &mut client))?))
                    })()
                } else {
                    openpi_client(&a, &w, &addr)
                };
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                let _ = server.join();
                s?
            }
            other => {
                bail!("unknown transport `{other}`, expected inproc, ipc, websocket or openpi")
            }
        };
        transports.insert(name.clone(), summary);
    }
    let p50 = |t: &str| transports.get(t).and_then(|v| v["end_to_end"]["p50_us"].as_f64());
    let mut ratios = serde_json::Map::new();
    for baseline in ["websocket", "openpi"] {
        for fast in ["ipc", "inproc"] {
            if let (Some(b), Some(f)) = (p50(baseline), p50(fast)) {
                ratios.insert(format!("{baseline}_p50_over_{fast}_p50"), (b / f).into());
            }
        }
    }
    let first = names.first().and_then(|n| transports.get(n)).cloned().unwrap_or_default();
    let report = serde_json::json!({
        "protocol": { "chunks_per_pass": a.chunks, "passes": a.passes, "warmup_per_pass": a.warmup, "shape": [w.h, w.d], "mode": w.mode, "image": if w.needs_probe() { Some(a.image) } else { None }, "complete": a.chunks >= 200 && a.passes >= 3 },
        "machine": { "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0) },
        "end_to_end": first["end_to_end"],
        "transports": transports,
        "ratios": ratios,
    });
    println!("| transport | stage | p50 us | p95 us |");
    println!("|---|---|---|---|");
    for (name, t) in report["transports"].as_object().into_iter().flatten() {
        for (stage, v) in t.as_object().into_iter().flatten().filter(|(_, v)| v.is_object()) {
            println!(
                "| {name} | {stage} | {:.1} | {:.1} |",
                v["p50_us"].as_f64().unwrap_or(f64::NAN),
                v["p95_us"].as_f64().unwrap_or(f64::NAN)
            );
        }
        if let Some(c) = t.get("idle_cpu_percent") {
            println!("| {name} | idle CPU | {c:.2}% | |");
        }
    }
    for (k, v) in &ratios {
        println!("{k}: {:.1}", v.as_f64().unwrap_or(f64::NAN));
    }
    if let Some(p) = &a.json {
        super::write_json(p, &report)?;
    }
    Ok(())
}
