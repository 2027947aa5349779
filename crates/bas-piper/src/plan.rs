//! What `bas piper run` is asked to do, checked before the arm is enabled: the chunk file, the
//! command stream's settings (they become the driver's configuration) and every executed row
//! against the project's limits. A bad plan is refused whole, before anything reaches the bus.
//! End-effector chunks are turned into joint targets once the arm's pose is known, still before
//! its first row (`run`).

use crate::driver::{DriverConfig, DriverError};
use crate::executor::{JointChunk, PlanLimits};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Errors name the command-line flag or the place in the file, as the user wrote them.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("reading {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{}: expected a JSON array of chunks, each an array of rows of 7 numbers",
        path.display()
    )]
    Parse {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: no chunks", path.display())]
    NoChunks { path: PathBuf },
    #[error("{}: chunk {chunk} has no rows", path.display())]
    EmptyChunk { path: PathBuf, chunk: usize },
    #[error(
        "{}: chunk {chunk} row {row} has {len} values, expected 7 (6 joints in rad + gripper in m, or 6 end-effector deltas + gripper)",
        path.display()
    )]
    RowLength { path: PathBuf, chunk: usize, row: usize, len: usize },
    #[error("{}: chunk {chunk} row {row} holds a non-finite value", path.display())]
    NonFinite { path: PathBuf, chunk: usize, row: usize },
    #[error("--rate-hz {0}: expected 1..=1000")]
    RateHz(f64),
    #[error("--max-joint-speed {0}: expected (0, 3] rad/s")]
    MaxJointSpeed(f64),
    #[error("--speed-percent {0}: expected 1..=100")]
    SpeedPercent(u8),
    #[error(
        "--watchdog-ms {ms} cannot hold: a new target comes every {period_ms} ms, so the watchdog needs at least {need_ms} ms (two periods); raise it or leave it unset (three periods)"
    )]
    Watchdog { ms: u64, period_ms: u128, need_ms: u128 },
    #[error(
        "--feedback-watchdog-ms {0}: expected {min}..={max} ms (the arm sends feedback every 5 ms)",
        min = FEEDBACK_WATCHDOG_MS.start(),
        max = FEEDBACK_WATCHDOG_MS.end()
    )]
    FeedbackWatchdog(u64),
    #[error("--control-hz {control_hz}: expected (0, --rate-hz {rate_hz}]")]
    ControlHz { control_hz: f64, rate_hz: f64 },
    #[error("--execute-rows 0: expected at least one row per chunk")]
    ExecuteRowsZero,
    /// A row the safety layer would refuse mid-motion; the file is named, the row in `source`.
    #[error("{}", path.display())]
    Refused {
        path: PathBuf,
        #[source]
        source: DriverError,
    },
}

/// What a chunk file's rows are.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum ActionSpace {
    /// Six joint targets (rad) and the gripper opening (m), as the arm takes them.
    #[default]
    Joint,
    /// LIBERO-style end-effector deltas and gripper, each in [-1, 1] (what a VLA emits), turned
    /// into joint targets by the IK (`bas_piper::ee`).
    #[cfg_attr(feature = "cli", value(name = "ee_delta"))]
    EeDelta,
}

/// The chunks `bas piper run` plays, and how (its flags beside `Motion`).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct RunOptions {
    /// JSON: an array of chunks, each an array of rows of 7 numbers (see --action-space).
    #[cfg_attr(feature = "cli", arg(long))]
    pub chunks: PathBuf,
    /// The rows' action space: joint (6 joints in rad + gripper in m) or ee_delta.
    #[cfg_attr(feature = "cli", arg(long, value_enum, default_value = "joint"))]
    pub action_space: ActionSpace,
    /// Rows executed per second.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 10.0))]
    pub control_hz: f64,
    /// Rows of each chunk executed before the next (the LIBERO client runs 5 of 10); default all.
    #[cfg_attr(feature = "cli", arg(long))]
    pub execute_rows: Option<usize>,
}

/// How the driver streams targets (`bas piper home` and `run`: --rate-hz, --max-joint-speed,
/// --watchdog-ms, --speed-percent).
#[derive(Clone, Copy, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct Motion {
    /// Command rate, Hz.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 200.0))]
    pub rate_hz: f64,
    /// Per-step joint velocity limit, rad/s.
    #[cfg_attr(feature = "cli", arg(long = "max-joint-speed", default_value_t = 1.0))]
    pub max_joint_speed_rad_s: f64,
    /// Host watchdog: quick stop when no new target comes for this long. Default: three command
    /// periods of the run (`run`: 1 / --control-hz), at least 100 ms.
    #[cfg_attr(feature = "cli", arg(long))]
    pub watchdog_ms: Option<u64>,
    /// 0x151 speed, percent.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 50))]
    pub speed_percent: u8,
    /// Joint feedback older than this while streaming is a fault: quick stop, the run stops
    /// sending motion and fails.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 200))]
    pub feedback_watchdog_ms: u64,
}

/// What --feedback-watchdog-ms accepts: at least four of the arm's 5 ms feedback periods.
pub const FEEDBACK_WATCHDOG_MS: std::ops::RangeInclusive<u64> = 20..=10_000;

