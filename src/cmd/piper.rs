//! `bas piper`: drive a PiPER over CAN (status, enable, disable, home, run chunks, optionally
//! calibrated through the service and recorded to MCAP), emulate one, and print its frames.
//! A bus is `socketcan:IFACE` (a real arm on can0) or `virtual:NAME` (the shared-memory bus the
//! emulator runs on); a bare NAME is a virtual bus.

use anyhow::{Context, Result};
use bas_piper::CanFrame;
use bas_piper::bus::{self, BusOptions};
use bas_piper::codec::{CodecOptions, Message};
use bas_piper::driver::{self, Driver, DriverConfig};
use bas_piper::emulator::{ArmBody, Kinematic, REST};
use bas_piper::executor::JointChunk;
use bas_piper::plan::{Motion, RunOptions, RunPlan};
use bas_piper::record::PiperRecorder;
use bas_piper::run::{ChunkCalibration, ChunkError, HOME_PERIOD};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Subcommand)]
pub enum PiperCommand {
    /// Print what the arm reports (joints, gripper, status, enable bits, limits, firmware, the age
    /// of each) as JSON, without moving it.
    Status {
        #[command(flatten)]
        bus: BusOptions,
        /// How long to listen to feedback.
        #[arg(long, default_value_t = 200)]
        listen_ms: u64,
    },
    /// Enable all joints and the gripper (verified), set joint-streaming mode; the arm then holds.
    Enable {
        #[command(flatten)]
        bus: BusOptions,
        #[arg(long, default_value_t = 5000)]
        timeout_ms: u64,
    },
    /// Take the torque off all joints. THE ARM FALLS unless it is supported.
    Disable {
        #[command(flatten)]
        bus: BusOptions,
        /// Confirms the arm is resting or held, so losing torque does not drop it.
        #[arg(long)]
        arm_is_supported: bool,
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
    },
    /// Move to a joint pose (default: all zero, the PiPER's home) under the velocity limit.
    Home {
        #[command(flatten)]
        bus: BusOptions,
        #[command(flatten)]
        motion: Motion,
        /// Six joint angles in rad, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "0,0,0,0,0,0",
            allow_negative_numbers = true
        )]
        pose: Vec<f64>,
        /// Gripper opening, m.
        #[arg(long, default_value_t = 0.0)]
        gripper: f64,
        /// Done when every joint is this close, rad.
        #[arg(long, default_value_t = 0.01)]
        tolerance: f64,
        #[arg(long, default_value_t = 30.0)]
        timeout_s: f64,
    },
    /// Execute action chunks from a JSON file (joint rows, or end-effector deltas through the IK),
    /// optionally calibrating each through a running `bas serve` first, and report the timing.
    Run(RunArgs),
    /// Put a fault on a virtual bus (for testing recovery): every other endpoint sees it.
    Inject {
        #[command(flatten)]
        bus: BusOptions,
        #[arg(value_enum)]
        fault: Fault,
    },
    /// Run a virtual PiPER (an emulator) on a virtual bus until SIGINT/SIGTERM.
    Emulate(EmulateArgs),
    /// Decode frames given as ID#HEX (can-utils notation) into typed messages (JSON, SI units).
    Decode {
        /// Frames, e.g. 2A5#0001E240FFF6050F
        #[arg(required = true)]
        frames: Vec<String>,
        #[command(flatten)]
        codec: CodecOptions,
    },
    /// Encode typed messages (JSON, SI units) into ID#HEX frames.
    Encode {
        /// Messages, e.g. '{"Enable":{"motor":7,"enable":true}}' or '{"JointTarget":{"pair":0,"a":0.1,"b":-0.2}}'
        #[arg(required = true)]
        messages: Vec<String>,
        #[command(flatten)]
        codec: CodecOptions,
    },
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Fault {
    BusOff,
    ErrorFrame,
}

