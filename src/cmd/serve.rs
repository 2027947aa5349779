//! `bas serve`: the calibration service over iceoryx2 until SIGINT/SIGTERM; SIGHUP reloads.

use anyhow::{Context, Result};
use bas_service::config::{ServeFile, ServeSettings};
use bas_service::{Control, Handler, Server};
use clap::Args;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args, Clone, Debug, Default)]
pub struct ServeArgs {
    /// TOML file with the same keys as these flags (flags win), plus a [gate] table.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub flags: ServeFile,
}

impl ServeArgs {
    /// The flags over the `--config` file over the defaults.
    pub fn settings(&self) -> Result<ServeSettings> {
        let file = self.config.as_deref().map(ServeFile::load).transpose()?.unwrap_or_default();
        Ok(self.flags.clone().over(file).settings()?)
    }
}

pub fn run(args: ServeArgs) -> Result<()> {
    let s = args.settings()?;
    let (cal, ckpt_info) = s.calibrator()?;
    let mut server = Server::start(s.server.clone(), Handler::new(cal, s.info(ckpt_info)))?;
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
