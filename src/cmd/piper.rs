//! `bas piper`: drive a PiPER over CAN (status, enable, disable, home, run chunks, optionally
//! calibrated through the service and recorded to MCAP), emulate one, and print its frames.
//! A bus is `socketcan:IFACE` (a real arm on can0) or `virtual:NAME` (the shared-memory bus the
//! emulator runs on); a bare NAME is a virtual bus.

use anyhow::{Context, Result};
use bas_piper::CanFrame;
use bas_piper::bus::{CanBus, SocketCanBus, VirtualBus};
use bas_piper::codec::{Codec, FirmwareProfile, Message};
use bas_piper::driver::{self, Driver, DriverConfig};
use bas_piper::executor::{ChunkExecutor, ExecReport, JointChunk, PlanLimits};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum PiperCommand {
    /// Print what the arm reports (joints, gripper, status, enable bits, limits, firmware, the age
    /// of each) as JSON, without moving it.
    Status {
        #[command(flatten)]
        bus: BusArgs,
        /// How long to listen to feedback.
        #[arg(long, default_value_t = 200)]
        listen_ms: u64,
    },
    /// Enable all joints and the gripper (verified), set joint-streaming mode; the arm then holds.
    Enable {
        #[command(flatten)]
        bus: BusArgs,
        #[arg(long, default_value_t = 5000)]
        timeout_ms: u64,
    },
    /// Take the torque off all joints. THE ARM FALLS unless it is supported.
    Disable {
        #[command(flatten)]
        bus: BusArgs,
        /// Confirms the arm is resting or held, so losing torque does not drop it.
        #[arg(long)]
        arm_is_supported: bool,
        #[arg(long, default_value_t = 2000)]
        timeout_ms: u64,
    },
    /// Move to a joint pose (default: all zero, the PiPER's home) under the velocity limit.
    Home {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        motion: MotionArgs,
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
    /// Execute joint-space action chunks (rows of 6 joints in rad + gripper in m) from a JSON file,
    /// optionally calibrating each through a running `bas serve` first, and report the timing.
    Run(RunArgs),
    /// Put a fault on a virtual bus (for testing recovery): every other endpoint sees it.
    Inject {
        #[command(flatten)]
        bus: BusArgs,
        #[arg(value_enum)]
        fault: Fault,
    },
    /// Run a virtual PiPER (an emulator) on a virtual bus until SIGINT/SIGTERM.
    /// Run a virtual PiPER (an emulator) on a virtual bus until SIGINT/SIGTERM.
    Emulate(EmulateArgs),
    /// Decode frames given as ID#HEX (can-utils notation) into typed messages (JSON, SI units).
    Decode {
        /// Frames, e.g. 2A5#0001E240FFF6050F
        #[arg(required = true)]
        frames: Vec<String>,
        #[command(flatten)]
        codec: CodecArgs,
    },
    /// Encode typed messages (JSON, SI units) into ID#HEX frames.
    Encode {
        /// Messages, e.g. '{"Enable":{"motor":7,"enable":true}}' or '{"JointTarget":{"pair":0,"a":0.1,"b":-0.2}}'
        #[arg(required = true)]
        messages: Vec<String>,
        #[command(flatten)]
        codec: CodecArgs,
    },
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Fault {
    BusOff,
    ErrorFrame,
}

#[derive(Args, Clone, Debug)]
pub struct BusArgs {
    /// socketcan:IFACE (a real arm, e.g. socketcan:can0) or virtual:NAME (a bare NAME is virtual).
    #[arg(long, default_value = "virtual:piper0")]
    pub bus: String,
}

impl BusArgs {
    pub fn open(&self) -> Result<Box<dyn CanBus>> {
        Ok(match self.bus.split_once(':') {
            Some(("socketcan", iface)) => Box::new(SocketCanBus::open(iface)?),
            Some(("virtual", name)) => Box::new(VirtualBus::open(name)?),
            Some((kind, _)) => anyhow::bail!(
                "bus `{}`: unknown kind `{kind}`, expected socketcan:IFACE or virtual:NAME",
                self.bus
            ),
            None => Box::new(VirtualBus::open(&self.bus)?),
        })
    }
}

#[derive(Args, Clone, Debug)]
pub struct MotionArgs {
    /// Command rate, Hz.
    #[arg(long, default_value_t = 200.0)]
    pub rate_hz: f64,
    /// Per-step joint velocity limit, rad/s.
    #[arg(long, default_value_t = 1.0)]
    pub max_joint_speed: f64,
    /// Host watchdog: quick stop when no new target comes for this long. Default: three command
    /// periods of the run (`run`: 1 / --control-hz), at least 100 ms.
    #[arg(long)]
    pub watchdog_ms: Option<u64>,
    /// 0x151 speed, percent.
    #[arg(long, default_value_t = 50)]
    pub speed_percent: u8,
}

impl MotionArgs {
    /// The driver's configuration for targets that come every `target_period`. The watchdog must
    /// outlast at least two periods, or a target on time would trip it.
    fn config(&self, target_period: Duration) -> Result<DriverConfig> {
        anyhow::ensure!(
            self.rate_hz.is_finite() && (1.0..=1000.0).contains(&self.rate_hz),
            "--rate-hz {}: expected 1..=1000",
            self.rate_hz
        );
        anyhow::ensure!(
            self.max_joint_speed.is_finite()
                && self.max_joint_speed > 0.0
                && self.max_joint_speed <= 3.0,
            "--max-joint-speed {}: expected (0, 3] rad/s",
            self.max_joint_speed
        );
        anyhow::ensure!(
            (1..=100).contains(&self.speed_percent),
            "--speed-percent {}: expected 1..=100",
            self.speed_percent
        );
        let watchdog = match self.watchdog_ms {
            Some(ms) => {
                let need = 2 * target_period.as_millis();
                anyhow::ensure!(
                    u128::from(ms) >= need.max(10),
                    "--watchdog-ms {ms} cannot hold: a new target comes every {} ms, so the watchdog needs at least {} ms (two periods); raise it or leave it unset (three periods)",
                    target_period.as_millis(),
                    need.max(10)
                );
                Duration::from_millis(ms)
            }
            None => (3 * target_period).max(Duration::from_millis(100)),
        };
        Ok(DriverConfig {
            rate_hz: self.rate_hz,
            max_joint_speed_rad_s: self.max_joint_speed,
            watchdog,
            speed_percent: self.speed_percent,
            ..DriverConfig::default()
        })
    }
}

/// How often `home` sends its target.
const HOME_PERIOD: Duration = Duration::from_millis(10);

#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[command(flatten)]
    pub motion: MotionArgs,
    /// JSON: an array of chunks, each an array of rows [j1..j6 (rad), gripper (m)].
    #[arg(long)]
    pub chunks: PathBuf,
    /// Rows executed per second.
    #[arg(long, default_value_t = 10.0)]
    pub control_hz: f64,
    /// Rows of each chunk executed before the next (the LIBERO client runs 5 of 10); default all.
    #[arg(long)]
    pub execute_rows: Option<usize>,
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
    /// socketcan:IFACE or virtual:NAME (a bare NAME is virtual).
    #[arg(long, default_value = "virtual:piper0")]
    pub bus: String,
    /// Firmware version the emulated arm reports.
    #[arg(long, default_value = "S-V1.8-2")]
    pub firmware: String,
    /// Enable requests needed before the joints report enabled.
    #[arg(long, default_value_t = 2)]
    pub enable_after: u32,
    /// Report swapped joint limits, as an ex-leader arm can.
    #[arg(long)]
    pub nonsense_limits: bool,
}

#[derive(Args, Clone, Debug)]
pub struct CodecArgs {
    /// Firmware software version (decides MIT layout and speed units), e.g. S-V1.8-2.
    #[arg(long, default_value = "S-V1.8-2")]
    pub firmware: String,
    /// Id offset set with 0x470: 0, 16 (0x10) or 32 (0x20).
    #[arg(long, default_value_t = 0)]
    pub offset: u16,
}

impl CodecArgs {
    fn codec(&self) -> Result<Codec> {
        let firmware = FirmwareProfile::from_version(&self.firmware).with_context(|| {
            format!("firmware `{}`: expected a version like S-V1.8-2", self.firmware)
        })?;
        anyhow::ensure!(
            matches!(self.offset, 0 | 0x10 | 0x20),
            "offset {}: expected 0, 16 or 32",
            self.offset
        );
        Ok(Codec { offset: self.offset, firmware })
    }
}

pub fn run(cmd: PiperCommand) -> Result<()> {
    match cmd {
        PiperCommand::Emulate(a) => {
            use bas_piper::emulator::{Emulator, EmulatorConfig};
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
                signal_hook::flag::register(sig, stop.clone())?;
            }
            let bus = BusArgs { bus: a.bus.clone() }.open()?;
            let cfg = EmulatorConfig {
                firmware: a.firmware,
                enable_after: a.enable_after,
                nonsense_limits: a.nonsense_limits,
                ..EmulatorConfig::default()
            };
            tracing::info!(bus = %a.bus, "emulating a PiPER (virtual arm)");
            Emulator::new(bus, cfg).run(&stop)?;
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
            let name = bus.bus.strip_prefix("virtual:").unwrap_or(&bus.bus);
            anyhow::ensure!(
                !name.contains(':'),
                "bus `{}`: faults can only be injected on a virtual bus",
                bus.bus
            );
            let b = VirtualBus::open(name)?;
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
                let f = CanFrame::parse(&s).map_err(anyhow::Error::msg)?;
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
    bus: &BusArgs,
    motion: &MotionArgs,
    pose: &[f64],
    gripper: f64,
    tolerance: f64,
    timeout_s: f64,
) -> Result<()> {
    let target: [f64; 6] = pose
        .try_into()
        .map_err(|_| anyhow::anyhow!("--pose: expected 6 joint angles, got {}", pose.len()))?;
    let d = Driver::start(bus.open()?, motion.config(HOME_PERIOD)?)?;
    let t0 = Instant::now();
    loop {
        d.set_target(target, gripper)?;
        let (j, _) = d.joints();
        let err = j.iter().zip(target).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        if err <= tolerance {
            tracing::info!(
                "home reached in {:.2} s (max joint error {err:.4} rad)",
                t0.elapsed().as_secs_f64()
            );
            break;
        }
        anyhow::ensure!(
            t0.elapsed().as_secs_f64() < timeout_s,
            "home not reached in {timeout_s} s: max joint error {err:.4} rad"
        );
        std::thread::sleep(HOME_PERIOD);
    }
    println!("{}", serde_json::to_string_pretty(&d.state())?);
    d.shutdown();
    Ok(())
}

/// Reads a chunk file: an array of chunks, each rows of 7 finite numbers.
pub fn load_chunks(path: &std::path::Path) -> Result<Vec<JointChunk>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let raw: Vec<Vec<Vec<f64>>> = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected a JSON array of chunks, each an array of rows of 7 numbers",
            path.display()
        )
    })?;
    anyhow::ensure!(!raw.is_empty(), "{}: no chunks", path.display());
    raw.into_iter()
        .enumerate()
        .map(|(c, chunk)| {
            anyhow::ensure!(!chunk.is_empty(), "{}: chunk {c} has no rows", path.display());
            chunk
                .into_iter()
                .enumerate()
                .map(|(r, row)| {
                    let row: [f64; 7] = row.try_into().map_err(|v: Vec<f64>| anyhow::anyhow!("{}: chunk {c} row {r} has {} values, expected 7 (6 joints in rad + gripper in m)", path.display(), v.len()))?;
                    anyhow::ensure!(row.iter().all(|v| v.is_finite()), "{}: chunk {c} row {r} holds a non-finite value", path.display());
                    Ok(row)
                })
                .collect()
        })
        .collect()
}

