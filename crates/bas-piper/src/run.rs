//! A checked plan on the arm (`bas piper run`): the executor plays the chunks while a producer
//! thread calibrates the next one (optional), every command is recorded (optional), and the
//! timing comes back as a report. Also the move to a pose of `bas piper home`.

use crate::bus::CanBus;
use crate::driver::{self, Driver, DriverError};
use crate::ee::EePlanner;
use crate::executor::{ChunkExecutor, ExecReport, JointChunk, PlanLimits};
use crate::kinematics::Kinematics;
use crate::plan::{ActionSpace, RunPlan};
use crate::record::PiperRecorder;
use bas_record::RecordError;
use std::path::PathBuf;
use std::sync::mpsc::SyncSender;
use std::time::{Duration, Instant};

/// Why a chunk could not be calibrated (its source chain kept).
pub type ChunkError = Box<dyn std::error::Error + Send + Sync>;

/// Calibrates chunk `k` (in the plan's action space) before it runs (`--service`). It runs on
/// the producer thread, so the next chunk is calibrated while the current one executes.
pub type ChunkCalibration =
    Box<dyn FnMut(usize, &JointChunk) -> Result<JointChunk, ChunkError> + Send>;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error("{} (the arm's own limits)", path.display())]
    ArmLimits {
        path: PathBuf,
        #[source]
        source: DriverError,
    },
    #[error("{} (end-effector chunks, planned from where the arm is)", path.display())]
    EePlan {
        path: PathBuf,
        #[source]
        source: DriverError,
    },
    #[error("calibrating chunk {chunk}")]
    Calibrate {
        chunk: usize,
        #[source]
        source: ChunkError,
    },
    /// The calibrated chunk breaks a limit; the arm holds its last target (no mid-motion refusal).
    #[error("calibrated chunk {chunk} from `bas serve`")]
    Calibrated {
        chunk: usize,
        #[source]
        source: DriverError,
    },
    #[error("calibrated chunk {chunk} from `bas serve`, turned into joint targets")]
    CalibratedEe {
        chunk: usize,
        #[source]
        source: DriverError,
    },
    #[error("the chunk producer panicked")]
    ProducerPanicked,
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("home not reached in {timeout_s} s: max joint error {max_error_rad:.4} rad")]
    HomeTimeout { timeout_s: f64, max_error_rad: f64 },
    #[error(
        "the watchdog quick-stopped the arm {trips} time(s): a target came more than {watchdog_ms} ms late (see command_lateness in the report)"
    )]
    WatchdogTripped { trips: u64, watchdog_ms: u64 },
    #[error("the safety layer refused {0} target(s) during the run")]
    Refused(u64),
    #[error(
        "the arm stopped answering after {commands} command(s): no joint feedback for more than {ms} ms, motion stopped (--feedback-watchdog-ms)"
    )]
    FeedbackLost { commands: usize, ms: u64 },
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RunReport {
    pub action_space: ActionSpace,
    pub chunks: usize,
    pub commands: usize,
    pub underruns: usize,
    pub command_lateness_p50_us: f64,
    pub command_lateness_p95_us: f64,
    pub chunk_wait_p50_us: f64,
    pub chunk_wait_p95_us: f64,
    /// Calibration round trips through the service (empty without --service).
    pub calibrate_p50_us: f64,
    pub calibrate_p95_us: f64,
    /// Quick stops the host watchdog sent (a target came late); any makes the run fail.
    pub watchdog_trips: u64,
    pub refusals: u64,
    pub watchdog_ms: u64,
    /// The arm stopped answering mid-run (joint feedback older than `feedback_watchdog_ms`): the
    /// driver quick-stopped it and sent no motion after; the run fails.
    pub feedback_lost: bool,
    pub feedback_watchdog_ms: u64,
    /// After the last row the run holds it for up to `SETTLE` (s): the largest joint error then
    /// (rad), and whether every joint came within `REACHED_TOLERANCE_RAD` (reported, not a failure:
    /// a slow arm or a blocked one; None when the run ended on a fault).
    pub final_error_rad: Option<f64>,
    pub target_reached: Option<bool>,
}

