//! The driver: start-up (feedback present, limit and firmware queries, enable loop with
//! verification, gripper enable, mode), a streaming thread at `rate_hz` against absolute deadlines,
//! the aggregated arm state with the age of every value, and the safety layer every command passes:
//! limits (the tighter of the project's and the arm's own 0x473; nonsense refuses start-up), a
//! per-step velocity limit, NaN/Inf refused, a host watchdog that quick-stops (0x150 B0=01) when no
//! new target arrives in time, an e-stop, and no flash-writing frame unless explicitly allowed.

use crate::bus::{BusError, CanBus};
use crate::codec::*;
use crate::model::PiperModel;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error(
        "no feedback from the arm on {bus} within {ms} ms: is it powered, on this bus, and not configured as a leader?"
    )]
    NoFeedback { bus: String, ms: u128 },
    #[error("the arm did not report all six joints enabled within {ms} ms (enabled: {enabled:?})")]
    EnableTimeout { ms: u128, enabled: [bool; 6] },
    #[error("the arm still reports joints enabled after {ms} ms (enabled: {enabled:?})")]
    DisableTimeout { ms: u128, enabled: [bool; 6] },
    #[error("refusing to start: nonsense joint limits from the arm: {0}")]
    NonsenseLimits(String),
    #[error("joint {joint} target {value} rad is outside [{min}, {max}]")]
    Limit { joint: usize, value: f64, min: f64, max: f64 },
    #[error("gripper target {value} m is outside [{min}, {max}]")]
    GripperLimit { value: f64, min: f64, max: f64 },
    #[error("{what} is {value}, expected a finite number")]
    NonFinite { what: String, value: f64 },
    #[error("refusing the plan before the arm moves: chunk {chunk} row {row}: {problem}")]
    Plan { chunk: usize, row: usize, problem: String },
    #[error("e-stop is engaged: release it before sending targets")]
    EStopped,
    #[error(
        "no joint feedback from the arm for more than {ms} ms: motion stopped (is it powered and on the bus?); restart the driver to move again"
    )]
    FeedbackLost { ms: u128 },
    #[error("refusing to send {0}: it writes the arm's flash (set allow_flash_writes)")]
    FlashWrite(String),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Codec(#[from] CodecError),
}

#[derive(Clone, Debug)]
pub struct DriverConfig {
    pub rate_hz: f64,
    /// Quick stop when no new target arrived for this long.
    pub watchdog: Duration,
    /// Start-up: how long to wait for the arm's first feedback.
    pub feedback_timeout: Duration,
    /// While streaming: joint feedback older than this is a fault (the arm stopped answering):
    /// quick stop, no motion until the driver restarts.
    pub feedback_watchdog: Duration,
    pub enable_timeout: Duration,
    /// 0x151 speed, percent.
    pub speed_percent: u8,
    /// Per-step velocity limit: the commanded joints move at most this fast toward the target.
    pub max_joint_speed_rad_s: f64,
    /// The project's limits (from its URDF); combined with the arm's own.
    pub joint_limits: [(f64, f64); 6],
    pub gripper_range: (f64, f64),
    pub gripper_torque_nm: f64,
    pub allow_flash_writes: bool,
}

impl Default for DriverConfig {
    fn default() -> Self {
        let model = PiperModel::piper();
        Self {
            rate_hz: 200.0,
            watchdog: Duration::from_millis(100),
            feedback_timeout: Duration::from_secs(1),
            // 40 of the arm's 5 ms feedback periods.
            feedback_watchdog: Duration::from_millis(200),
            enable_timeout: Duration::from_secs(5),
            speed_percent: 50,
            max_joint_speed_rad_s: 1.5,
            joint_limits: model.joint_limits,
            gripper_range: model.gripper_range,
            gripper_torque_nm: 1.0,
            allow_flash_writes: false,
        }
    }
}

/// Counters of what went wrong.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Health {
    pub frames_rx: u64,
    pub frames_tx: u64,
    pub bus_errors: u64,
    pub bus_off_recoveries: u64,
    pub watchdog_trips: u64,
    pub refusals: u64,
    /// Times the arm's joint feedback went stale while streaming (0 or 1: the fault latches).
    pub feedback_losses: u64,
}

