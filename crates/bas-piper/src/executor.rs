//! The chunk executor: plays joint-space action chunks (rows of 6 joints in rad + gripper opening
//! in m, as the reference deployment sends them) through the driver at `control_hz` against
//! absolute deadlines. Records each command's lateness, underruns (the next chunk was not ready
//! when the current one ran out) and how long each chunk took to arrive.

use crate::driver::{Driver, DriverError};
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::time::{Duration, Instant};

/// One chunk: H rows of [j1..j6 (rad), gripper (m)].
pub type JointChunk = Vec<[f64; 7]>;

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ExecReport {
    pub commands: usize,
    pub chunks: usize,
    pub underruns: usize,
    /// Per command: how late it was sent after its deadline, us.
    pub lateness_us: Vec<f64>,
    /// Per chunk after the first: from asking for it to having it, us.
    pub chunk_wait_us: Vec<f64>,
    /// The last row sent (the run's final target).
    #[serde(skip)]
    pub last_row: Option<[f64; 7]>,
    /// Why the run ended before its chunks did: the arm stopped answering
    /// (`DriverError::FeedbackLost`); the rows not yet sent were not.
    pub fault: Option<String>,
}

impl ExecReport {
    /// (p50, p95) of a sample, nearest rank.
    pub fn p50_p95(v: &[f64]) -> (f64, f64) {
        (Self::quantile(v, 0.5), Self::quantile(v, 0.95))
    }

    /// The `q` quantile of a sample, nearest rank (NaN for an empty one).
    pub fn quantile(v: &[f64], q: f64) -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[((s.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
    }
}

/// One command as the executor sent it.
#[derive(Clone, Copy, Debug)]
pub struct Sent {
    /// Index of its chunk, from 0.
    pub chunk: usize,
    pub row: [f64; 7],
    pub lateness_us: f64,
    pub at: std::time::SystemTime,
}

pub struct ChunkExecutor<'a> {
    pub driver: &'a Driver,
    pub control_hz: f64,
    /// Rows of each chunk to execute before taking the next (the LIBERO client runs 5 of 10).
    pub execute_rows: Option<usize>,
}

impl ChunkExecutor<'_> {
    /// Executes chunks from `chunks` until the sender hangs up. While waiting for a late chunk the
    /// last target is held (so the watchdog stays quiet) and the wait is counted as an underrun.
    pub fn run(&self, chunks: &Receiver<JointChunk>) -> Result<ExecReport, DriverError> {
        self.run_observed(chunks, |_| {})
    }

    /// `run`, telling `observe` about every command as it is sent (for recording).
    pub fn run_observed(
        &self,
        chunks: &Receiver<JointChunk>,
        observe: impl FnMut(&Sent),
    ) -> Result<ExecReport, DriverError> {
        self.run_closed_loop(chunks, |row| *row, observe)
    }

    /// `run_observed` for chunks whose rows become joint targets only when their deadline comes:
    /// `target` turns a row into [j1..j6 (rad), gripper (m)] just before it is sent, so it can read
    /// the arm as it is then (a closed-loop controller; its time counts in the lateness).
    pub fn run_closed_loop<R>(
        &self,
        chunks: &Receiver<Vec<R>>,
        mut target: impl FnMut(&R) -> [f64; 7],
        mut observe: impl FnMut(&Sent),
    ) -> Result<ExecReport, DriverError> {
        let period = Duration::from_secs_f64(1.0 / self.control_hz);
        let mut report = ExecReport::default();
        let mut next = Instant::now();
        let mut last: Option<[f64; 7]> = None;
        loop {
            let asked = Instant::now();
            let chunk = match chunks.try_recv() {
                Ok(c) => c,
                Err(TryRecvError::Disconnected) => break,
                Err(TryRecvError::Empty) => {
                    match chunks.recv_timeout(next.saturating_duration_since(Instant::now())) {
                        // The current chunk's last row holds until `next`: a chunk that comes
                        // before then (made while that row ran, as a pipelined client does) is on
                        // time.
                        Ok(c) => c,
                        Err(RecvTimeoutError::Disconnected) => break,
                        // Hold the last target, one command per period, until the chunk comes; a
                        // chunk that comes late is an underrun (the end of the stream is not).
                        Err(RecvTimeoutError::Timeout) => loop {
                            match chunks.recv_timeout(period) {
                                Ok(c) => {
                                    if report.chunks > 0 {
                                        report.underruns += 1;
                                    }
                                    break c;
                                }
                                Err(RecvTimeoutError::Disconnected) => return Ok(report),
                                Err(RecvTimeoutError::Timeout) => {
                                    if let Some(row) = last
                                        && let Err(e) = self.driver.set_target(joints(&row), row[6])
                                    {
                                        return stopped(report, e);
                                    }
                                    next = Instant::now();
                                }
                            }
                        },
                    }
                }
            };
            if report.chunks > 0 {
                report.chunk_wait_us.push(asked.elapsed().as_secs_f64() * 1e6);
            }
            report.chunks += 1;
            let rows = self.execute_rows.map_or(chunk.len(), |n| n.min(chunk.len()));
            for row in &chunk[..rows] {
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                }
                let row = &target(row);
                let lateness_us =
                    Instant::now().saturating_duration_since(next).as_secs_f64() * 1e6;
                report.lateness_us.push(lateness_us);
                if let Err(e) = self.driver.set_target(joints(row), row[6]) {
                    report.lateness_us.pop();
                    return stopped(report, e);
                }
                observe(&Sent {
                    chunk: report.chunks - 1,
                    row: *row,
                    lateness_us,
                    at: std::time::SystemTime::now(),
                });
                report.commands += 1;
                last = Some(*row);
                report.last_row = last;
                next += period;
            }
        }
        Ok(report)
    }
}

