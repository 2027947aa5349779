//! `bas bench latency`: the reference's latency protocol (`bas_service::bench`) over the
//! in-process calibrator, the shared-memory service and the WebSocket baseline in one run.

use bas_service::config::load_checkpoint;
use anyhow::{Context, Result, bail};
use bas_gate::{Calibrator, GateConfig};
use bas_service::bench::{Protocol, Sample, Workload, ratios, summarize};
use bas_service::process::{Servers, cpu_seconds};
use bas_service::{Client, ClientOptions};
use clap::{Args, Subcommand};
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

/// openpi-client (Python) against the WebSocket server at `addr`: the script runs the same
/// protocol and returns its samples.
fn openpi_client(p: &Protocol, w: &Workload, addr: &str) -> Result<serde_json::Value> {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/openpi_client_baseline.py");
    let count = |n: usize| n.to_string();
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args(["--url", &format!("ws://{addr}"), "--chunks", &count(p.chunks_per_pass)])
        .args(["--passes", &count(p.passes), "--warmup", &count(p.warmup_per_pass)])
        .args(["--horizon", &count(w.horizon), "--dim", &count(w.dim), "--mode", w.mode.as_str()])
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

/// The shared-memory service: a `bas serve` child on a private service name.
fn ipc(a: &LatencyArgs, p: &Protocol, w: &Workload) -> Result<serde_json::Value> {
    let service = format!("bas/bench-{}", std::process::id());
    let mut servers = Servers::default();
    let pid = servers
        .spawn(
            &std::env::current_exe()?,
            &service,
            a.checkpoint.as_deref(),
            &["--wait".as_ref(), a.wait.as_ref()],
        )
        .context("starting bas serve")?;
    let opts = ClientOptions { timeout: Duration::from_secs(20), ..ClientOptions::default() };
    let mut client = Client::connect(&service, opts)?;
    let mut s = summarize(&p.run(|| w.ipc(&mut client))?);
    s["wait"] = a.wait.clone().into();
    if a.idle_secs > 0.0 {
        let (c0, t0) = (cpu_seconds(pid)?, Instant::now());
        std::thread::sleep(Duration::from_secs_f64(a.idle_secs));
        let used = cpu_seconds(pid)? - c0;
        s["idle_cpu_percent"] = (100.0 * used / t0.elapsed().as_secs_f64()).into();
    }
    Ok(s)
}

/// The WebSocket baseline server on an ephemeral port, measured by the Rust client or openpi's.
fn websocket(
    name: &str,
    cal: &Arc<Calibrator>,
    p: &Protocol,
    w: &Workload,
) -> Result<serde_json::Value> {
    if w.needs_probe() {
        bail!(
            "the websocket baseline serves frozen, core and random (no probe path); use --mode core"
        );
    }
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    let addr = listener.local_addr()?.to_string();
    let stop = Arc::new(AtomicBool::new(false));
    let (cal, stop2) = (cal.clone(), stop.clone());
    let meta = rmpv::Value::Map(vec![("server".into(), "bas websocket baseline".into())]);
    let server =
        std::thread::spawn(move || bas_service::websocket::serve(listener, cal, meta, stop2));
    let s = if name == "websocket" {
        bas_service::websocket::WsClient::connect(&addr)
            .and_then(|mut c| p.run(|| w.websocket(&mut c)))
            .map(|v| summarize(&v))
            .map_err(anyhow::Error::from)
    } else {
        openpi_client(p, w, &addr)
    };
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = server.join();
    s
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    let BenchCommand::Latency(a) = cmd;
    let p = Protocol { chunks_per_pass: a.chunks, passes: a.passes, warmup_per_pass: a.warmup };
    if !p.is_complete() {
        tracing::warn!(
            "fewer than 200 chunks x 3 passes: not a complete run of the reference's protocol"
        );
    }
    let (h, d) = a
        .shape
        .split_once('x')
        .and_then(|(h, d)| Some((h.parse().ok()?, d.parse().ok()?)))
        .filter(|&(h, d): &(usize, usize)| h > 0 && d > 0)
        .context("--shape must look like 10x7")?;
    let w = Workload::new(h, d, a.image, a.mode.parse()?)?;
    let (ckpt, _) = load_checkpoint(a.checkpoint.as_deref())?;
    let cal = Arc::new(Calibrator::new(ckpt, None, GateConfig::default())?);
    let mut transports = serde_json::Map::new();
    let names: Vec<String> =
        a.transport.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
    for name in &names {
        let summary = match name.as_str() {
            "inproc" => summarize(&p.run(|| w.inproc(&cal))?),
            "ipc" => ipc(&a, &p, &w)?,
            "websocket" | "openpi" => websocket(name, &cal, &p, &w)?,
            other => {
                bail!("unknown transport `{other}`, expected inproc, ipc, websocket or openpi")
            }
        };
        transports.insert(name.clone(), summary);
    }
    let ratios = ratios(&transports);
    let first = names.first().and_then(|n| transports.get(n)).cloned().unwrap_or_default();
    let report = serde_json::json!({
        "protocol": { "chunks_per_pass": a.chunks, "passes": a.passes, "warmup_per_pass": a.warmup, "shape": [h, d], "mode": w.mode, "image": if w.needs_probe() { Some(a.image) } else { None }, "complete": p.is_complete() },
        "machine": { "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0) },
        "end_to_end": first["end_to_end"],
        "transports": transports,
        "ratios": ratios,
    });
    println!("| transport | stage | p50 us | p95 us |");
    println!("|---|---|---|---|");
    for (name, t) in report["transports"].as_object().into_iter().flatten() {
        for (stage, v) in t.as_object().into_iter().flatten().filter(|(_, v)| v.is_object()) {
            let us = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            println!("| {name} | {stage} | {:.1} | {:.1} |", us("p50_us"), us("p95_us"));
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
