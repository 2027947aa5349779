//! A virtual PiPER on a bus, for tests and `bas piper emulate`: enable bits (it takes a few enable
//! requests, like the real arm), CAN/joint mode, a firmware set point that tracks the targets
//! under a velocity limit, quick stop, gripper, feedback at 200 Hz (joints, gripper, status, end
//! pose, driver fast frames; driver slow frames at 40 Hz), limit and firmware replies. Named as
//! what it is: an emulator, not the arm.
//!
//! What follows the set point is an [`ArmBody`]: [`Kinematic`] (the joints are the set point, for
//! fast tests) or a physics-backed one (bas-sim's world, `bas piper emulate --physics TASK`), whose
//! measured joints lag, sag and stop at contacts as a real arm's do.

use crate::bus::{BusError, CanBus};
use crate::codec::*;
use crate::kinematics::Kinematics;
use crate::model::PiperModel;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Joint limits of the sheet (rad), as the arm reports them in 0x473 (J2's 3.14 is the sheet's
/// figure, not pi).
#[allow(clippy::approx_constant)]
pub const SHEET_LIMITS: [(f64, f64); 6] =
    [(-2.618, 2.618), (0.0, 3.14), (-2.967, 0.0), (-1.745, 1.745), (-1.22, 1.22), (-2.094, 2.094)];

#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct EmulatorConfig {
    /// Firmware version the emulated arm reports.
    #[cfg_attr(feature = "cli", arg(long, default_value = "S-V1.8-2"))]
    pub firmware: String,
    /// Enable requests (0x471 [07 02]) needed before the joints report enabled.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 2))]
    pub enable_after: u32,
    #[cfg_attr(feature = "cli", arg(skip = Duration::from_millis(5)))]
    pub period: Duration,
    /// Driver slow frames (0x261-0x266) every this many periods (40 Hz at 200 Hz).
    #[cfg_attr(feature = "cli", arg(skip = 5u64))]
    pub slow_every: u64,
    /// How fast the firmware moves each joint's set point toward its target, rad/s (the arm's
    /// URDF velocity limits; reported in the 0x473 limit replies).
    #[cfg_attr(feature = "cli", arg(skip = PiperModel::piper().velocity_limits))]
    pub max_speed_rad_s: [f64; 6],
    /// How fast the gripper's set point moves, m/s of opening (the URDF's fingers).
    #[cfg_attr(feature = "cli", arg(skip = PiperModel::piper().gripper_speed_m_s))]
    pub gripper_speed_m_s: f64,
    /// Report swapped (min > max) limits, as an ex-leader arm can.
    #[cfg_attr(feature = "cli", arg(long))]
    pub nonsense_limits: bool,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        let model = PiperModel::piper();
        Self {
            firmware: "S-V1.8-2".into(),
            enable_after: 2,
            period: Duration::from_millis(5),
            slow_every: 5,
            max_speed_rad_s: model.velocity_limits,
            gripper_speed_m_s: model.gripper_speed_m_s,
            nonsense_limits: false,
        }
    }
}

/// Where the kinematic emulator rests: a pose inside the limits.
pub const REST: [f64; 6] = [0.0, 0.3, -0.3, 0.0, 0.0, 0.0];

/// What moves when the emulated firmware moves its set point.
pub trait ArmBody: Send {
    /// Advances `dt` s with the joints driven to `setpoint` (rad) and the gripper to `gripper` (m).
    fn step(&mut self, dt: f64, setpoint: [f64; 6], gripper: f64);
    /// Measured joint angles, rad.
    fn joints(&self) -> [f64; 6];
    /// Measured gripper opening, m.
    fn gripper(&self) -> f64;
}

/// A body that is exactly where it is told to be.
#[derive(Clone, Debug, Default)]
pub struct Kinematic {
    joints: [f64; 6],
    gripper: f64,
}

impl Kinematic {
    pub fn at(joints: [f64; 6]) -> Self {
        Self { joints, gripper: 0.0 }
    }
}

impl ArmBody for Kinematic {
    fn step(&mut self, _dt: f64, setpoint: [f64; 6], gripper: f64) {
        (self.joints, self.gripper) = (setpoint, gripper);
    }
    fn joints(&self) -> [f64; 6] {
        self.joints
    }
    fn gripper(&self) -> f64 {
        self.gripper
    }
}

