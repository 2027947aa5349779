//! `bas proxy`: an OpenPI-compatible WebSocket policy server in front of an upstream OpenPI
//! server, calibrating its `actions` with each observation's `prompt` (`bas_service::proxy`).

use anyhow::Result;
use bas_gate::{Calibrator, GateConfig};
use bas_service::config::load_checkpoint;
use bas_service::proxy::{self, ProxyConfig};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct ProxyArgs {
    #[command(flatten)]
    pub proxy: ProxyConfig,
    /// Checkpoint directory (default: the embedded default).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
}

pub fn run(a: ProxyArgs) -> Result<()> {
    let (ckpt, info) = load_checkpoint(a.checkpoint.as_deref())?;
    let calibrator = Calibrator::new(ckpt, a.minilm_dir.as_deref(), GateConfig::default())?;
    Ok(proxy::serve(a.proxy, calibrator, info)?)
}