/// A run the arm ended: a lost arm is a report with its fault; any other refusal is an error.
fn stopped(mut report: ExecReport, e: DriverError) -> Result<ExecReport, DriverError> {
    match e {
        DriverError::FeedbackLost { .. } => {
            report.fault = Some(e.to_string());
            Ok(report)
        }
        e => Err(e),
    }
}

/// What a plan must respect to be executed as timed.
#[derive(Clone, Copy, Debug)]
pub struct PlanLimits {
    pub joint_limits: [(f64, f64); 6],
    pub gripper_range: (f64, f64),
    /// rad/s; consecutive executed rows may not ask for more.
    pub max_joint_speed_rad_s: f64,
    pub control_hz: f64,
    /// Rows executed per chunk (None: all).
    pub execute_rows: Option<usize>,
}

impl PlanLimits {
    /// The limits a driver enforces, with the run's timing.
    pub fn of(
        driver: &Driver,
        max_joint_speed_rad_s: f64,
        control_hz: f64,
        execute_rows: Option<usize>,
    ) -> Self {
        let (joint_limits, gripper_range) = driver.limits();
        Self { joint_limits, gripper_range, max_joint_speed_rad_s, control_hz, execute_rows }
    }

    /// Checks one chunk's executed rows for what the safety layer would refuse mid-motion:
    /// non-finite values, joint limits, the gripper range. `index` names the chunk in errors.
    pub fn check_chunk(&self, index: usize, chunk: &[[f64; 7]]) -> Result<(), DriverError> {
        let bad = |row: usize, problem: String| DriverError::Plan { chunk: index, row, problem };
        if chunk.is_empty() {
            return Err(bad(0, "the chunk has no rows".into()));
        }
        for (r, row) in chunk.iter().take(self.rows(chunk)).enumerate() {
            for (j, &v) in row[..6].iter().enumerate() {
                let (min, max) = self.joint_limits[j];
                if !v.is_finite() {
                    return Err(bad(
                        r,
                        format!("joint {} is {v}, expected a finite angle in rad", j + 1),
                    ));
                }
                if v < min || v > max {
                    return Err(bad(
                        r,
                        format!(
                            "joint {} target {v:.4} rad is outside its limits [{min:.4}, {max:.4}]",
                            j + 1
                        ),
                    ));
                }
            }
            let (gmin, gmax) = self.gripper_range;
            if !row[6].is_finite() || !(gmin..=gmax).contains(&row[6]) {
                return Err(bad(
                    r,
                    format!("gripper target {} m is outside [{gmin}, {gmax}]", row[6]),
                ));
            }
        }
        Ok(())
    }