#[derive(Clone, Debug, Default)]
struct State {
    /// The firmware's joint set point, rad.
    joints: [f64; 6],
    target: [f64; 6],
    enabled: bool,
    enable_requests: u32,
    can_mode: bool,
    move_mode: Option<MoveMode>,
    quick_stopped: bool,
    gripper: f64,
    gripper_target: f64,
    gripper_enabled: bool,
}

pub struct Emulator {
    bus: Box<dyn CanBus>,
    codec: Codec,
    cfg: EmulatorConfig,
    st: State,
    body: Box<dyn ArmBody>,
    kinematics: Kinematics,
    /// Measured joints one period ago (the driver frames' speeds).
    last_joints: [f64; 6],
}

impl Emulator {
    /// The kinematic emulator, resting at [`REST`].
    pub fn new(bus: Box<dyn CanBus>, cfg: EmulatorConfig) -> Self {
        Self::with_body(bus, cfg, Box::new(Kinematic::at(REST)))
    }

    /// An emulator whose set point drives `body`; it starts holding where the body is.
    pub fn with_body(bus: Box<dyn CanBus>, cfg: EmulatorConfig, body: Box<dyn ArmBody>) -> Self {
        let firmware = FirmwareProfile::from_version(&cfg.firmware)
            .unwrap_or_else(FirmwareProfile::default_current);
        let (joints, gripper) = (body.joints(), body.gripper());
        let st =
            State { joints, target: joints, gripper, gripper_target: gripper, ..State::default() };
        let codec = Codec { offset: 0, firmware };
        Self { bus, codec, cfg, st, body, kinematics: Kinematics::piper(), last_joints: joints }
    }