#[derive(serde::Serialize)]
struct RunReport {
    chunks: usize,
    commands: usize,
    underruns: usize,
    command_lateness_p50_us: f64,
    command_lateness_p95_us: f64,
    chunk_wait_p50_us: f64,
    chunk_wait_p95_us: f64,
    /// Calibration round trips through the service (empty without --service).
    calibrate_p50_us: f64,
    calibrate_p95_us: f64,
    /// Quick stops the host watchdog sent (a target came late); any makes the run fail.
    watchdog_trips: u64,
    refusals: u64,
    watchdog_ms: u64,
}

fn run_chunks(a: &RunArgs) -> Result<()> {
    let chunks = load_chunks(&a.chunks)?;
    // --rate-hz first: --control-hz is checked against it.
    anyhow::ensure!(
        a.motion.rate_hz.is_finite() && (1.0..=1000.0).contains(&a.motion.rate_hz),
        "--rate-hz {}: expected 1..=1000",
        a.motion.rate_hz
    );
    anyhow::ensure!(
        a.control_hz.is_finite() && a.control_hz > 0.0 && a.control_hz <= a.motion.rate_hz,
        "--control-hz {}: expected (0, --rate-hz {}]",
        a.control_hz,
        a.motion.rate_hz
    );
    anyhow::ensure!(
        a.execute_rows != Some(0),
        "--execute-rows 0: expected at least one row per chunk"
    );
    let config = a.motion.config(Duration::from_secs_f64(1.0 / a.control_hz))?;
    // The whole plan against the project's limits, before anything is enabled.
    let plan = PlanLimits {
        joint_limits: config.joint_limits,
        gripper_range: config.gripper_range,
        max_joint_speed_rad_s: config.max_joint_speed_rad_s,
        control_hz: a.control_hz,
        execute_rows: a.execute_rows,
    };
    plan.check_plan(&chunks).with_context(|| format!("{}", a.chunks.display()))?;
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
            Some((client, instruction))
        }
        None => None,
    };
    let mut recorder =
        a.record.as_deref().map(bas_piper::record::PiperRecorder::create).transpose()?;
    let watchdog_ms = config.watchdog.as_millis() as u64;
    let driver = Driver::start(a.bus.open()?, config)?;
    // Again against the arm's own limits (0x473, known once it answered), still before any row.
    let limits = PlanLimits::of(&driver, plan.max_joint_speed_rad_s, a.control_hz, a.execute_rows);
    if let Err(e) = limits.check_plan(&chunks) {
        driver.shutdown();
        return Err(
            anyhow::Error::new(e).context(format!("{} (the arm's own limits)", a.chunks.display()))
        );
    }
    // The producer calibrates the next chunk while the current one runs (a bounded queue of one).
    let (tx, rx) = std::sync::mpsc::sync_channel::<JointChunk>(1);
    let producer = std::thread::spawn(move || -> Result<Vec<f64>> {
        let mut calibrate = calibrate;
        let mut rtt_us = Vec::new();
        for (k, chunk) in chunks.into_iter().enumerate() {
            let chunk = match &mut calibrate {
                Some((client, instruction)) => {
                    let base: Vec<f32> = chunk.iter().flatten().map(|&v| v as f32).collect();
                    let t = Instant::now();
                    let call = bas_service::CalibrateCall {
                        mode,
                        chunk_index: k as u64,
                        ..bas_service::CalibrateCall::core(&base, chunk.len(), 7, instruction)
                    };
                    let out = client
                        .calibrate(&call)
                        .with_context(|| format!("calibrating chunk {k}"))?;
                    rtt_us.push(t.elapsed().as_secs_f64() * 1e6);
                    let calibrated: JointChunk = out
                        .action
                        .chunks(7)
                        .map(|r| std::array::from_fn(|i| f64::from(r[i])))
                        .collect();
                    // The arm holds its last target when this stops the run (no mid-motion refusal).
                    limits
                        .check_chunk(k, &calibrated)
                        .with_context(|| format!("calibrated chunk {k} from `bas serve`"))?;
                    calibrated
                }
                None => chunk,
            };
            if tx.send(chunk).is_err() {
                break;
            }
        }
        Ok(rtt_us)
    });
    let exec =
        ChunkExecutor { driver: &driver, control_hz: a.control_hz, execute_rows: a.execute_rows };
    let result = exec.run_observed(&rx, |sent| {
        if let Some(r) = recorder.as_mut() {
            let (joints, gripper) = driver.joints();
            r.log(sent, joints, gripper);
        }
    });
    drop(rx);
    let rtt_us = producer.join().map_err(|_| anyhow::anyhow!("the chunk producer panicked"))?;
    let health = driver.state().health;
    driver.shutdown();
    if let Some(r) = recorder {
        r.finish()?;
    }
    let exec = result?;
    let rtt_us = rtt_us?;
    let (lp50, lp95) = ExecReport::p50_p95(&exec.lateness_us);
    let (wp50, wp95) = ExecReport::p50_p95(&exec.chunk_wait_us);
    let (cp50, cp95) = ExecReport::p50_p95(&rtt_us);
    let report = RunReport {
        chunks: exec.chunks,
        commands: exec.commands,
        underruns: exec.underruns,
        command_lateness_p50_us: lp50,
        command_lateness_p95_us: lp95,
        chunk_wait_p50_us: wp50,
        chunk_wait_p95_us: wp95,
        calibrate_p50_us: cp50,
        calibrate_p95_us: cp95,
        watchdog_trips: health.watchdog_trips,
        refusals: health.refusals,
        watchdog_ms,
    };
    if let Some(p) = &a.report {
        crate::cmd::write_json(p, &report)?;
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    anyhow::ensure!(
        report.watchdog_trips == 0,
        "the watchdog quick-stopped the arm {} time(s): a target came more than {watchdog_ms} ms late (see command_lateness in the report)",
        report.watchdog_trips
    );
    anyhow::ensure!(
        report.refusals == 0,
        "the safety layer refused {} target(s) during the run",
        report.refusals
    );
    Ok(())
}
