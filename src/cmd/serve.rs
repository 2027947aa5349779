//! `bas serve`: the calibration service over iceoryx2 until SIGINT/SIGTERM; SIGHUP reloads.

use anyhow::{Context, Result};
use bas_service::config::{ServeFile, ServeSettings};
use bas_service::{Control, Handler, Server, ServerInfo};
use clap::Args;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args, Clone, Debug, Default)]
pub struct ServeArgs {
    /// Checkpoint directory (default: the embedded default checkpoint).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// TOML file with the same keys as these flags (flags win), plus a [gate] table.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// iceoryx2 service name.
    #[arg(long)]
    pub service: Option<String>,
    /// Clients served at once; more are refused.
    #[arg(long)]
    pub max_clients: Option<usize>,
    /// spin | event | hybrid
    #[arg(long)]
    pub wait: Option<String>,
    /// Hybrid: how long to spin after a request before blocking (microseconds).
    #[arg(long)]
    pub spin_window_us: Option<u64>,
    /// Longest block between checks for stop and reload (milliseconds).
    #[arg(long)]
    pub poll_ms: Option<u64>,
    /// Largest request payload accepted (bytes).
    #[arg(long)]
    pub max_request_bytes: Option<usize>,
    /// lambda of the core (finite, >= 0).
    #[arg(long)]
    pub residual_scale: Option<f32>,
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
}

impl ServeArgs {
    /// The flags over the `--config` file over the defaults.
    pub fn settings(&self) -> Result<ServeSettings> {
        let flags = ServeFile {
            checkpoint: self.checkpoint.clone(),
            service: self.service.clone(),
            max_clients: self.max_clients,
            wait: self.wait.clone(),
            spin_window_us: self.spin_window_us,
            poll_ms: self.poll_ms,
            max_request_bytes: self.max_request_bytes,
            residual_scale: self.residual_scale,
            minilm_dir: self.minilm_dir.clone(),
            gate: None,
        };
        let file = self.config.as_deref().map(ServeFile::load).transpose()?.unwrap_or_default();
        Ok(flags.over(file).settings()?)
    }
}

pub fn run(args: ServeArgs) -> Result<()> {
    let s = args.settings()?;
    let (cal, ckpt_info) = s.calibrator()?;
    let info = ServerInfo {
        protocol_version: bas_service::wire::PROTOCOL_VERSION,
        service: s.server.service.clone(),
        checkpoint: ckpt_info,
        modes: bas_gate::calibrator::MODES.iter().map(|m| m.as_str()).collect(),
        gate: s.gate.clone(),
        max_clients: s.server.max_clients,
        max_request_bytes: s.max_request_bytes,
        wait: s.server.wait.as_str().to_string(),
        bas_version: env!("CARGO_PKG_VERSION"),
    };
    let mut server = Server::start(s.server.clone(), Handler::new(cal, info))?;
    let control = Control::default();
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, control.shutdown.clone())
            .context("installing the stop signal handler")?;
    }
    signal_hook::flag::register(signal_hook::consts::SIGHUP, control.reload.clone())
        .context("installing the SIGHUP handler")?;
    let reload_settings = s.clone();
    let reloader: bas_service::server::Reloader =
        Arc::new(move || reload_settings.calibrator().map_err(|e| e.to_string()));
    server.run(&control, Some(reloader))?;
    Ok(())
}