    /// Runs until `stop` is set. Bus-off is survived: the emulated controller restarts after 50 ms.
    pub fn run(&mut self, stop: &Arc<AtomicBool>) -> Result<(), BusError> {
        let mut next = Instant::now();
        let mut cycle = 0u64;
        while !stop.load(Ordering::Relaxed) {
            loop {
                match self.bus.recv_timeout(Duration::ZERO) {
                    Ok(Some(r)) => {
                        if let Ok(m) = self.codec.decode(&r.frame) {
                            self.handle(m)?;
                        }
                    }
                    Ok(None) => break,
                    Err(BusError::BusOff) => {
                        std::thread::sleep(Duration::from_millis(50));
                        self.bus.restart()?;
                    }
                    Err(BusError::ErrorFrame(_)) => {}
                    Err(e) => return Err(e),
                }
            }
            self.step(self.cfg.period.as_secs_f64());
            match self.feedback(cycle) {
                Ok(()) | Err(BusError::BusOff) => {}
                Err(e) => return Err(e),
            }
            cycle += 1;
            next += self.cfg.period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now;
            }
        }
        Ok(())
    }

    fn send(&mut self, m: Message) -> Result<(), BusError> {
        match self.codec.encode(&m) {
            Ok(f) => self.bus.send(&f),
            Err(e) => {
                tracing::error!("emulator cannot encode {m:?}: {e}");
                Ok(())
            }
        }
    }

    fn handle(&mut self, m: Message) -> Result<(), BusError> {
        let st = &mut self.st;
        match m {
            Message::Enable { motor: 7, enable: true } => {
                st.enable_requests += 1;
                if st.enable_requests >= self.cfg.enable_after {
                    st.enabled = true;
                    st.quick_stopped = false;
                }
            }
            Message::Enable { enable: false, .. } => {
                st.enabled = false;
                st.enable_requests = 0;
            }
            Message::Mode(c) => {
                st.can_mode = c.ctrl_mode == CtrlMode::Can;
                st.move_mode = Some(c.move_mode);
            }
            Message::JointTarget { pair, a, b } => {
                let i = usize::from(pair) * 2;
                st.target[i] = a;
                st.target[i + 1] = b;
            }
            Message::GripperCtrl(g) => {
                st.gripper_target = g.stroke_m;
                st.gripper_enabled =
                    matches!(g.enable, GripperEnable::Enable | GripperEnable::EnableClearError);
            }
            Message::MotionCtrl1 { stop: StopAction::QuickStop, .. } => st.quick_stopped = true,
            Message::MotionCtrl1 { stop: StopAction::Resume, .. } => {
                st.quick_stopped = false;
                st.enabled = false;
                st.enable_requests = 0;
            }
            Message::Query { motor, kind } => {
                let motors: Vec<u8> = if motor == 7 { (1..=6).collect() } else { vec![motor] };
                for m in motors {
                    let (lo, hi) = SHEET_LIMITS[usize::from(m - 1)];
                    let (lo, hi) = if self.cfg.nonsense_limits { (hi, lo) } else { (lo, hi) };
                    let reply = if kind == 1 {
                        Message::MotorLimitsReply(MotorLimits {
                            motor: m,
                            max_angle_rad: Some(hi),
                            min_angle_rad: Some(lo),
                            max_speed_rad_s: Some(self.cfg.max_speed_rad_s[usize::from(m - 1)]),
                        })
                    } else {
                        Message::MotorMaxAccReply { motor: m, max_acc_rad_s2: 5.0 }
                    };
                    self.send(reply)?;
                }
            }
            Message::FirmwareRequest => {
                let mut bytes = b"HW-V1.0\0\0\0".to_vec();
                bytes.extend_from_slice(self.cfg.firmware.as_bytes());
                bytes.resize(bytes.len().div_ceil(8) * 8, 0);
                for c in bytes.chunks(8) {
                    let mut d = [0u8; 8];
                    d.copy_from_slice(c);
                    self.send(Message::FirmwareChunk(d))?;
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn step(&mut self, dt: f64) {
        let st = &mut self.st;
        let moving =
            st.enabled && !st.quick_stopped && st.can_mode && st.move_mode == Some(MoveMode::J);
        if moving {
            for ((j, t), v) in st.joints.iter_mut().zip(st.target).zip(self.cfg.max_speed_rad_s) {
                *j += (t - *j).clamp(-v * dt, v * dt);
            }
        }
        if st.gripper_enabled {
            let max = self.cfg.gripper_speed_m_s * dt;
            st.gripper += (st.gripper_target - st.gripper).clamp(-max, max);
        }
        self.last_joints = self.body.joints();
        self.body.step(dt, st.joints, st.gripper);
    }

    fn feedback(&mut self, cycle: u64) -> Result<(), BusError> {
        let st = self.st.clone();
        let (joints, gripper) = (self.body.joints(), self.body.gripper());
        let reached = joints.iter().zip(st.target).all(|(j, t)| (j - t).abs() < 1e-3);
        self.send(Message::Status(ArmStatus {
            ctrl_mode: if st.can_mode { CtrlMode::Can } else { CtrlMode::Standby },
            arm_state: if st.quick_stopped { ArmState::EmergencyStop } else { ArmState::Normal },
            move_mode: st.move_mode.unwrap_or(MoveMode::P),
            teach_status: 0,
            motion_status: if reached { MotionStatus::Reached } else { MotionStatus::NotReached },
            trajectory: 0,
            angle_limit: [false; 6],
            comm_error: [false; 6],
            spare_bits: 0,
        }))?;
        for pair in 0..3u8 {
            let i = usize::from(pair) * 2;
            self.send(Message::Joints { pair, a: joints[i], b: joints[i + 1] })?;
        }
        // The TCP in the base frame, roll-pitch-yaw about fixed x, y, z (the sheet's 0x2A2-0x2A4).
        let (p, r) = self.kinematics.tcp_pose(&joints);
        let (rz, ry, rx) = r.to_euler(glam::EulerRot::ZYX);
        for (part, a, b) in
            [(PosePart::XY, p.x, p.y), (PosePart::ZRx, p.z, rx), (PosePart::RyRz, ry, rz)]
        {
            self.send(Message::EndPose { part, a, b })?;
        }
        self.send(Message::Gripper(GripperFeedback {
            stroke_m: gripper,
            torque_nm: 0.0,
            status: if st.gripper_enabled { 0x40 } else { 0 },
        }))?;
        let period = self.cfg.period.as_secs_f64();
        for m in 1..=6u8 {
            let j = usize::from(m - 1);
            self.send(Message::DriverFast(DriverFast {
                motor: m,
                speed_rad_s: (joints[j] - self.last_joints[j]) / period,
                current_a: 0.0,
                position_rad: joints[j],
            }))?;
        }
        if cycle.is_multiple_of(self.cfg.slow_every) {
            for m in 1..=6u8 {
                self.send(Message::DriverSlow(DriverSlow {
                    motor: m,
                    voltage_v: 24.0,
                    driver_temp_c: 35,
                    motor_temp_c: 30,
                    status: if st.enabled { 0x40 } else { 0 },
                    bus_current_a: 0.5,
                }))?;
            }
        }
        Ok(())
    }
}