/// The aggregated arm state; every `*_age_s` is how old that value is (None: never received).
#[derive(Clone, Debug, Default, Serialize)]
pub struct ArmState {
    pub joints_rad: [f64; 6],
    pub joints_age_s: Option<f64>,
    pub gripper_m: f64,
    pub gripper_age_s: Option<f64>,
    pub status: Option<ArmStatus>,
    pub status_age_s: Option<f64>,
    pub enabled: [bool; 6],
    pub enabled_age_s: Option<f64>,
    pub firmware: Option<String>,
    pub limits: [(f64, f64); 6],
    pub quick_stopped: bool,
    pub estop: bool,
    /// The arm stopped answering while streaming (`DriverConfig::feedback_watchdog`).
    pub feedback_lost: bool,
    pub health: Health,
    /// Start lateness of the streaming cycles (us), most recent last.
    #[serde(skip)]
    pub lateness_us: Vec<f64>,
}

#[derive(Default)]
struct Received {
    joints: [f64; 6],
    joints_at: [Option<Instant>; 3],
    gripper: f64,
    gripper_at: Option<Instant>,
    status: Option<ArmStatus>,
    status_at: Option<Instant>,
    enabled: [bool; 6],
    enabled_at: [Option<Instant>; 6],
}

/// Cycles of start lateness kept for `ArmState::lateness_us`.
const LATENESS_KEPT: usize = 4096;

struct Shared {
    rx: Mutex<Received>,
    lateness_us: Mutex<std::collections::VecDeque<f64>>,
    target: Mutex<Option<(Target, Instant)>>,
    state: Mutex<ArmState>,
    estop: AtomicBool,
    stop: AtomicBool,
    feedback_lost: AtomicBool,
}

#[derive(Clone, Copy, Debug)]
struct Target {
    joints: [f64; 6],
    gripper: f64,
}

/// Is this a frame that writes the arm's flash (or its zero positions)?
pub fn writes_flash(m: &Message) -> bool {
    match m {
        Message::LeaderFollower { .. } | Message::SetLimits(_) => true,
        Message::JointConfig(c) => c.set_zero,
        Message::GripperCtrl(g) => g.set_zero,
        _ => false,
    }
}

struct Link {
    bus: Box<dyn CanBus>,
    codec: Codec,
    allow_flash: bool,
}

impl Link {
    fn send(&mut self, m: &Message, health: &mut Health) -> Result<(), DriverError> {
        if writes_flash(m) && !self.allow_flash {
            health.refusals += 1;
            tracing::warn!("refused {m:?}: flash write not allowed");
            return Err(DriverError::FlashWrite(format!("{m:?}")));
        }
        let f = self.codec.encode(m)?;
        self.bus.send(&f)?;
        health.frames_tx += 1;
        Ok(())
    }
}

fn update(rx: &mut Received, m: &Message, at: Instant) {
    match *m {
        Message::Joints { pair, a, b } if pair < 3 => {
            let i = usize::from(pair) * 2;
            rx.joints[i] = a;
            rx.joints[i + 1] = b;
            rx.joints_at[usize::from(pair)] = Some(at);
        }
        Message::Gripper(g) => {
            rx.gripper = g.stroke_m;
            rx.gripper_at = Some(at);
        }
        Message::Status(s) => {
            rx.status = Some(s);
            rx.status_at = Some(at);
        }
        Message::DriverSlow(s) if (1..=6).contains(&s.motor) => {
            rx.enabled[usize::from(s.motor - 1)] = s.enabled();
            rx.enabled_at[usize::from(s.motor - 1)] = Some(at);
        }
        _ => {}
    }
}

pub struct Driver {
    gripper_range: (f64, f64),
    feedback_watchdog: Duration,
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<Box<dyn CanBus>>>,
}

