//! `bas bench latency`: the reference's latency protocol (`bas_service::bench`) over the
//! in-process calibrator, the shared-memory service and the WebSocket baseline in one run.

use anyhow::{Context, Result, bail};
use bas_gate::{Calibrator, GateConfig};
use bas_service::bench::{self, Protocol, Workload, ratios, summarize};
use bas_service::config::load_checkpoint;
use clap::{Args, Subcommand};
use std::path::PathBuf;
use std::sync::Arc;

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

/// The openpi-client baseline script, run with the system's python3.
fn openpi_script() -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/openpi_client_baseline.py")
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
            "ipc" => {
                let exe = std::env::current_exe()?;
                let wait = a.wait.parse()?;
                bench::ipc(&exe, a.checkpoint.as_deref(), wait, &p, &w, a.idle_secs)?
            }
            "websocket" => bench::websocket(&cal, &p, &w, None)?,
            "openpi" => bench::websocket(&cal, &p, &w, Some(&openpi_script()))?,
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