#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub bus: BusOptions,
    #[command(flatten)]
    pub motion: Motion,
    #[command(flatten)]
    pub plan: RunOptions,
    /// Calibrate each chunk through this `bas serve` service first.
    #[arg(long)]
    pub service: Option<String>,
    /// The instruction the chunks were made for (needed with --service).
    #[arg(long)]
    pub instruction: Option<String>,
    /// Calibration mode with --service: core | random | frozen.
    #[arg(long, default_value = "core")]
    pub mode: String,
    /// Record joint states, commands and timing to this MCAP file (opens in Foxglove).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Write the timing report (JSON) here as well as printing it.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

#[derive(Args, Clone, Debug)]
pub struct EmulateArgs {
    #[command(flatten)]
    pub bus: BusOptions,
    #[command(flatten)]
    pub config: bas_piper::emulator::EmulatorConfig,
    // The arm's body in physics (the `sim` feature); without it the emulator is kinematic.
    #[cfg(feature = "sim")]
    #[command(flatten)]
    pub physics: bas_sim::emulated::PhysicsOptions,
}

/// The emulated arm's body and how it is described: in physics with `--physics TASK` (the `sim`
/// feature), kinematic otherwise.
#[cfg(feature = "sim")]
fn emulated_body(a: &EmulateArgs) -> Result<(Box<dyn ArmBody>, String)> {
    Ok(match a.physics.arm()? {
        Some(arm) => {
            let task = a.physics.physics.clone().unwrap_or_default();
            (Box::new(arm), format!("physics: {task}"))
        }
        None => (Box::new(Kinematic::at(REST)), "kinematic".into()),
    })
}

#[cfg(not(feature = "sim"))]
fn emulated_body(_: &EmulateArgs) -> Result<(Box<dyn ArmBody>, String)> {
    Ok((Box::new(Kinematic::at(REST)), "kinematic".into()))
}

pub fn run(cmd: PiperCommand) -> Result<()> {
    match cmd {
        PiperCommand::Emulate(a) => {
            use bas_piper::emulator::Emulator;
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
                signal_hook::flag::register(sig, stop.clone())?;
            }
            let (body, what) = emulated_body(&a)?;
            tracing::info!(bus = %a.bus.bus, "emulating a PiPER (virtual arm, {what})");
            Emulator::with_body(a.bus.open()?, a.config, body).run(&stop)?;
        }
        PiperCommand::Status { bus, listen_ms } => {
            let (obs, _) = driver::observe(
                bus.open()?,
                Duration::from_millis(listen_ms),
                Duration::from_secs(1),
            )?;
            println!("{}", serde_json::to_string_pretty(&obs)?);
        }
        PiperCommand::Enable { bus, timeout_ms } => {
            let cfg = DriverConfig {
                enable_timeout: Duration::from_millis(timeout_ms),
                ..DriverConfig::default()
            };
            let (state, _) = driver::enable(bus.open()?, &cfg)?;
            tracing::info!("enabled; the arm holds in joint-streaming mode");
            println!("{}", serde_json::to_string_pretty(&state)?);
        }
        PiperCommand::Disable { bus, arm_is_supported, timeout_ms } => {
            anyhow::ensure!(
                arm_is_supported,
                "refusing to disable: the arm falls when its torque goes off; support it and pass --arm-is-supported"
            );
            let (state, _) = driver::disable(bus.open()?, Duration::from_millis(timeout_ms))?;
            println!("{}", serde_json::to_string_pretty(&state)?);
        }
        PiperCommand::Home { bus, motion, pose, gripper, tolerance, timeout_s } => {
            home(&bus, &motion, &pose, gripper, tolerance, timeout_s)?
        }
        PiperCommand::Run(a) => run_chunks(&a)?,
        PiperCommand::Inject { bus, fault } => {
            let b = bus::open_virtual(&bus.bus)?;
            match fault {
                Fault::BusOff => b.inject_bus_off()?,
                Fault::ErrorFrame => b.inject_error_frame()?,
            }
            // Stay a moment so the subscribers have the sample before this endpoint goes.
            std::thread::sleep(Duration::from_millis(50));
        }
        PiperCommand::Decode { frames, codec } => {
            let c = codec.codec()?;
            for s in frames {
                let f = CanFrame::parse(&s)?;
                let m = c.decode(&f).with_context(|| format!("decoding {s}"))?;
                println!("{f}  {}", serde_json::to_string(&m)?);
            }
        }
        PiperCommand::Encode { messages, codec } => {
            let c = codec.codec()?;
            for s in messages {
                let m: Message = serde_json::from_str(&s).with_context(|| {
                    format!("`{s}` is not a message (see `bas piper decode` output for the shape)")
                })?;
                println!("{}", c.encode(&m).with_context(|| format!("encoding {s}"))?);
            }
        }
    }
    Ok(())
}

