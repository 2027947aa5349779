use anyhow::{Context, Result};
use bas_core::checkpoint::Checkpoint;
use bas_gate::{Calibrator, GateConfig};
use bas_service::{Control, Handler, Server, ServerConfig, ServerInfo, WaitStrategy};
use clap::Args;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The embedded default checkpoint (assets/default-checkpoint; README says how it was made).
const DEFAULT_META: &[u8] = include_bytes!("../../assets/default-checkpoint/calibrator.json");
const DEFAULT_WEIGHTS: &[u8] =
    include_bytes!("../../assets/default-checkpoint/calibrator.safetensors");
pub const DEFAULT_SERVICE: &str = "bas/calibrate";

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

#[derive(Deserialize, Default, Debug)]
#[serde(deny_unknown_fields)]
struct ServeFile {
    checkpoint: Option<PathBuf>,
    service: Option<String>,
    max_clients: Option<usize>,
    wait: Option<String>,
    spin_window_us: Option<u64>,
    poll_ms: Option<u64>,
    max_request_bytes: Option<usize>,
    residual_scale: Option<f32>,
    minilm_dir: Option<PathBuf>,
    gate: Option<GateConfig>,
}

/// Everything `bas serve` runs with, after flags, file and defaults are merged.
#[derive(Clone, Debug)]
pub struct ServeSettings {
    pub checkpoint: Option<PathBuf>,
    pub server: ServerConfig,
    pub max_request_bytes: usize,
    pub residual_scale: f32,
    pub minilm_dir: Option<PathBuf>,
    pub gate: GateConfig,
}

impl ServeArgs {
    pub fn settings(&self) -> Result<ServeSettings> {
        let file: ServeFile = match &self.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading {}", p.display()))?;
                toml::from_str(&text)
                    .with_context(|| format!("{}: invalid serve config", p.display()))?
            }
            None => ServeFile::default(),
        };
        let wait: WaitStrategy =
            self.wait.clone().or(file.wait).unwrap_or_else(|| "hybrid".into()).parse()?;
        let max_clients = self.max_clients.or(file.max_clients).unwrap_or(16);
        anyhow::ensure!(
            (1..=256).contains(&max_clients),
            "max_clients {max_clients}: expected 1..=256"
        );
        Ok(ServeSettings {
            checkpoint: self.checkpoint.clone().or(file.checkpoint),
            server: ServerConfig {
                service: self
                    .service
                    .clone()
                    .or(file.service)
                    .unwrap_or_else(|| DEFAULT_SERVICE.into()),
                max_clients,
                wait,
                spin_window: Duration::from_micros(
                    self.spin_window_us.or(file.spin_window_us).unwrap_or(500),
                ),
                poll_interval: Duration::from_millis(
                    self.poll_ms.or(file.poll_ms).unwrap_or(100).max(1),
                ),
            },
            max_request_bytes: self
                .max_request_bytes
                .or(file.max_request_bytes)
                .unwrap_or(16 << 20),
            residual_scale: self.residual_scale.or(file.residual_scale).unwrap_or(1.0),
            minilm_dir: self.minilm_dir.clone().or(file.minilm_dir),
            gate: file.gate.unwrap_or_default(),
        })
    }
}

/// The served checkpoint: from its directory, or the embedded default.
pub fn load_checkpoint(dir: Option<&Path>) -> Result<(Checkpoint, serde_json::Value)> {
    let (meta, ckpt, source) = match dir {
        Some(d) => {
            let meta = std::fs::read(d.join(bas_core::checkpoint::META_FILE))
                .with_context(|| format!("reading {}", d.display()))?;
            (meta, Checkpoint::load(d)?, d.display().to_string())
        }
        None => (
            DEFAULT_META.to_vec(),
            Checkpoint::from_bytes(DEFAULT_META, DEFAULT_WEIGHTS, Path::new("<embedded default>"))?,
            "embedded default".to_string(),
        ),
    };
    let m = &ckpt.meta;
    let info = serde_json::json!({
        "source": source,
        "id": &bas_core::records::sha256_hex(&meta)[..16],
        "layout": m.layout,
        "action_dim": m.action_dim,
        "feature_dim": m.feature_dim,
        "hidden_dim": m.hidden_dim,
        "delta_scale": m.delta_scale,
        "encoder": m.encoder.id(),
        "action_space": m.action_space,
        "action_normalization": m.action_normalization,
        "provenance": m.provenance,
    });
    Ok((ckpt, info))
}

pub fn calibrator(s: &ServeSettings) -> Result<(Arc<Calibrator>, serde_json::Value)> {
    let (ckpt, info) = load_checkpoint(s.checkpoint.as_deref())?;
    let cal = Calibrator::new(ckpt, s.minilm_dir.as_deref(), s.gate.clone())?
        .with_residual_scale(s.residual_scale)?;
    Ok((Arc::new(cal), info))
}

pub fn run(args: ServeArgs) -> Result<()> {
    let s = args.settings()?;
    let (cal, ckpt_info) = calibrator(&s)?;
    let info = ServerInfo {
        protocol_version: bas_service::wire::PROTOCOL_VERSION,
        service: s.server.service.clone(),
        checkpoint: ckpt_info,
        modes: bas_gate::calibrator::MODES.iter().map(|m| m.as_str()).collect(),
        gate: s.gate.clone(),
        max_clients: s.server.max_clients,
        max_request_bytes: s.max_request_bytes,
        wait: format!("{:?}", s.server.wait).to_lowercase(),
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
        Arc::new(move || calibrator(&reload_settings).map_err(|e| format!("{e:#}")));
    server.run(&control, Some(reloader))?;
    Ok(())
}