impl RunReport {
    /// A run that tripped the watchdog or had targets refused failed, though it finished.
    pub fn check(&self) -> Result<(), RunError> {
        if self.feedback_lost {
            return Err(RunError::FeedbackLost {
                commands: self.commands,
                ms: self.feedback_watchdog_ms,
            });
        }
        if self.watchdog_trips != 0 {
            return Err(RunError::WatchdogTripped {
                trips: self.watchdog_trips,
                watchdog_ms: self.watchdog_ms,
            });
        }
        if self.refusals != 0 {
            return Err(RunError::Refused(self.refusals));
        }
        Ok(())
    }
}

impl RunPlan {
    /// Starts the driver on `bus` and runs the plan. The report comes back even when the run
    /// failed on the arm's side (`RunReport::check`), so it can be printed first.
    pub fn execute(
        self,
        bus: Box<dyn CanBus>,
        mut recorder: Option<PiperRecorder>,
        calibrate: Option<ChunkCalibration>,
    ) -> Result<RunReport, RunError> {
        let RunPlan { path, space, chunks, config, limits: plan } = self;
        let watchdog_ms = config.watchdog.as_millis() as u64;
        let feedback_watchdog_ms = config.feedback_watchdog.as_millis() as u64;
        // End-effector chunks become joint targets from where the arm is, read (with its own
        // limits) before it is enabled; calibrated ones are planned again one by one as they come.
        let (bus, chunks, planner) = match space {
            ActionSpace::Joint => (bus, chunks, None),
            ActionSpace::EeDelta => {
                let (obs, bus) = driver::observe(bus, OBSERVE_FOR, config.feedback_timeout)?;
                let limits = PlanLimits { joint_limits: obs.state.limits, ..plan };
                let start = obs.state.joints_rad;
                let planner = EePlanner::new(
                    Kinematics::piper().within(&limits.joint_limits),
                    start,
                    plan.gripper_range,
                );
                let joint = ee_plan(planner.clone(), &chunks, &limits)
                    .and_then(|joint| limits.check_plan(&joint).map(|()| joint))
                    .map_err(|source| RunError::EePlan { path: path.clone(), source })?;
                match calibrate {
                    Some(_) => (bus, chunks, Some(planner)),
                    None => (bus, joint, None),
                }
            }
        };
        let driver = Driver::start(bus, config)?;
        // Joint chunks again against the arm's own limits (0x473, known once it answered), still
        // before any row.
        let limits =
            PlanLimits::of(&driver, plan.max_joint_speed_rad_s, plan.control_hz, plan.execute_rows);
        if planner.is_none()
            && let Err(source) = limits.check_plan(&chunks)
        {
            driver.shutdown();
            return Err(RunError::ArmLimits { path, source });
        }
        // A bounded queue of one: the producer stays one chunk ahead.
        let (tx, rx) = std::sync::mpsc::sync_channel::<JointChunk>(1);
        let producer = std::thread::spawn(move || produce(chunks, calibrate, planner, limits, tx));
        let exec = ChunkExecutor {
            driver: &driver,
            control_hz: plan.control_hz,
            execute_rows: plan.execute_rows,
        };
        let result = exec.run_observed(&rx, |sent| {
            if let Some(r) = recorder.as_mut() {
                let (joints, gripper) = driver.joints();
                r.log(sent, joints, gripper);
            }
        });
        drop(rx);
        let rtt_us = producer.join().map_err(|_| RunError::ProducerPanicked)?;
        let settled = match &result {
            Ok(ExecReport { fault: None, last_row: Some(row), .. }) => Some(settle(&driver, row)),
            _ => None,
        };
        let state = driver.state();
        let health = state.health;
        driver.shutdown();
        if let Some(r) = recorder {
            r.finish()?;
        }
        let exec = result?;
        let rtt_us = rtt_us?;
        let (lp50, lp95) = ExecReport::p50_p95(&exec.lateness_us);
        let (wp50, wp95) = ExecReport::p50_p95(&exec.chunk_wait_us);
        let (cp50, cp95) = ExecReport::p50_p95(&rtt_us);
        Ok(RunReport {
            action_space: space,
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
            feedback_lost: state.feedback_lost,
            feedback_watchdog_ms,
            final_error_rad: settled,
            target_reached: settled.map(|e| e <= REACHED_TOLERANCE_RAD),
        })
    }
}