impl Motion {
    /// The driver's configuration for targets that come every `target_period`. The watchdog must
    /// outlast at least two periods, or a target on time would trip it.
    pub fn driver_config(&self, target_period: Duration) -> Result<DriverConfig, PlanError> {
        if !(self.rate_hz.is_finite() && (1.0..=1000.0).contains(&self.rate_hz)) {
            return Err(PlanError::RateHz(self.rate_hz));
        }
        let speed = self.max_joint_speed_rad_s;
        if !(speed.is_finite() && speed > 0.0 && speed <= 3.0) {
            return Err(PlanError::MaxJointSpeed(speed));
        }
        if !(1..=100).contains(&self.speed_percent) {
            return Err(PlanError::SpeedPercent(self.speed_percent));
        }
        if !FEEDBACK_WATCHDOG_MS.contains(&self.feedback_watchdog_ms) {
            return Err(PlanError::FeedbackWatchdog(self.feedback_watchdog_ms));
        }
        let watchdog = match self.watchdog_ms {
            Some(ms) => {
                let need = 2 * target_period.as_millis();
                if u128::from(ms) < need.max(10) {
                    return Err(PlanError::Watchdog {
                        ms,
                        period_ms: target_period.as_millis(),
                        need_ms: need.max(10),
                    });
                }
                Duration::from_millis(ms)
            }
            None => (3 * target_period).max(Duration::from_millis(100)),
        };
        Ok(DriverConfig {
            rate_hz: self.rate_hz,
            max_joint_speed_rad_s: speed,
            watchdog,
            speed_percent: self.speed_percent,
            feedback_watchdog: Duration::from_millis(self.feedback_watchdog_ms),
            ..DriverConfig::default()
        })
    }
}

/// Reads a chunk file: an array of chunks, each rows of 7 finite numbers.
pub fn load_chunks(path: &Path) -> Result<Vec<JointChunk>, PlanError> {
    let path_buf = || path.to_path_buf();
    let text = std::fs::read_to_string(path)
        .map_err(|source| PlanError::Read { path: path_buf(), source })?;
    let raw: Vec<Vec<Vec<f64>>> = serde_json::from_str(&text)
        .map_err(|source| PlanError::Parse { path: path_buf(), source })?;
    if raw.is_empty() {
        return Err(PlanError::NoChunks { path: path_buf() });
    }
    raw.into_iter()
        .enumerate()
        .map(|(chunk, rows)| {
            if rows.is_empty() {
                return Err(PlanError::EmptyChunk { path: path_buf(), chunk });
            }
            rows.into_iter()
                .enumerate()
                .map(|(row, values)| {
                    let values: [f64; 7] = values.try_into().map_err(|v: Vec<f64>| {
                        PlanError::RowLength { path: path_buf(), chunk, row, len: v.len() }
                    })?;
                    if !values.iter().all(|v| v.is_finite()) {
                        return Err(PlanError::NonFinite { path: path_buf(), chunk, row });
                    }
                    Ok(values)
                })
                .collect()
        })
        .collect()
}

/// A chunk file checked against the project's limits, with the driver configuration it runs
/// under; `execute` (in `run`) checks it once more against the arm's own limits.
pub struct RunPlan {
    pub(crate) path: PathBuf,
    pub(crate) space: ActionSpace,
    /// In `space`: joint chunks are checked here, end-effector ones once the start pose is known.
    pub(crate) chunks: Vec<JointChunk>,
    pub(crate) config: DriverConfig,
    pub(crate) limits: PlanLimits,
}

impl RunPlan {
    /// Loads the chunk file and checks the rates, `motion` for one row per control period, and
    /// (joint chunks) every row executed at `--control-hz`.
    pub fn load(o: &RunOptions, motion: &Motion) -> Result<Self, PlanError> {
        let (path, control_hz) = (o.chunks.as_path(), o.control_hz);
        let chunks = load_chunks(path)?;
        // --rate-hz first: --control-hz is checked against it.
        let rate_hz = motion.rate_hz;
        if !(rate_hz.is_finite() && (1.0..=1000.0).contains(&rate_hz)) {
            return Err(PlanError::RateHz(rate_hz));
        }
        if !(control_hz.is_finite() && control_hz > 0.0 && control_hz <= rate_hz) {
            return Err(PlanError::ControlHz { control_hz, rate_hz });
        }
        if o.execute_rows == Some(0) {
            return Err(PlanError::ExecuteRowsZero);
        }
        let config = motion.driver_config(Duration::from_secs_f64(1.0 / control_hz))?;
        let limits = PlanLimits {
            joint_limits: config.joint_limits,
            gripper_range: config.gripper_range,
            max_joint_speed_rad_s: config.max_joint_speed_rad_s,
            control_hz,
            execute_rows: o.execute_rows,
        };
        if o.action_space == ActionSpace::Joint {
            limits
                .check_plan(&chunks)
                .map_err(|source| PlanError::Refused { path: path.to_path_buf(), source })?;
        }
        Ok(Self { path: path.to_path_buf(), space: o.action_space, chunks, config, limits })
    }
}