    /// Checks a whole plan before the arm moves: every chunk as `check_chunk`, and the speed that
    /// consecutive executed rows (across chunk boundaries too) ask of each joint at `control_hz`.
    pub fn check_plan(&self, chunks: &[JointChunk]) -> Result<(), DriverError> {
        let mut prev: Option<(usize, usize, [f64; 7])> = None;
        for (c, chunk) in chunks.iter().enumerate() {
            self.check_chunk(c, chunk)?;
            for (r, row) in chunk.iter().take(self.rows(chunk)).enumerate() {
                if let Some((pc, pr, p)) = prev {
                    for j in 0..6 {
                        let speed = (row[j] - p[j]).abs() * self.control_hz;
                        if speed > self.max_joint_speed_rad_s * (1.0 + 1e-9) {
                            return Err(DriverError::Plan {
                                chunk: c,
                                row: r,
                                problem: format!(
                                    "joint {} moves {:.4} rad from chunk {pc} row {pr} in one period, {speed:.3} rad/s at --control-hz {}; the limit is {} rad/s (--max-joint-speed)",
                                    j + 1,
                                    (row[j] - p[j]).abs(),
                                    self.control_hz,
                                    self.max_joint_speed_rad_s
                                ),
                            });
                        }
                    }
                }
                prev = Some((c, r, *row));
            }
        }
        Ok(())
    }

    /// How many rows of `chunk` are executed.
    pub fn rows(&self, chunk: &[[f64; 7]]) -> usize {
        self.execute_rows.map_or(chunk.len(), |n| n.min(chunk.len()))
    }
}

fn joints(row: &[f64; 7]) -> [f64; 6] {
    [row[0], row[1], row[2], row[3], row[4], row[5]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::PiperModel;

    fn limits() -> PlanLimits {
        let m = PiperModel::piper();
        PlanLimits {
            joint_limits: m.joint_limits,
            gripper_range: m.gripper_range,
            max_joint_speed_rad_s: 1.0,
            control_hz: 10.0,
            execute_rows: Some(5),
        }
    }

    fn sweep(chunks: usize, rows: usize, step: f64) -> Vec<JointChunk> {
        (0..chunks)
            .map(|k| {
                (0..rows)
                    .map(|t| [step * (k * rows + t) as f64, 1.2, -1.2, 0.0, 0.0, 0.0, 0.03])
                    .collect()
            })
            .collect()
    }

    #[test]
    fn a_plan_within_limits_passes() {
        limits().check_plan(&sweep(4, 5, 0.05)).unwrap();
    }

    #[test]
    fn one_bad_row_anywhere_refuses_the_whole_plan_naming_it() {
        let mut plan = sweep(4, 10, 0.01);
        plan[3][2][1] = 9.0; // an executed row of the last chunk
        let e = limits().check_plan(&plan).unwrap_err().to_string();
        assert!(
            e.contains("chunk 3 row 2")
                && e.contains("joint 2")
                && e.contains("outside its limits"),
            "{e}"
        );
        // A row past --execute-rows is never sent, so it is not checked.
        let mut plan = sweep(2, 10, 0.01);
        plan[1][7][1] = 9.0;
        limits().check_plan(&plan).unwrap();
        let mut plan = sweep(2, 10, 0.01);
        plan[0][1][4] = f64::NAN;
        assert!(limits().check_plan(&plan).unwrap_err().to_string().contains("joint 5 is NaN"));
        let mut plan = sweep(2, 10, 0.01);
        plan[1][0][6] = 0.5;
        assert!(
            limits()
                .check_plan(&plan)
                .unwrap_err()
                .to_string()
                .contains("chunk 1 row 0: gripper target 0.5 m")
        );
    }

    #[test]
    fn rows_faster_than_the_speed_limit_are_refused_across_chunk_boundaries() {
        // 0.2 rad per row at 10 Hz = 2 rad/s, over 1 rad/s.
        let e = limits().check_plan(&sweep(2, 5, 0.2)).unwrap_err().to_string();
        assert!(
            e.contains("chunk 0 row 1")
                && e.contains("2.000 rad/s")
                && e.contains("--max-joint-speed"),
            "{e}"
        );
        // Within chunks slow, but the next chunk starts far away.
        let mut plan = sweep(2, 5, 0.01);
        for row in &mut plan[1] {
            row[0] += 0.5;
        }
        let e = limits().check_plan(&plan).unwrap_err().to_string();
        assert!(e.contains("chunk 1 row 0") && e.contains("from chunk 0 row 4"), "{e}");
    }
}