impl Driver {
    /// Runs the start-up sequence on `bus`, then streams on its own thread.
    pub fn start(bus: Box<dyn CanBus>, cfg: DriverConfig) -> Result<Self, DriverError> {
        let mut link = Link { bus, codec: Codec::default(), allow_flash: cfg.allow_flash_writes };
        let up = start_up(&mut link, &cfg)?;
        let bus_name = link.bus.name().to_string();
        tracing::info!(bus = %bus_name, firmware = ?up.firmware, "PiPER enabled, streaming at {} Hz", cfg.rate_hz);
        let state = ArmState {
            firmware: up.firmware,
            limits: up.limits,
            health: up.health,
            ..ArmState::default()
        };
        let shared = Arc::new(Shared {
            rx: Mutex::new(up.rx),
            lateness_us: Mutex::new(std::collections::VecDeque::with_capacity(LATENESS_KEPT)),
            target: Mutex::new(None),
            state: Mutex::new(state),
            estop: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            feedback_lost: AtomicBool::new(false),
        });
        let s2 = shared.clone();
        let gripper_range = cfg.gripper_range;
        let feedback_watchdog = cfg.feedback_watchdog;
        let thread = std::thread::Builder::new()
            .name("piper-stream".into())
            .spawn(move || stream(link, cfg, s2))
            .map_err(|e| {
                DriverError::Bus(BusError::Io { name: bus_name, message: e.to_string() })
            })?;
        Ok(Self { gripper_range, feedback_watchdog, shared, thread: Some(thread) })
    }

    /// A new joint (rad) + gripper (m) target. Checked here; the streaming thread approaches it
    /// under the velocity limit.
    pub fn set_target(&self, joints: [f64; 6], gripper_m: f64) -> Result<(), DriverError> {
        let refuse = |e: DriverError| {
            self.lock_state().health.refusals += 1;
            tracing::warn!("refused target: {e}");
            Err(e)
        };
        if self.shared.feedback_lost.load(Ordering::Relaxed) {
            return Err(DriverError::FeedbackLost { ms: self.feedback_watchdog.as_millis() });
        }
        if self.shared.estop.load(Ordering::Relaxed) {
            return refuse(DriverError::EStopped);
        }
        let limits = self.lock_state().limits;
        for (j, &v) in joints.iter().enumerate() {
            if !v.is_finite() {
                return refuse(DriverError::NonFinite {
                    what: format!("joint {} target", j + 1),
                    value: v,
                });
            }
            let (min, max) = limits[j];
            if v < min || v > max {
                return refuse(DriverError::Limit { joint: j + 1, value: v, min, max });
            }
        }
        if !gripper_m.is_finite() {
            return refuse(DriverError::NonFinite {
                what: "gripper target".into(),
                value: gripper_m,
            });
        }
        let (gmin, gmax) = self.gripper_range;
        if !(gmin..=gmax).contains(&gripper_m) {
            return refuse(DriverError::GripperLimit { value: gripper_m, min: gmin, max: gmax });
        }
        *self.shared.target.lock().unwrap_or_else(|e| e.into_inner()) =
            Some((Target { joints, gripper: gripper_m }, Instant::now()));
        Ok(())
    }

    /// The joint limits (the tighter of the project's and the arm's) and the gripper range that
    /// every target is checked against.
    pub fn limits(&self) -> ([(f64, f64); 6], (f64, f64)) {
        (self.lock_state().limits, self.gripper_range)
    }

    /// E-stop: quick stop now and refuse targets until `release_estop`.
    pub fn estop(&self) {
        self.shared.estop.store(true, Ordering::Relaxed);
    }

    pub fn release_estop(&self) {
        self.shared.estop.store(false, Ordering::Relaxed);
    }

    pub fn state(&self) -> ArmState {
        let base = self.lock_state().clone();
        let mut s = snapshot(&self.shared.rx.lock().unwrap_or_else(|e| e.into_inner()), base);
        s.estop = self.shared.estop.load(Ordering::Relaxed);
        s.feedback_lost = self.shared.feedback_lost.load(Ordering::Relaxed);
        s.lateness_us = self
            .shared
            .lateness_us
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .copied()
            .collect();
        s
    }

    /// The last joint (rad) and gripper (m) feedback, without copying the whole state.
    pub fn joints(&self) -> ([f64; 6], f64) {
        let rx = self.shared.rx.lock().unwrap_or_else(|e| e.into_inner());
        (rx.joints, rx.gripper)
    }