/// Every chunk's executed rows as joint targets, planned from `planner`'s start.
fn ee_plan(
    mut planner: EePlanner,
    chunks: &[JointChunk],
    limits: &PlanLimits,
) -> Result<Vec<JointChunk>, DriverError> {
    chunks.iter().enumerate().map(|(k, c)| planner.chunk(k, c, limits.rows(c))).collect()
}

/// The producer: each chunk, calibrated and checked when `calibrate` is given (and turned into
/// joint targets by `planner` for end-effector chunks), into `tx`; the calibration round trips
/// in us. Stops when the executor hangs up.
fn produce(
    chunks: Vec<JointChunk>,
    mut calibrate: Option<ChunkCalibration>,
    mut planner: Option<EePlanner>,
    limits: PlanLimits,
    tx: SyncSender<JointChunk>,
) -> Result<Vec<f64>, RunError> {
    let mut rtt_us = Vec::new();
    for (k, chunk) in chunks.into_iter().enumerate() {
        let chunk = match &mut calibrate {
            Some(calibrate) => {
                let t = Instant::now();
                let calibrated = calibrate(k, &chunk)
                    .map_err(|source| RunError::Calibrate { chunk: k, source })?;
                rtt_us.push(t.elapsed().as_secs_f64() * 1e6);
                let calibrated = match &mut planner {
                    Some(p) => p
                        .chunk(k, &calibrated, limits.rows(&calibrated))
                        .map_err(|source| RunError::CalibratedEe { chunk: k, source })?,
                    None => calibrated,
                };
                limits
                    .check_chunk(k, &calibrated)
                    .map_err(|source| RunError::Calibrated { chunk: k, source })?;
                calibrated
            }
            None => chunk,
        };
        if tx.send(chunk).is_err() {
            break;
        }
    }
    Ok(rtt_us)
}

/// How long a run holds its last row for the arm to reach it, and how close counts as reached.
pub const SETTLE: Duration = Duration::from_secs(1);
pub const REACHED_TOLERANCE_RAD: f64 = 0.02;

/// Holds `row` (every `HOME_PERIOD`) until each joint is within `REACHED_TOLERANCE_RAD` or
/// `SETTLE` has passed; the largest joint error at the end (rad).
fn settle(driver: &Driver, row: &[f64; 7]) -> f64 {
    let target: [f64; 6] = std::array::from_fn(|j| row[j]);
    let t0 = Instant::now();
    loop {
        let (j, _) = driver.joints();
        let err = j.iter().zip(target).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        if err <= REACHED_TOLERANCE_RAD
            || t0.elapsed() >= SETTLE
            || driver.set_target(target, row[6]).is_err()
        {
            return err;
        }
        std::thread::sleep(HOME_PERIOD);
    }
}

/// How long the arm's feedback is read before end-effector chunks are planned from it.
const OBSERVE_FOR: Duration = Duration::from_millis(50);

/// How often `home` sends its target.
pub const HOME_PERIOD: Duration = Duration::from_millis(10);

/// How a `home` move ended.
#[derive(Clone, Copy, Debug)]
pub struct Homed {
    pub seconds: f64,
    pub max_error_rad: f64,
}

/// Sends `target` every `HOME_PERIOD` (the driver approaches it under its velocity limit) until
/// every joint is within `tolerance` rad, or `timeout_s` has passed.
pub fn home(
    driver: &Driver,
    target: [f64; 6],
    gripper: f64,
    tolerance: f64,
    timeout_s: f64,
) -> Result<Homed, RunError> {
    let t0 = Instant::now();
    loop {
        driver.set_target(target, gripper)?;
        let (j, _) = driver.joints();
        let err = j.iter().zip(target).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        if err <= tolerance {
            return Ok(Homed { seconds: t0.elapsed().as_secs_f64(), max_error_rad: err });
        }
        // Written so that a NaN timeout fails at once.
        if t0.elapsed().as_secs_f64() < timeout_s {
            std::thread::sleep(HOME_PERIOD);
        } else {
            return Err(RunError::HomeTimeout { timeout_s, max_error_rad: err });
        }
    }
}
