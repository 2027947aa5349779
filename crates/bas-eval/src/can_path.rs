//! Campaign episodes on the real driver path (`bas eval --arm-path can`): the
//! carrier's chunks, calibrated as on the direct path, are played by the chunk executor over a
//! virtual CAN bus to bas-piper's emulator, whose body is the Rapier arm of this episode's own
//! world. Each row becomes joint targets through the driver-side IK just before it is sent,
//! against the joints the driver measures then (`bas_piper::ee::Follower`, the simulator's own
//! controller plus the driver's singularity guard); a refused row holds. Camera frames and goal
//! checks come from that same world.
//!
//! The episode runs in real time (one step per executed command, 20 Hz). The next chunk is
//! made while the current chunk's last row runs, as a deployed client pipelines its inference,
//! so its observation is one step earlier than on the direct path.

use crate::rollout::{Backend, ChunkSource, EpisodeResult, MaskSource, RolloutError};
use bas_carrier::ACTION_DIM;
use bas_carrier::policy::Policy;
use bas_gate::{BoxError, Mode};
use bas_piper::bus::VirtualBus;
use bas_piper::driver::{Driver, DriverConfig};
use bas_piper::ee::Follower;
use bas_piper::emulator::{Emulator, EmulatorConfig};
use bas_piper::executor::{ChunkExecutor, ExecReport};
use bas_piper::kinematics::Kinematics;
use bas_piper::model::PiperModel;
use bas_piper::record::{CalibrationTrace, PiperRecorder};
use bas_sim::emulated::PhysicsArm;
use bas_sim::episode::{CONTROL_HZ, Episode};
use bas_sim::intervention::Condition;
use bas_sim::task::Task;
use bas_sim::view::{CameraName, View};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, SystemTime};

/// Which way the campaign's actions reach the arm.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum ArmPath {
    /// The simulator's EE-delta controller moves the arm (fast, not real time).
    #[default]
    Direct,
    /// IK, chunk executor, driver and CAN bus to the physics-backed PiPER emulator, in real time.
    Can,
}

/// The driver side of one CAN-path episode.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct CanStats {
    pub commands: usize,
    /// Command lateness against the executor's deadlines, us.
    pub lateness_p50_us: f64,
    pub lateness_p95_us: f64,
    pub lateness_p99_us: f64,
    /// Chunks that came after the previous chunk ran out.
    pub underruns: usize,
    /// Watchdog quick stops (no new target for the watchdog's time).
    pub quick_stops: u64,
    /// Rows the IK refused (out of reach, an IK branch jump, a singularity); the arm held instead.
    pub refused_rows: usize,
    /// Targets the driver refused.
    pub driver_refusals: u64,
}

/// Longest wait for one command to go out before the episode is abandoned.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(2);

fn failed(what: &'static str, step: usize, e: impl Into<BoxError>) -> RolloutError {
    RolloutError::Backend { what, step, source: e.into() }
}

/// Where one CAN-path episode's arm and recording go.
#[derive(Clone, Copy, Debug)]
pub struct CanSetup<'a> {
    /// A virtual bus no other episode uses at the same time.
    pub bus: &'a str,
    /// An MCAP file for the episode: camera frames, measured joints, commands and their timing,
    /// and each chunk's calibration trace.
    pub record: Option<&'a Path>,
}

