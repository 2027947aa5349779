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
}

impl ExecReport {
    /// (p50, p95) of a sample, nearest rank.
    pub fn p50_p95(v: &[f64]) -> (f64, f64) {
        if v.is_empty() {
            return (f64::NAN, f64::NAN);
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize];
        (at(0.5), at(0.95))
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
    pub fn run_observed(&self, chunks: &Receiver<JointChunk>, mut observe: impl FnMut(&Sent)) -> Result<ExecReport, DriverError> {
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
                    // Hold the last target, one command per period, until the chunk comes; a
                    // chunk that comes late is an underrun (the end of the stream is not).
                    loop {
                        match chunks.recv_timeout(period) {
                            Ok(c) => {
                                if report.chunks > 0 {
                                    report.underruns += 1;
                                }
                                break c;
                            }
                            Err(RecvTimeoutError::Disconnected) => return Ok(report),
                            Err(RecvTimeoutError::Timeout) => {
                                if let Some(row) = last {
                                    self.driver.set_target(joints(&row), row[6])?;
                                }
                                next = Instant::now();
                            }
                        }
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
                let lateness_us = Instant::now().saturating_duration_since(next).as_secs_f64() * 1e6;
                report.lateness_us.push(lateness_us);
                self.driver.set_target(joints(row), row[6])?;
                observe(&Sent { chunk: report.chunks - 1, row: *row, lateness_us, at: std::time::SystemTime::now() });
                report.commands += 1;
                last = Some(*row);
                next += period;
            }
        }
        Ok(report)
    }
}

fn joints(row: &[f64; 7]) -> [f64; 6] {
    [row[0], row[1], row[2], row[3], row[4], row[5]]
}
