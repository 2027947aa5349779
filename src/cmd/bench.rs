//! `bas bench latency`: the reference's latency protocol (`bas_service::bench`) over the
//! in-process calibrator, the shared-memory service and the WebSocket baseline in one run.

use anyhow::Result;
use bas_service::bench::{LatencyOptions, table};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// p50/p95 latency per stage and end to end, per transport.
    Latency(LatencyArgs),
    /// The `floor` transport's other process: echoes each 8 bytes from stdin to stdout.
    #[command(hide = true)]
    PipeEcho,
}

#[derive(Args, Clone, Debug)]
pub struct LatencyArgs {
    #[command(flatten)]
    pub options: LatencyOptions,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    let a = match cmd {
        BenchCommand::Latency(a) => a,
        BenchCommand::PipeEcho => return Ok(bas_service::bench::pipe_echo()?),
    };
    // The openpi-client baseline script, run with the system's python3.
    let openpi =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/openpi_client_baseline.py");
    let report = a.options.run(&std::env::current_exe()?, &openpi)?;
    print!("{}", table(&report));
    if let Some(p) = &a.json {
        super::write_json(p, &report)?;
    }
    Ok(())
}