/// One episode as `carrier_episode` runs it, with the arm on the CAN path.
pub fn can_episode(
    task: &Task,
    condition: Condition,
    seed: u64,
    policy: &dyn Policy,
    view: &mut View,
    mode: Mode,
    backend: Option<Backend<'_>>,
    mask: MaskSource,
    setup: CanSetup<'_>,
) -> Result<EpisodeResult, RolloutError> {
    let recording = match setup.record {
        Some(path) => Some(Recording::start(
            PiperRecorder::create(path).map_err(|e| failed("creating the recording", 0, e))?,
        )),
        None => None,
    };
    let (ep, _) = Episode::reset(task, condition, seed)?;
    let mut source = ChunkSource::new(&ep, policy, mode, backend, mask)?;
    // The first chunk is made from the episode as reset, as on the direct path; the world then
    // runs on while the driver starts up.
    let first = observe(&ep, &mut source, view)?;
    let ep = Arc::new(Mutex::new(ep));
    let lock = || ep.lock().unwrap_or_else(|e| e.into_inner());
    let stop = Arc::new(AtomicBool::new(false));
    let open = |what| VirtualBus::open(setup.bus).map_err(|e| failed(what, 0, e));
    let mut emulator = Emulator::with_body(
        Box::new(open("opening the emulator's bus")?),
        EmulatorConfig::default(),
        Box::new(PhysicsArm::of(ep.clone())),
    );
    let emulator_stop = stop.clone();
    let emulator = std::thread::Builder::new()
        .name("piper-emulator".into())
        .spawn(move || emulator.run(&emulator_stop))
        .map_err(|e| failed("starting the emulator", 0, e))?;
    let run = || -> Result<EpisodeResult, RolloutError> {
        let driver = Driver::start(Box::new(open("opening the driver's bus")?), driver_config())
            .map_err(|e| failed("starting the driver", 0, e))?;
        let mut r = EpisodeResult::new(seed);
        let refused = AtomicUsize::new(0);
        let record = recording.as_ref().map(|r| r.entries.clone());
        let exec_report = std::thread::scope(|s| {
            let (chunks, queue) = mpsc::channel::<Vec<[f64; 7]>>();
            let (sent_tx, sent) = mpsc::channel::<()>();
            let exec =
                ChunkExecutor { driver: &driver, control_hz: CONTROL_HZ, execute_rows: None };
            let (driver, refused, commands) = (&driver, &refused, record.clone());
            let executor = s.spawn(move || {
                let (limits, gripper) = driver.limits();
                let k = Kinematics::piper().within(&limits);
                let mut follower = Follower::guarded();
                let mut seed: Option<[f64; 6]> = None;
                let target = |a: &[f64; 7]| {
                    let (measured, _) = driver.joints();
                    let from = *seed.get_or_insert(measured);
                    let (t, refusal) = follower.row(&k, &measured, from, a, gripper);
                    if let Some(e) = refusal {
                        tracing::debug!("row refused: {e}");
                        refused.fetch_add(1, Ordering::Relaxed);
                    }
                    seed = Some(t.joints);
                    let [j1, j2, j3, j4, j5, j6] = t.joints;
                    [j1, j2, j3, j4, j5, j6, t.opening]
                };
                exec.run_closed_loop(&queue, target, |sent| {
                    if let Some(rec) = &commands {
                        let (joints, gripper) = driver.joints();
                        let _ = rec.send(Entry::Command(*sent, joints, gripper));
                    }
                    let _ = sent_tx.send(());
                })
            });
            let io = Io { chunks, sent: &sent, record };
            let played = play(&lock, &mut source, view, first, io, &mut r);
            // `play` dropped the chunk sender: the executor finishes what it holds and returns.
            let report = executor.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
            let report = report.map_err(|e| failed("executing the chunks", r.steps, e))?;
            if let Some(fault) = report.fault.clone() {
                return Err(failed("executing the chunks", r.steps, fault));
            }
            played.map(|()| report)
        })?;
        let refused_rows = refused.into_inner();
        let health = driver.state().health;
        let p = |q: f64| ExecReport::quantile(&exec_report.lateness_us, q);
        r.can = Some(CanStats {
            commands: exec_report.commands,
            lateness_p50_us: p(0.5),
            lateness_p95_us: p(0.95),
            lateness_p99_us: p(0.99),
            underruns: exec_report.underruns,
            quick_stops: health.watchdog_trips,
            refused_rows,
            driver_refusals: health.refusals,
        });
        drop(driver.shutdown());
        if let Some(rec) = recording {
            rec.finish().map_err(|e| failed("finishing the recording", r.steps, e))?;
        }
        Ok(r.finish(&lock()))
    };
    let result = run();
    stop.store(true, Ordering::Relaxed);
    match emulator.join() {
        Ok(Ok(())) => result,
        Ok(Err(e)) => result.and(Err(failed("running the emulator", 0, e))),
        Err(p) => std::panic::resume_unwind(p),
    }
}

/// The driver as the campaign runs it: joints as fast as the arm's sheet allows (its URDF
/// velocity limits, the fastest 5 rad/s; the emulated firmware holds each joint to its own), with
/// the watchdog at three control periods (a command goes out every 50 ms). The carrier learnt from
/// the simulator's arm, which moves at those rates: at the driver's default 1.5 rad/s and a
/// gripper at 0.1 m/s the direct path itself loses half its successes (measured, docs/piper.md).
fn driver_config() -> DriverConfig {
    let fastest = PiperModel::piper().velocity_limits.into_iter().fold(0.0, f64::max);
    DriverConfig {
        watchdog: Duration::from_secs_f64(3.0 / CONTROL_HZ),
        max_joint_speed_rad_s: fastest,
        ..DriverConfig::default()
    }
}

