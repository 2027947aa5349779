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
    /// The OpenPI policy server to forward to, e.g. ws://127.0.0.1:8000
    #[arg(long)]
    pub upstream: String,
    /// Where openpi clients connect, e.g. 127.0.0.1:8001. Beyond loopback, set --token.
    #[arg(long, default_value = "127.0.0.1:8001")]
    pub listen: String,
    /// Checkpoint directory (default: the embedded default).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// frozen | core | random
    #[arg(long, default_value = "core")]
    pub mode: String,
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
    /// Most clients served at once (each holds a thread and an upstream connection); more are
    /// answered HTTP 503.
    #[arg(long, default_value_t = 16)]
    pub max_clients: usize,
    /// Largest WebSocket message accepted from a client or the upstream, MiB.
    #[arg(long, default_value_t = 64)]
    pub max_message_mib: usize,
    /// Shared secret clients must send on the handshake (`Authorization: Api-Key TOKEN`, as
    /// openpi-client's `api_key` does, or `Bearer TOKEN`).
    #[arg(long, env = "BAS_PROXY_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

pub fn run(a: ProxyArgs) -> Result<()> {
    let cfg = ProxyConfig {
        upstream: a.upstream,
        listen: a.listen,
        mode: a.mode.parse()?,
        max_clients: a.max_clients,
        max_message_mib: a.max_message_mib,
        token: a.token,
    };
    let (ckpt, info) = load_checkpoint(a.checkpoint.as_deref())?;
    let calibrator = Calibrator::new(ckpt, a.minilm_dir.as_deref(), GateConfig::default())?;
    Ok(proxy::serve(cfg, calibrator, info)?)
}