    fn lock_state(&self) -> std::sync::MutexGuard<'_, ArmState> {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Stops streaming, quick-stops the arm (damped; it does not fall) and returns the bus.
    pub fn shutdown(mut self) -> Option<Box<dyn CanBus>> {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.thread.take().and_then(|t| t.join().ok())
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// What the start-up sequence learnt.
struct StartUp {
    rx: Received,
    health: Health,
    limits: [(f64, f64); 6],
    firmware: Option<String>,
}

/// Start-up: 1. feedback present, 2. limits and firmware, 3. enable loop with verification,
/// 4. gripper enable, 5. joint-streaming mode. The arm then holds where it is.
fn start_up(link: &mut Link, cfg: &DriverConfig) -> Result<StartUp, DriverError> {
    let mut health = Health::default();
    let mut rx = Received::default();
    wait_for_feedback(link, cfg.feedback_timeout, &mut rx, &mut health)?;
    let (arm_limits, firmware) = query_limits_and_firmware(link, &mut rx, &mut health)?;
    let limits = combine_limits(&cfg.joint_limits, &arm_limits)?;
    set_enabled(link, true, cfg.enable_timeout, &mut rx, &mut health)?;
    link.send(
        &Message::GripperCtrl(GripperCtrl {
            stroke_m: 0.0,
            torque_nm: cfg.gripper_torque_nm,
            enable: GripperEnable::Enable,
            set_zero: false,
        }),
        &mut health,
    )?;
    link.send(&Message::Mode(ModeCtrl::joint_streaming(cfg.speed_percent)), &mut health)?;
    Ok(StartUp { rx, health, limits, firmware })
}

fn recv_into(
    link: &mut Link,
    wait: Duration,
    rx: &mut Received,
    health: &mut Health,
) -> Result<Option<Message>, DriverError> {
    let Some(r) = link.bus.recv_timeout(wait)? else { return Ok(None) };
    health.frames_rx += 1;
    match link.codec.decode(&r.frame) {
        Ok(m) => {
            update(rx, &m, r.at);
            Ok(Some(m))
        }
        Err(_) => {
            health.bus_errors += 1;
            Ok(None)
        }
    }
}

fn wait_for_feedback(
    link: &mut Link,
    timeout: Duration,
    rx: &mut Received,
    health: &mut Health,
) -> Result<(), DriverError> {
    let t0 = Instant::now();
    while t0.elapsed() <= timeout {
        if let Some(Message::Status(_)) = recv_into(link, Duration::from_millis(10), rx, health)? {
            return Ok(());
        }
    }
    Err(DriverError::NoFeedback { bus: link.bus.name().to_string(), ms: timeout.as_millis() })
}

/// 0x472 limit queries (-> 0x473) and the firmware request (-> 0x4AF); both only read. The codec
/// switches to the layouts of the firmware the arm reports.
fn query_limits_and_firmware(
    link: &mut Link,
    rx: &mut Received,
    health: &mut Health,
) -> Result<([Option<(f64, f64)>; 6], Option<String>), DriverError> {
    for motor in 1..=6u8 {
        link.send(&Message::Query { motor, kind: 1 }, health)?;
    }
    link.send(&Message::FirmwareRequest, health)?;
    let mut arm_limits: [Option<(f64, f64)>; 6] = [None; 6];
    let mut fw = FirmwareAssembler::default();
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_millis(300)
        && (arm_limits.iter().any(Option::is_none) || fw.software_version().is_none())
    {
        match recv_into(link, Duration::from_millis(5), rx, health)? {
            Some(Message::MotorLimitsReply(l)) if (1..=6).contains(&l.motor) => {
                if let (Some(hi), Some(lo)) = (l.max_angle_rad, l.min_angle_rad) {
                    arm_limits[usize::from(l.motor - 1)] = Some((lo, hi));
                }
            }
            Some(Message::FirmwareChunk(c)) => fw.push(c),
            _ => {}
        }
    }
    let version = fw.software_version();
    match version.as_deref().and_then(FirmwareProfile::from_version) {
        Some(p) => link.codec.firmware = p,
        None => tracing::warn!(
            "no firmware version from the arm; assuming S-V1.8-2 layouts (MIT frames are not sent)"
        ),
    }
    Ok((arm_limits, version))
}

/// Sends enable (or disable) requests every 10 ms until all six joints report it in fresh
/// driver frames, or `timeout`.
fn set_enabled(
    link: &mut Link,
    enable: bool,
    timeout: Duration,
    rx: &mut Received,
    health: &mut Health,
) -> Result<(), DriverError> {
    let t2 = Instant::now();
    let mut last = t2 - Duration::from_secs(1);
    loop {
        let all_fresh = rx.enabled_at.iter().all(|t| t.is_some_and(|t| t >= t2));
        if all_fresh && rx.enabled.iter().all(|&e| e == enable) {
            return Ok(());
        }
        if t2.elapsed() > timeout {
            return Err(if enable {
                DriverError::EnableTimeout { ms: timeout.as_millis(), enabled: rx.enabled }
            } else {
                DriverError::DisableTimeout { ms: timeout.as_millis(), enabled: rx.enabled }
            });
        }
        if last.elapsed() >= Duration::from_millis(10) {
            link.send(&Message::Enable { motor: 7, enable }, health)?;
            last = Instant::now();
        }
        recv_into(link, Duration::from_millis(2), rx, health)?;
    }
}

/// What the arm says about itself, read without moving it: feedback for `listen`, its limits
/// (None where it did not answer) and its firmware. For `bas piper status`.
#[derive(Clone, Debug, Serialize)]
pub struct Observation {
    pub bus: String,
    pub state: ArmState,
    pub arm_limits: [Option<(f64, f64)>; 6],
}

pub fn observe(
    bus: Box<dyn CanBus>,
    listen: Duration,
    feedback_timeout: Duration,
) -> Result<(Observation, Box<dyn CanBus>), DriverError> {
    let mut link = Link { bus, codec: Codec::default(), allow_flash: false };
    let mut rx = Received::default();
    let mut health = Health::default();
    wait_for_feedback(&mut link, feedback_timeout, &mut rx, &mut health)?;
    let (arm_limits, firmware) = query_limits_and_firmware(&mut link, &mut rx, &mut health)?;
    let t0 = Instant::now();
    while t0.elapsed() < listen {
        recv_into(&mut link, Duration::from_millis(5), &mut rx, &mut health)?;
    }
    let mut state = snapshot(
        &rx,
        ArmState {
            firmware,
            limits: PiperModel::piper().joint_limits,
            health,
            ..ArmState::default()
        },
    );
    if let Ok(l) = combine_limits(&state.limits, &arm_limits) {
        state.limits = l;
    }
    Ok((Observation { bus: link.bus.name().to_string(), state, arm_limits }, link.bus))
}

/// Enables the arm (the start-up sequence) and leaves it holding in joint mode, for `bas piper enable`.
pub fn enable(
    bus: Box<dyn CanBus>,
    cfg: &DriverConfig,
) -> Result<(ArmState, Box<dyn CanBus>), DriverError> {
    let mut link = Link { bus, codec: Codec::default(), allow_flash: cfg.allow_flash_writes };
    let up = start_up(&mut link, cfg)?;
    let state = snapshot(
        &up.rx,
        ArmState {
            firmware: up.firmware,
            limits: up.limits,
            health: up.health,
            ..ArmState::default()
        },
    );
    Ok((state, link.bus))
}

/// Takes the torque off all joints (0x471 [07 01]) until every joint reports disabled. The arm
/// FALLS unless it is supported; callers must make sure it is.
pub fn disable(
    bus: Box<dyn CanBus>,
    timeout: Duration,
) -> Result<(ArmState, Box<dyn CanBus>), DriverError> {
    let mut link = Link { bus, codec: Codec::default(), allow_flash: false };
    let mut rx = Received::default();
    let mut health = Health::default();
    wait_for_feedback(&mut link, timeout, &mut rx, &mut health)?;
    set_enabled(&mut link, false, timeout, &mut rx, &mut health)?;
    let state = snapshot(&rx, ArmState { health, ..ArmState::default() });
    Ok((state, link.bus))
}

/// `base` with the received values and their ages filled in.
fn snapshot(rx: &Received, mut s: ArmState) -> ArmState {
    let age = |t: Option<Instant>| t.map(|t| t.elapsed().as_secs_f64());
    s.joints_rad = rx.joints;
    s.joints_age_s =
        rx.joints_at.iter().map(|t| age(*t)).try_fold(0.0f64, |a, b| b.map(|b| a.max(b)));
    s.gripper_m = rx.gripper;
    s.gripper_age_s = age(rx.gripper_at);
    s.status = rx.status;
    s.status_age_s = age(rx.status_at);
    s.enabled = rx.enabled;
    s.enabled_age_s =
        rx.enabled_at.iter().map(|t| age(*t)).try_fold(0.0f64, |a, b| b.map(|b| a.max(b)));
    s
}

/// The tighter of the project's and the arm's limits; nonsense from the arm refuses start-up.
fn combine_limits(
    ours: &[(f64, f64); 6],
    arm: &[Option<(f64, f64)>; 6],
) -> Result<[(f64, f64); 6], DriverError> {
    let mut out = *ours;
    for (j, (o, a)) in ours.iter().zip(arm).enumerate() {
        let Some((lo, hi)) = *a else {
            tracing::warn!(
                "joint {}: no limit reply from the arm; using the project's limits",
                j + 1
            );
            continue;
        };
        if !(lo.is_finite() && hi.is_finite())
            || lo >= hi
            || lo < -2.0 * std::f64::consts::PI
            || hi > 2.0 * std::f64::consts::PI
        {
            return Err(DriverError::NonsenseLimits(format!(
                "joint {} reports [{lo:.3}, {hi:.3}] rad (an ex-leader arm?)",
                j + 1
            )));
        }
        out[j] = (o.0.max(lo), o.1.min(hi));
        if out[j].0 >= out[j].1 {
            return Err(DriverError::NonsenseLimits(format!(
                "joint {}: the arm's [{lo:.3}, {hi:.3}] and the project's [{:.3}, {:.3}] do not overlap",
                j + 1,
                o.0,
                o.1
            )));
        }
    }
    Ok(out)
}

fn stream(mut link: Link, cfg: DriverConfig, shared: Arc<Shared>) -> Box<dyn CanBus> {
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let max_step = cfg.max_joint_speed_rad_s * period.as_secs_f64();
    let mut next = Instant::now();
    let mut commanded: Option<[f64; 6]> = None;
    let mut stopped_sent = false;
    let mut last_target_at: Option<Instant> = None;
    let mut health =
        std::mem::take(&mut shared.state.lock().unwrap_or_else(|e| e.into_inner()).health);
    while !shared.stop.load(Ordering::Relaxed) {
        let late = Instant::now().saturating_duration_since(next);
        {
            let mut l = shared.lateness_us.lock().unwrap_or_else(|e| e.into_inner());
            if l.len() == LATENESS_KEPT {
                l.pop_front();
            }
            l.push_back(late.as_secs_f64() * 1e6);
        }
        // Everything that arrived since the last cycle.
        loop {
            match link.bus.recv_timeout(Duration::ZERO) {
                Ok(Some(r)) => {
                    health.frames_rx += 1;
                    if let Ok(m) = link.codec.decode(&r.frame) {
                        update(&mut shared.rx.lock().unwrap_or_else(|e| e.into_inner()), &m, r.at);
                    }
                }
                Ok(None) => break,
                Err(BusError::BusOff) => {
                    health.bus_errors += 1;
                    tracing::error!("bus-off on {}: restarting the interface", link.bus.name());
                    std::thread::sleep(Duration::from_millis(10));
                    if link.bus.restart().is_ok() {
                        health.bus_off_recoveries += 1;
                    }
                    break;
                }
                Err(e) => {
                    health.bus_errors += 1;
                    tracing::warn!("bus error: {e}");
                    break;
                }
            }
        }
        // Feedback freshness: the oldest of the three joint-pair frames. A fault latches: an arm
        // that stopped answering is not moved again by this driver.
        let feedback_age = {
            let rx = shared.rx.lock().unwrap_or_else(|e| e.into_inner());
            rx.joints_at.iter().map(|a| a.map_or(Duration::MAX, |t| t.elapsed())).max()
        };
        let lost = shared.feedback_lost.load(Ordering::Relaxed);
        if !lost && feedback_age.is_some_and(|age| age > cfg.feedback_watchdog) {
            health.feedback_losses += 1;
            tracing::error!(
                "no joint feedback from the arm for more than {} ms: quick stop, motion stopped",
                cfg.feedback_watchdog.as_millis()
            );
            shared.feedback_lost.store(true, Ordering::Relaxed);
            let _ = link.send(
                &Message::MotionCtrl1 { stop: StopAction::QuickStop, track_ctrl: 0, drag_teach: 0 },
                &mut health,
            );
            stopped_sent = true;
        }
        let target = *shared.target.lock().unwrap_or_else(|e| e.into_inner());
        let estop = shared.estop.load(Ordering::Relaxed);
        let fresh = target.filter(|(_, at)| at.elapsed() <= cfg.watchdog);
        if shared.feedback_lost.load(Ordering::Relaxed) {
            // Stopped for good: nothing more is sent until the driver restarts.
        } else if estop || fresh.is_none() {
            if !stopped_sent && (estop || target.is_some()) {
                if !estop {
                    health.watchdog_trips += 1;
                    tracing::warn!(
                        "watchdog: no new target for {} ms, quick stop",
                        cfg.watchdog.as_millis()
                    );
                } else {
                    tracing::warn!("e-stop: quick stop");
                }
                let _ = link.send(
                    &Message::MotionCtrl1 {
                        stop: StopAction::QuickStop,
                        track_ctrl: 0,
                        drag_teach: 0,
                    },
                    &mut health,
                );
                stopped_sent = true;
            }
        } else if let Some((t, at)) = fresh {
            if stopped_sent && last_target_at.is_some_and(|l| at <= l) {
                // Still the target from before the stop: stay stopped until a new one comes.
            } else {
                if stopped_sent {
                    // Resume after a stop: enable again and set the mode (the arm needs both).
                    let _ = link.send(&Message::Enable { motor: 7, enable: true }, &mut health);
                    stopped_sent = false;
                }
                let from =
                    commanded.unwrap_or(shared.rx.lock().unwrap_or_else(|e| e.into_inner()).joints);
                let mut c = from;
                for j in 0..6 {
                    c[j] += (t.joints[j] - from[j]).clamp(-max_step, max_step);
                }
                commanded = Some(c);
                let _ = link.send(
                    &Message::Mode(ModeCtrl::joint_streaming(cfg.speed_percent)),
                    &mut health,
                );
                for pair in 0..3u8 {
                    let i = usize::from(pair) * 2;
                    let _ = link
                        .send(&Message::JointTarget { pair, a: c[i], b: c[i + 1] }, &mut health);
                }
                let _ = link.send(
                    &Message::GripperCtrl(GripperCtrl {
                        stroke_m: t.gripper,
                        torque_nm: cfg.gripper_torque_nm,
                        enable: GripperEnable::Enable,
                        set_zero: false,
                    }),
                    &mut health,
                );
            }
        }
        if fresh.is_some() {
            last_target_at = fresh.map(|(_, at)| at).or(last_target_at);
        }
        {
            let mut st = shared.state.lock().unwrap_or_else(|e| e.into_inner());
            let refusals = st.health.refusals;
            st.health = Health { refusals: refusals + health.refusals, ..health.clone() };
            health.refusals = 0;
            st.quick_stopped = stopped_sent;
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else if now - next > period * 10 {
            next = now; // far behind (e.g. suspended): do not burst
        }
    }
    // Clean shutdown: damped stop, never a disable (the arm would fall).
    let _ = link.send(
        &Message::MotionCtrl1 { stop: StopAction::QuickStop, track_ctrl: 0, drag_teach: 0 },
        &mut health,
    );
    link.bus
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tighter_limits_win_and_nonsense_refuses() {
        let arm = [
            Some((-1.0, 1.0)),
            None,
            Some((-3.0, 0.0)),
            Some((-1.745, 1.745)),
            Some((-1.22, 1.22)),
            Some((-2.094, 2.094)),
        ];
        let ours = PiperModel::piper().joint_limits;
        let l = combine_limits(&ours, &arm).unwrap();
        assert_eq!(l[0], (-1.0, 1.0));
        assert_eq!(l[1], ours[1]);
        assert_eq!(l[2], (-2.967, 0.0));
        let mut bad = arm;
        bad[1] = Some((3.0, 0.0));
        assert!(combine_limits(&ours, &bad).unwrap_err().to_string().contains("joint 2 reports"));
        bad[1] = Some((-100.0, 100.0));
        assert!(matches!(combine_limits(&ours, &bad), Err(DriverError::NonsenseLimits(_))));
    }

    #[test]
    fn flash_writes_are_recognised() {
        assert!(writes_flash(&Message::SetLimits(MotorLimits {
            motor: 1,
            max_angle_rad: None,
            min_angle_rad: None,
            max_speed_rad_s: None
        })));
        assert!(writes_flash(&Message::LeaderFollower { role: 0xFC, offsets: [0; 3] }));
        assert!(!writes_flash(&Message::Enable { motor: 7, enable: true }));
    }
}