/// Observes and makes chunks and hands their executed rows to the executor until the episode is
/// done; each command sent after the first ends a step.
fn play<'e>(
    lock: &impl Fn() -> std::sync::MutexGuard<'e, Episode>,
    source: &mut ChunkSource<'_, '_>,
    view: &mut View,
    first: Observed,
    io: Io<'_>,
    r: &mut EpisodeResult,
) -> Result<(), RolloutError> {
    let Io { chunks, sent, record } = io;
    let rows = source.shape().execute;
    let mut started = false;
    let mut next = Some(first);
    loop {
        let (frame, wrist, state, step, reference) = match next.take() {
            Some(o) => o,
            None => {
                let ep = lock();
                if ep.done {
                    return Ok(());
                }
                observe(&ep, source, view)?
            }
        };
        let action = source.next(&frame, wrist.as_deref(), &state, step, reference, r)?;
        if let Some(rec) = &record {
            let t = SystemTime::now();
            let trace = CalibrationTrace {
                chunk: r.chunks - 1,
                mode: source.mode().to_string(),
                tau: r.tau.last().copied().unwrap_or(0.0),
                residual_norm: r.residual_norm.last().copied().unwrap_or(0.0),
                latency_us: (source.mode() != Mode::Frozen)
                    .then(|| r.latency_us.last().copied())
                    .flatten(),
            };
            let _ = rec.send(Entry::Chunk(t, frame, trace));
        }
        let chunk: Vec<[f64; 7]> = action
            .chunks(ACTION_DIM)
            .take(rows)
            .map(|row| std::array::from_fn(|i| f64::from(row[i])))
            .collect();
        for row in action.chunks(ACTION_DIM).take(rows) {
            r.executed(&std::array::from_fn(|i| row[i]));
        }
        let n = chunk.len();
        if chunks.send(chunk).is_err() {
            return Ok(()); // the executor stopped; its error is reported by the caller
        }
        for _ in 0..n {
            sent.recv_timeout(COMMAND_TIMEOUT)
                .map_err(|e| failed("waiting for a command", step, e))?;
            if std::mem::replace(&mut started, true) && lock().advance_clock() {
                return Ok(());
            }
        }
    }
}

/// The loop's ends: chunks to the executor, its sent commands back, the recording.
struct Io<'a> {
    chunks: mpsc::Sender<Vec<[f64; 7]>>,
    sent: &'a mpsc::Receiver<()>,
    record: Option<mpsc::Sender<Entry>>,
}

/// What the recording thread writes.
enum Entry {
    /// A chunk's observation (the agent view) and its calibration trace.
    Chunk(SystemTime, bas_render::Frame, CalibrationTrace),
    /// A command as sent, with the joints and gripper the driver measured then.
    Command(bas_piper::executor::Sent, [f64; 6], f64),
}

/// The episode's MCAP, written on a thread of its own, so that no file write (a camera frame per
/// chunk) runs on the executor's thread between two commands or holds a lock the executor needs.
struct Recording {
    entries: mpsc::Sender<Entry>,
    writer: std::thread::JoinHandle<Result<u64, BoxError>>,
}

impl Recording {
    fn start(mut rec: PiperRecorder) -> Self {
        let (entries, queue) = mpsc::channel();
        let writer = std::thread::spawn(move || {
            for e in queue {
                match e {
                    Entry::Chunk(t, frame, trace) => {
                        rec.camera(t, frame.width, frame.height, &frame.rgb);
                        rec.calibration(t, &trace);
                    }
                    Entry::Command(sent, joints, gripper) => rec.log(&sent, joints, gripper),
                }
            }
            rec.finish().map_err(BoxError::from)
        });
        Self { entries, writer }
    }

    /// Writes what is queued (every other sender must be gone) and closes the file.
    fn finish(self) -> Result<u64, BoxError> {
        drop(self.entries);
        self.writer.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
    }
}

/// What a chunk is made from: the agent view, the state, the step and the reference action.
/// The agent view, the wrist view where the policy reads it, the state, the step and the
/// reference action.
type Observed = (bas_render::Frame, Option<Vec<u8>>, [f32; 8], usize, Option<[f32; 7]>);

fn observe(
    ep: &Episode,
    source: &mut ChunkSource<'_, '_>,
    view: &mut View,
) -> Result<Observed, RolloutError> {
    let frame = view.render(ep, CameraName::Agent)?;
    let wrist = match source.shape().wrist {
        true => Some(view.render(ep, CameraName::Wrist)?.rgb),
        false => None,
    };
    Ok((frame, wrist, ep.observation().state, ep.steps, source.reference_action(ep)))
}