fn home(
    bus: &BusOptions,
    motion: &Motion,
    pose: &[f64],
    gripper: f64,
    tolerance: f64,
    timeout_s: f64,
) -> Result<()> {
    let target: [f64; 6] = pose
        .try_into()
        .map_err(|_| anyhow::anyhow!("--pose: expected 6 joint angles, got {}", pose.len()))?;
    let d = Driver::start(bus.open()?, motion.driver_config(HOME_PERIOD)?)?;
    let homed = bas_piper::run::home(&d, target, gripper, tolerance, timeout_s)?;
    tracing::info!(
        "home reached in {:.2} s (max joint error {:.4} rad)",
        homed.seconds,
        homed.max_error_rad
    );
    println!("{}", serde_json::to_string_pretty(&d.state())?);
    d.shutdown();
    Ok(())
}

fn run_chunks(a: &RunArgs) -> Result<()> {
    let plan = RunPlan::load(&a.plan, &a.motion)?;
    let mode: bas_gate::Mode = a.mode.parse()?;
    let calibrate = match &a.service {
        Some(service) => {
            let instruction = a
                .instruction
                .clone()
                .context("--service needs --instruction (the text the chunks were made for)")?;
            let client =
                bas_service::Client::connect(service, bas_service::ClientOptions::default())
                    .with_context(|| {
                        format!("connecting to the calibration service `{service}`")
                    })?;
            Some(service_calibrate(Box::new(client), instruction, mode))
        }
        None => None,
    };
    let recorder = a.record.as_deref().map(PiperRecorder::create).transpose()?;
    let report = plan.execute(a.bus.open()?, recorder, calibrate)?;
    if let Some(p) = &a.report {
        crate::cmd::write_json(p, &report)?;
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    if let (Some(false), Some(e)) = (report.target_reached, report.final_error_rad) {
        eprintln!(
            "warning: the last target was not reached within {} s of holding it: largest joint error {e:.4} rad (tolerance {} rad)",
            bas_piper::run::SETTLE.as_secs_f64(),
            bas_piper::run::REACHED_TOLERANCE_RAD
        );
    }
    Ok(report.check()?)
}

/// Each chunk through `bas serve` (the service works in f32 rows of 7).
/// The run's chunk calibration through any `bas_gate::Calibrate` (here the service's client):
/// chunk `k` (joint or end-effector rows) goes in as an H x 7 request of `mode` under `instruction`.
fn service_calibrate(
    mut calibrator: Box<dyn bas_gate::Calibrate + Send>,
    instruction: String,
    mode: bas_gate::Mode,
) -> ChunkCalibration {
    Box::new(move |k, chunk| -> Result<JointChunk, ChunkError> {
        let flat: Vec<f32> = chunk.iter().flatten().map(|&v| v as f32).collect();
        let base = bas_core::ActionChunk::new(chunk.len(), 7, flat)?;
        let req = bas_gate::Request {
            mode,
            chunk_index: k as u64,
            ..bas_gate::Request::core(&base, &instruction)
        };
        let out = calibrator.calibrate(&req)?;
        Ok(out
            .action
            .as_slice()
            .chunks(7)
            .map(|r| std::array::from_fn(|i| f64::from(r[i])))
            .collect())
    })
}
