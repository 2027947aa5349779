//! The `bas` command: argument parsing and wiring; the work lives in the library crates.

// The flags' doc comments are clap's --help text (`control[:K]`, `[gate]`), not rustdoc links.
#![allow(rustdoc::broken_intra_doc_links)]

mod cmd;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "bas",
    version,
    about = "Task-semantic action calibration for frozen VLA policies (BAS-VLA)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train the breaking-centered core r_theta on triplet records.
    Train(cmd::train::TrainArgs),
    /// Calibrate the clean, control and break base actions of every record.
    Calibrate(cmd::calibrate::CalibrateArgs),
    #[cfg(feature = "torch-import")]
    /// Import the reference implementation's PyTorch artifacts into a bas checkpoint.
    ImportReference(cmd::import::ImportArgs),
    /// Triplet record tools.
    Records {
        #[command(subcommand)]
        command: cmd::synth::RecordsCommand,
    },
    /// Serve calibration over iceoryx2 shared memory (request/response).
    Serve(cmd::serve::ServeArgs),
    /// Ask a running `bas serve` for its metadata and latency statistics.
    Info(cmd::info::InfoArgs),
    /// OpenPI-compatible WebSocket server that calibrates an upstream OpenPI server's actions.
    Proxy(cmd::proxy::ProxyArgs),
    /// The PiPER arm's CAN frames.
    Piper {
        #[command(subcommand)]
        command: cmd::piper::PiperCommand,
    },
    #[cfg(feature = "sim")]
    /// The simulator: tasks, renders, recordings, the scripted expert.
    Sim {
        #[command(subcommand)]
        command: cmd::sim::SimCommand,
    },
    #[cfg(feature = "sim")]
    /// An evaluation campaign of the reference carrier in simulation, calibrated through the service.
    Eval(cmd::eval::EvalArgs),
    #[cfg(feature = "sim")]
    /// What a Ray worker runs: some episodes of a campaign planned by `bas eval --executor ray`.
    EvalShard(cmd::shard::ShardArgs),
    #[cfg(feature = "sim")]
    /// Markdown tables (the paper's shapes) from a campaign directory.
    Report(cmd::report::ReportArgs),
    /// Latency measurements (the reference's protocol).
    Bench {
        #[command(subcommand)]
        command: cmd::bench::BenchCommand,
    },
    #[cfg(feature = "sim")]
    /// End to end in a few seconds: synthetic records -> train -> calibrate -> table.
    Demo(cmd::demo::DemoArgs),
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match Cli::parse().command {
        Command::Train(a) => cmd::train::run(a),
        Command::Calibrate(a) => cmd::calibrate::run(a),
        #[cfg(feature = "torch-import")]
        Command::ImportReference(a) => cmd::import::run(a),
        Command::Records { command } => cmd::synth::run(command),
        #[cfg(feature = "sim")]
        Command::Demo(a) => cmd::demo::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Proxy(a) => cmd::proxy::run(a),
        Command::Piper { command } => cmd::piper::run(command),
        #[cfg(feature = "sim")]
        Command::Sim { command } => cmd::sim::run(command),
        Command::Bench { command } => cmd::bench::run(command),
        #[cfg(feature = "sim")]
        Command::Eval(a) => cmd::eval::run(a),
        #[cfg(feature = "sim")]
        Command::EvalShard(a) => cmd::shard::run(a),
        #[cfg(feature = "sim")]
        Command::Report(a) => cmd::report::run(a),
    }
}
