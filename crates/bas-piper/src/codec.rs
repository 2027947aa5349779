//! Every PiPER frame of the reference sheet (`piper-can.md`), both directions, typed: SI units at
//! the API (rad, m, N m, A, V, s), raw units on the wire (0.001 deg, 0.001 mm, 0.001 N m, ...),
//! big-endian two's complement. Unknown enum values decode to `Unknown(u8)`; a frame that is too
//! short is an error, never a panic. Firmware-dependent layouts come from a `FirmwareProfile`.

use crate::frame::CanFrame;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("frame {id:03X}: {len} data bytes, expected 8")]
    Length { id: u16, len: u8 },
    #[error("{what} = {value}: out of range for the wire field ({range})")]
    Range { what: &'static str, value: f64, range: String },
    #[error("{what} is {value}, expected a finite number")]
    NonFinite { what: &'static str, value: f64 },
    #[error("{0}")]
    Invalid(String),
}

type Result<T> = std::result::Result<T, CodecError>;

/// Raw joint/Euler angle unit: 0.001 deg.
pub const MDEG_PER_RAD: f64 = 180_000.0 / PI;
/// Raw position/stroke unit: 0.001 mm = 1e-6 m.
pub const UM_PER_M: f64 = 1e6;

macro_rules! wire_enum {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $v:ident = $n:expr),* $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
        pub enum $name { $($(#[$vm])* $v,)* /// A value the sheet does not list.
            Unknown(u8) }
        impl $name {
            pub fn from_u8(b: u8) -> Self { match b { $($n => Self::$v,)* other => Self::Unknown(other) } }
            pub fn to_u8(self) -> u8 { match self { $(Self::$v => $n,)* Self::Unknown(b) => b } }
        }
    };
}

wire_enum!(CtrlMode { Standby = 0x00, Can = 0x01, Teach = 0x02, Ethernet = 0x03, Wifi = 0x04, Remote = 0x05, LeaderTeachInput = 0x06, OfflineTrajectory = 0x07 });
wire_enum!(ArmState {
    Normal = 0x00, EmergencyStop = 0x01, NoIkSolution = 0x02, Singularity = 0x03, TargetExceedsLimit = 0x04, JointCommError = 0x05,
    BrakeNotReleased = 0x06, Collision = 0x07, DragTeachOverspeed = 0x08, JointStatusError = 0x09, Other = 0x0A, TeachRecord = 0x0B,
    TeachExecute = 0x0C, TeachPause = 0x0D, MainNtcOverTemp = 0x0E, ResistorNtcOverTemp = 0x0F,
});
wire_enum!(MotionStatus { Reached = 0x00, NotReached = 0x01 });
wire_enum!(
    /// 0x150 B0.
    StopAction { None = 0x00, QuickStop = 0x01, Resume = 0x02 }
);
wire_enum!(
    /// 0x151 B3.
    MitFlag { PositionVelocity = 0x00, Mit = 0xAD }
);
wire_enum!(
    /// 0x159 B6.
    GripperEnable { Disable = 0x00, Enable = 0x01, DisableClearError = 0x02, EnableClearError = 0x03 }
);

/// Move mode (0x2A1 B2, 0x151 B1). MIT is 0x04 before firmware S-V1.8-8 and 0x06 from it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MoveMode {
    P,
    J,
    L,
    C,
    Mit,
    Cpv,
    Unknown(u8),
}

impl MoveMode {
    /// MIT is the firmware's MIT code; the other of 0x04/0x06 is `Unknown`, so bytes survive.
    pub fn from_u8(b: u8, fw: &FirmwareProfile) -> Self {
        match b {
            0 => MoveMode::P,
            1 => MoveMode::J,
            2 => MoveMode::L,
            3 => MoveMode::C,
            5 => MoveMode::Cpv,
            m if m == fw.mit_move_mode => MoveMode::Mit,
            o => MoveMode::Unknown(o),
        }
    }
    pub fn to_u8(self, fw: &FirmwareProfile) -> u8 {
        match self {
            MoveMode::P => 0,
            MoveMode::J => 1,
            MoveMode::L => 2,
            MoveMode::C => 3,
            MoveMode::Mit => fw.mit_move_mode,
            MoveMode::Cpv => 5,
            MoveMode::Unknown(b) => b,
        }
    }
}

/// MIT frame layout (0x15A-0x15F).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MitLayout {
    /// Torque 8 bit in [-8, 8] N m, CRC nibble in B7 (before S-V1.8-8).
    V2,
    /// Torque 12 bit in [-16, 16] N m, no CRC (from S-V1.8-8).
    V3,
}

/// What the firmware version decides. Read it (0x4AF) before sending MIT frames.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FirmwareProfile {
    pub mit: MitLayout,
    pub mit_move_mode: u8,
    /// Unit of 0x473 B5-6 max speed in rad/s: 0.01 from S-V1.5-8, 0.001 before.
    pub speed_unit: f64,
}

impl FirmwareProfile {
    /// From a software version such as "S-V1.8-2". `None` if it cannot be read.
    pub fn from_version(v: &str) -> Option<Self> {
        let (major, minor, patch) = parse_version(v)?;
        let at_least = |a: (u32, u32, u32)| (major, minor, patch) >= a;
        Some(Self {
            mit: if at_least((1, 8, 8)) { MitLayout::V3 } else { MitLayout::V2 },
            mit_move_mode: if at_least((1, 8, 8)) { 0x06 } else { 0x04 },
            speed_unit: if at_least((1, 5, 8)) { 0.01 } else { 0.001 },
        })
    }

    /// Before the version is known: the current firmware's units (S-V1.8-2).
    pub fn default_current() -> Self {
        Self { mit: MitLayout::V2, mit_move_mode: 0x04, speed_unit: 0.01 }
    }
}

/// "S-V1.8-2" -> (1, 8, 2).
pub fn parse_version(v: &str) -> Option<(u32, u32, u32)> {
    let rest = &v[v.find("S-V")? + 3..];
    let (mm, patch) = rest.split_once('-')?;
    let (major, minor) = mm.split_once('.')?;
    let digits = |s: &str| {
        s.chars().take_while(char::is_ascii_digit).collect::<String>().parse::<u32>().ok()
    };
    Some((digits(major)?, digits(minor)?, digits(patch)?))
}

/// Which two values a pose frame carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PosePart {
    /// X, Y in m (0x2A2 / 0x152).
    XY,
    /// Z in m, RX in rad (0x2A3 / 0x153).
    ZRx,
    /// RY, RZ in rad (0x2A4 / 0x154).
    RyRz,
}

impl PosePart {
    fn index(self) -> u16 {
        match self {
            PosePart::XY => 0,
            PosePart::ZRx => 1,
            PosePart::RyRz => 2,
        }
    }
    fn from_index(i: u16) -> Self {
        match i {
            0 => PosePart::XY,
            1 => PosePart::ZRx,
            _ => PosePart::RyRz,
        }
    }
    /// (a is a length, b is a length)
    fn lengths(self) -> (bool, bool) {
        match self {
            PosePart::XY => (true, true),
            PosePart::ZRx => (true, false),
            PosePart::RyRz => (false, false),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmStatus {
    pub ctrl_mode: CtrlMode,
    pub arm_state: ArmState,
    pub move_mode: MoveMode,
    pub teach_status: u8,
    pub motion_status: MotionStatus,
    pub trajectory: u8,
    /// B6 bits 0-5: joint 1-6 angle limit exceeded.
    pub angle_limit: [bool; 6],
    /// B7 bits 0-5: joint 1-6 communication error.
    pub comm_error: [bool; 6],
    /// B6 and B7 bits 6-7 (undocumented), kept so the frame re-encodes exactly.
    pub spare_bits: u8,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GripperFeedback {
    pub stroke_m: f64,
    pub torque_nm: f64,
    /// B6: 0 voltage low, 1 motor over-temp, 2 over-current, 3 driver over-temp, 4 sensor error,
    /// 5 driver error, 6 enabled, 7 homed.
    pub status: u8,
}

impl GripperFeedback {
    pub fn enabled(&self) -> bool {
        self.status & 0x40 != 0
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriverFast {
    pub motor: u8,
    pub speed_rad_s: f64,
    pub current_a: f64,
    pub position_rad: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriverSlow {
    pub motor: u8,
    pub voltage_v: f64,
    pub driver_temp_c: i16,
    pub motor_temp_c: i8,
    /// B5: 0 voltage low, 1 motor over-temp, 2 over-current, 3 driver over-temp, 4 collision
    /// protection, 5 driver error, 6 ENABLED, 7 stall protection.
    pub status: u8,
    pub bus_current_a: f64,
}

impl DriverSlow {
    pub fn enabled(&self) -> bool {
        self.status & 0x40 != 0
    }
}

/// 0x473 (reply) and 0x474 (set; `None` = 0x7FFF, unchanged).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotorLimits {
    pub motor: u8,
    pub max_angle_rad: Option<f64>,
    pub min_angle_rad: Option<f64>,
    pub max_speed_rad_s: Option<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeCtrl {
    pub ctrl_mode: CtrlMode,
    pub move_mode: MoveMode,
    pub speed_percent: u8,
    pub mit_flag: MitFlag,
    pub residence_time: u8,
    pub install_position: u8,
}

impl ModeCtrl {
    /// The joint streaming recipe: [01 01 spd 00 00 00 00 00].
    pub fn joint_streaming(speed_percent: u8) -> Self {
        Self {
            ctrl_mode: CtrlMode::Can,
            move_mode: MoveMode::J,
            speed_percent,
            mit_flag: MitFlag::PositionVelocity,
            residence_time: 0,
            install_position: 0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GripperCtrl {
    /// 0 = closed, up to 0.07 m.
    pub stroke_m: f64,
    /// 0 to 5 N m.
    pub torque_nm: f64,
    pub enable: GripperEnable,
    /// B7 = 0xAE: set the current position as zero.
    pub set_zero: bool,
}

/// MIT impedance command of one joint (SI; quantised per the firmware's layout).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MitCtrl {
    pub motor: u8,
    pub pos_rad: f64,
    pub vel_rad_s: f64,
    pub kp: f64,
    pub kd: f64,
    pub torque_nm: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointConfig {
    pub motor: u8,
    pub set_zero: bool,
    pub apply_acceleration: bool,
    pub max_acc_rad_s2: f64,
    pub clear_error: bool,
}

/// One frame, decoded. Feedback comes from the arm, commands go to it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Message {
    // --- feedback, arm -> host
    Status(ArmStatus),
    EndPose {
        part: PosePart,
        a: f64,
        b: f64,
    },
    /// Joints 2*pair+1 and 2*pair+2, rad.
    Joints {
        pair: u8,
        a: f64,
        b: f64,
    },
    Gripper(GripperFeedback),
    DriverFast(DriverFast),
    DriverSlow(DriverSlow),
    MotorLimitsReply(MotorLimits),
    MotorMaxAccReply {
        motor: u8,
        max_acc_rad_s2: f64,
    },
    /// B1: 01 zero-set succeeded, 00 not (kept raw).
    SetAck {
        acked_id_low: u8,
        zero_set: u8,
    },
    /// One 0x4AF reply frame; concatenate them (`FirmwareAssembler`).
    FirmwareChunk([u8; 8]),
    // --- commands, host -> arm
    MotionCtrl1 {
        stop: StopAction,
        track_ctrl: u8,
        drag_teach: u8,
    },
    Mode(ModeCtrl),
    PoseTarget {
        part: PosePart,
        a: f64,
        b: f64,
    },
    JointTarget {
        pair: u8,
        a: f64,
        b: f64,
    },
    GripperCtrl(GripperCtrl),
    Mit(MitCtrl),
    /// 0x470, stored in flash.
    LeaderFollower {
        role: u8,
        offsets: [u8; 3],
    },
    Enable {
        motor: u8,
        enable: bool,
    },
    Query {
        motor: u8,
        kind: u8,
    },
    /// 0x474, written to flash.
    SetLimits(MotorLimits),
    JointConfig(JointConfig),
    /// 0x477: B0 query (01 end-effector limits, 02 collision level, 04 gripper params), B1
    /// setting, B2 0x48x feedback request, B3 0xAE = end-load setting valid, B4 end load 0-3.
    ParamQuery {
        query: u8,
        setting: u8,
        feedback_0x48x: u8,
        load_setting_valid: bool,
        end_load: u8,
    },
    FirmwareRequest,
    /// An id the sheet does not describe (kept as is).
    Unknown(CanFrame),
}

/// Ids: feedback 0x2Ax and control 0x15x shift with the 0x470 offset (0x25x/0x26x do not).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Codec {
    pub offset: u16,
    pub firmware: FirmwareProfile,
}

impl Default for Codec {
    fn default() -> Self {
        Self { offset: 0, firmware: FirmwareProfile::default_current() }
    }
}

pub mod id {
    pub const STATUS: u16 = 0x2A1;
    pub const END_POSE: u16 = 0x2A2;
    pub const JOINTS: u16 = 0x2A5;
    pub const GRIPPER: u16 = 0x2A8;
    pub const DRIVER_FAST: u16 = 0x251;
    pub const DRIVER_SLOW: u16 = 0x261;
    pub const MOTION_CTRL_1: u16 = 0x150;
    pub const MODE_CTRL: u16 = 0x151;
    pub const POSE_TARGET: u16 = 0x152;
    pub const JOINT_TARGET: u16 = 0x155;
    pub const GRIPPER_CTRL: u16 = 0x159;
    pub const MIT: u16 = 0x15A;
    pub const LEADER_FOLLOWER: u16 = 0x470;
    pub const ENABLE: u16 = 0x471;
    pub const QUERY: u16 = 0x472;
    pub const LIMITS_REPLY: u16 = 0x473;
    pub const SET_LIMITS: u16 = 0x474;
    pub const JOINT_CONFIG: u16 = 0x475;
    pub const SET_ACK: u16 = 0x476;
    pub const PARAM_QUERY: u16 = 0x477;
    pub const MAX_ACC_REPLY: u16 = 0x47C;
    pub const FIRMWARE: u16 = 0x4AF;
    /// Firmware upgrade silent mode: never sent by this crate.
    pub const FIRMWARE_UPGRADE: u16 = 0x422;
}

fn be_i32(d: &[u8]) -> i32 {
    i32::from_be_bytes([d[0], d[1], d[2], d[3]])
}
fn be_i16(d: &[u8]) -> i16 {
    i16::from_be_bytes([d[0], d[1]])
}
fn be_u16(d: &[u8]) -> u16 {
    u16::from_be_bytes([d[0], d[1]])
}
fn bits6(b: u8) -> [bool; 6] {
    std::array::from_fn(|i| b & (1 << i) != 0)
}
fn from_bits6(b: [bool; 6]) -> u8 {
    b.iter().enumerate().fold(0, |acc, (i, &v)| acc | (u8::from(v) << i))
}

/// SI value -> raw integer of `scale` units, range-checked.
fn raw(what: &'static str, v: f64, scale: f64, min: i64, max: i64) -> Result<i64> {
    if !v.is_finite() {
        return Err(CodecError::NonFinite { what, value: v });
    }
    let r = (v * scale).round();
    if r < min as f64 || r > max as f64 {
        return Err(CodecError::Range {
            what,
            value: v,
            range: format!("{} to {}", min as f64 / scale, max as f64 / scale),
        });
    }
    Ok(r as i64)
}

fn raw_i32(what: &'static str, v: f64, scale: f64) -> Result<[u8; 4]> {
    Ok((raw(what, v, scale, i64::from(i32::MIN), i64::from(i32::MAX))? as i32).to_be_bytes())
}

/// MIT quantisation x_int = int((x - min) * (2^bits - 1) / (max - min)).
fn quantise(what: &'static str, x: f64, min: f64, max: f64, bits: u32) -> Result<u32> {
    if !x.is_finite() {
        return Err(CodecError::NonFinite { what, value: x });
    }
    if x < min || x > max {
        return Err(CodecError::Range { what, value: x, range: format!("{min} to {max}") });
    }
    // Truncation as the vendor's FloatToUint; the 1e-9 step keeps a value that is a step
    // boundary up to float rounding (e.g. a dequantised one) on that step.
    Ok(((x - min) * f64::from((1u32 << bits) - 1) / (max - min) + 1e-9) as u32)
}

fn dequantise(q: u32, min: f64, max: f64, bits: u32) -> f64 {
    f64::from(q) * (max - min) / f64::from((1u32 << bits) - 1) + min
}

const MIT_POS: (f64, f64) = (-12.5, 12.5);
const MIT_VEL: (f64, f64) = (-45.0, 45.0);
const MIT_KP: (f64, f64) = (0.0, 500.0);
const MIT_KD: (f64, f64) = (-5.0, 5.0);

impl Codec {
    fn shifted(&self, base: u16) -> u16 {
        base + self.offset
    }

    /// The frame of a message. Refuses values that do not fit the wire field, non-finite values
    /// and motor numbers outside 1-6 (7 = all where the sheet allows it).
    pub fn encode(&self, m: &Message) -> Result<CanFrame> {
        let mut d = [0u8; 8];
        let fw = &self.firmware;
        let motor_ok = |m: u8, all: bool| -> Result<()> {
            if (1..=6).contains(&m) || (all && m == 7) {
                Ok(())
            } else {
                Err(CodecError::Invalid(format!(
                    "motor {m}: expected 1-6{}",
                    if all { " or 7 (all)" } else { "" }
                )))
            }
        };
        let id = match *m {
            Message::Status(s) => {
                d[0] = s.ctrl_mode.to_u8();
                d[1] = s.arm_state.to_u8();
                d[2] = s.move_mode.to_u8(fw);
                d[3] = s.teach_status;
                d[4] = s.motion_status.to_u8();
                d[5] = s.trajectory;
                d[6] = from_bits6(s.angle_limit) | (s.spare_bits & 0xC0);
                d[7] = from_bits6(s.comm_error) | ((s.spare_bits & 0x30) << 2);
                self.shifted(id::STATUS)
            }
            Message::EndPose { part, a, b } | Message::PoseTarget { part, a, b } => {
                let (la, lb) = part.lengths();
                d[..4].copy_from_slice(&raw_i32(
                    "pose value a",
                    a,
                    if la { UM_PER_M } else { MDEG_PER_RAD },
                )?);
                d[4..].copy_from_slice(&raw_i32(
                    "pose value b",
                    b,
                    if lb { UM_PER_M } else { MDEG_PER_RAD },
                )?);
                let base = if matches!(m, Message::EndPose { .. }) {
                    id::END_POSE
                } else {
                    id::POSE_TARGET
                };
                self.shifted(base + part.index())
            }
            Message::Joints { pair, a, b } | Message::JointTarget { pair, a, b } => {
                if pair > 2 {
                    return Err(CodecError::Invalid(format!(
                        "joint pair {pair}: expected 0 (J1, J2), 1 (J3, J4) or 2 (J5, J6)"
                    )));
                }
                d[..4].copy_from_slice(&raw_i32("joint angle", a, MDEG_PER_RAD)?);
                d[4..].copy_from_slice(&raw_i32("joint angle", b, MDEG_PER_RAD)?);
                let base =
                    if matches!(m, Message::Joints { .. }) { id::JOINTS } else { id::JOINT_TARGET };
                self.shifted(base + u16::from(pair))
            }
            Message::Gripper(g) => {
                d[..4].copy_from_slice(&raw_i32("gripper stroke", g.stroke_m, UM_PER_M)?);
                d[4..6].copy_from_slice(
                    &(raw(
                        "gripper torque",
                        g.torque_nm,
                        1000.0,
                        i64::from(i16::MIN),
                        i64::from(i16::MAX),
                    )? as i16)
                        .to_be_bytes(),
                );
                d[6] = g.status;
                self.shifted(id::GRIPPER)
            }
            Message::DriverFast(f) => {
                motor_ok(f.motor, false)?;
                d[..2].copy_from_slice(
                    &(raw("joint speed", f.speed_rad_s, 1000.0, -32768, 32767)? as i16)
                        .to_be_bytes(),
                );
                d[2..4].copy_from_slice(
                    &(raw("motor current", f.current_a, 1000.0, -32768, 32767)? as i16)
                        .to_be_bytes(),
                );
                d[4..].copy_from_slice(&raw_i32("motor position", f.position_rad, 1000.0)?);
                id::DRIVER_FAST + u16::from(f.motor) - 1
            }
            Message::DriverSlow(s) => {
                motor_ok(s.motor, false)?;
                d[..2].copy_from_slice(
                    &(raw("driver voltage", s.voltage_v, 10.0, 0, 65535)? as u16).to_be_bytes(),
                );
                d[2..4].copy_from_slice(&s.driver_temp_c.to_be_bytes());
                d[4] = s.motor_temp_c as u8;
                d[5] = s.status;
                d[6..].copy_from_slice(
                    &(raw("bus current", s.bus_current_a, 1000.0, 0, 65535)? as u16).to_be_bytes(),
                );
                id::DRIVER_SLOW + u16::from(s.motor) - 1
            }
            Message::MotorLimitsReply(l) | Message::SetLimits(l) => {
                // A reply carries whatever motor byte the arm sent; a command must name a motor.
                if matches!(m, Message::SetLimits(_)) {
                    motor_ok(l.motor, false)?;
                }
                let angle = |what, v: Option<f64>| -> Result<[u8; 2]> {
                    Ok(match v {
                        None => 0x7FFFi16.to_be_bytes(),
                        Some(r) => (raw(what, r, 1800.0 / PI, -32768, 32766)? as i16).to_be_bytes(),
                    })
                };
                d[0] = l.motor;
                d[1..3].copy_from_slice(&angle("max angle", l.max_angle_rad)?);
                d[3..5].copy_from_slice(&angle("min angle", l.min_angle_rad)?);
                d[5..7].copy_from_slice(&match l.max_speed_rad_s {
                    None => 0x7FFFu16.to_be_bytes(),
                    Some(v) => {
                        (raw("max speed", v, 1.0 / fw.speed_unit, 0, 65535)? as u16).to_be_bytes()
                    }
                });
                if matches!(m, Message::MotorLimitsReply(_)) {
                    id::LIMITS_REPLY
                } else {
                    id::SET_LIMITS
                }
            }
            Message::MotorMaxAccReply { motor, max_acc_rad_s2 } => {
                d[0] = motor;
                d[1..3].copy_from_slice(
                    &(raw("max acceleration", max_acc_rad_s2, 100.0, 0, 65535)? as u16)
                        .to_be_bytes(),
                );
                id::MAX_ACC_REPLY
            }
            Message::SetAck { acked_id_low, zero_set } => {
                d[0] = acked_id_low;
                d[1] = zero_set;
                id::SET_ACK
            }
            Message::FirmwareChunk(c) => {
                d = c;
                id::FIRMWARE
            }
            Message::MotionCtrl1 { stop, track_ctrl, drag_teach } => {
                d[0] = stop.to_u8();
                d[1] = track_ctrl;
                d[2] = drag_teach;
                self.shifted(id::MOTION_CTRL_1)
            }
            Message::Mode(c) => {
                if c.speed_percent > 100 {
                    return Err(CodecError::Range {
                        what: "speed percent",
                        value: f64::from(c.speed_percent),
                        range: "0 to 100".into(),
                    });
                }
                d[0] = c.ctrl_mode.to_u8();
                d[1] = c.move_mode.to_u8(fw);
                d[2] = c.speed_percent;
                d[3] = c.mit_flag.to_u8();
                d[4] = c.residence_time;
                d[5] = c.install_position;
                self.shifted(id::MODE_CTRL)
            }
            Message::GripperCtrl(g) => {
                d[..4].copy_from_slice(
                    &(raw("gripper stroke", g.stroke_m, UM_PER_M, 0, 70_000)? as i32).to_be_bytes(),
                );
                d[4..6].copy_from_slice(
                    &(raw("gripper torque", g.torque_nm, 1000.0, 0, 5000)? as u16).to_be_bytes(),
                );
                d[6] = g.enable.to_u8();
                d[7] = if g.set_zero { 0xAE } else { 0x00 };
                self.shifted(id::GRIPPER_CTRL)
            }
            Message::Mit(c) => {
                motor_ok(c.motor, false)?;
                let p = quantise("MIT position", c.pos_rad, MIT_POS.0, MIT_POS.1, 16)?;
                let v = quantise("MIT velocity", c.vel_rad_s, MIT_VEL.0, MIT_VEL.1, 12)?;
                let kp = quantise("MIT kp", c.kp, MIT_KP.0, MIT_KP.1, 12)?;
                let kd = quantise("MIT kd", c.kd, MIT_KD.0, MIT_KD.1, 12)?;
                d[0] = (p >> 8) as u8;
                d[1] = p as u8;
                d[2] = (v >> 4) as u8;
                d[3] = (((v & 0xF) << 4) | (kp >> 8)) as u8;
                d[4] = kp as u8;
                d[5] = (kd >> 4) as u8;
                match fw.mit {
                    MitLayout::V2 => {
                        let t = quantise("MIT torque", c.torque_nm, -8.0, 8.0, 8)?;
                        d[6] = (((kd & 0xF) << 4) | (t >> 4)) as u8;
                        let crc = d[..7].iter().fold(0u8, |a, b| a ^ b) & 0x0F;
                        d[7] = (((t & 0xF) << 4) as u8) | crc;
                    }
                    MitLayout::V3 => {
                        let t = quantise("MIT torque", c.torque_nm, -16.0, 16.0, 12)?;
                        d[6] = (((kd & 0xF) << 4) | (t >> 8)) as u8;
                        d[7] = t as u8;
                    }
                }
                self.shifted(id::MIT + u16::from(c.motor) - 1)
            }
            Message::LeaderFollower { role, offsets } => {
                d[0] = role;
                d[1..4].copy_from_slice(&offsets);
                id::LEADER_FOLLOWER
            }
            Message::Enable { motor, enable } => {
                motor_ok(motor, true)?;
                d[0] = motor;
                d[1] = if enable { 0x02 } else { 0x01 };
                id::ENABLE
            }
            Message::Query { motor, kind } => {
                motor_ok(motor, true)?;
                if !(1..=2).contains(&kind) {
                    return Err(CodecError::Invalid(format!(
                        "query kind {kind}: expected 1 (angle/speed limits) or 2 (max acceleration)"
                    )));
                }
                d[0] = motor;
                d[1] = kind;
                id::QUERY
            }
            Message::JointConfig(c) => {
                motor_ok(c.motor, true)?;
                d[0] = c.motor;
                d[1] = if c.set_zero { 0xAE } else { 0 };
                d[2] = if c.apply_acceleration { 0xAE } else { 0 };
                d[3..5].copy_from_slice(
                    &(raw("max acceleration", c.max_acc_rad_s2, 100.0, 0, 65535)? as u16)
                        .to_be_bytes(),
                );
                d[5] = if c.clear_error { 0xAE } else { 0 };
                id::JOINT_CONFIG
            }
            Message::ParamQuery {
                query,
                setting,
                feedback_0x48x,
                load_setting_valid,
                end_load,
            } => {
                d[0] = query;
                d[1] = setting;
                d[2] = feedback_0x48x;
                d[3] = if load_setting_valid { 0xAE } else { 0 };
                d[4] = end_load;
                id::PARAM_QUERY
            }
            Message::FirmwareRequest => {
                d[0] = 0x01;
                id::FIRMWARE
            }
            Message::Unknown(f) => {
                if f.id == id::FIRMWARE_UPGRADE {
                    return Err(CodecError::Invalid(
                        "0x422 (firmware upgrade silent mode) is never sent".into(),
                    ));
                }
                return Ok(f);
            }
        };
        Ok(CanFrame::new(id, d))
    }

    /// The message of a frame. Ids the sheet does not describe become `Unknown`; a short frame of
    /// a known id is an error.
    pub fn decode(&self, f: &CanFrame) -> Result<Message> {
        let known = self.known(f.id);
        if known && f.len < 8 && !(f.id == id::FIRMWARE) {
            return Err(CodecError::Length { id: f.id, len: f.len });
        }
        let d = &f.data;
        let fw = &self.firmware;
        let rel = |base: u16| f.id.wrapping_sub(self.shifted(base));
        Ok(match f.id {
            i if i == self.shifted(id::STATUS) => Message::Status(ArmStatus {
                ctrl_mode: CtrlMode::from_u8(d[0]),
                arm_state: ArmState::from_u8(d[1]),
                move_mode: MoveMode::from_u8(d[2], fw),
                teach_status: d[3],
                motion_status: MotionStatus::from_u8(d[4]),
                trajectory: d[5],
                angle_limit: bits6(d[6]),
                comm_error: bits6(d[7]),
                spare_bits: (d[6] & 0xC0) | ((d[7] & 0xC0) >> 2),
            }),
            i if (self.shifted(id::END_POSE)..self.shifted(id::END_POSE) + 3).contains(&i) => {
                let part = PosePart::from_index(rel(id::END_POSE));
                let (la, lb) = part.lengths();
                Message::EndPose {
                    part,
                    a: f64::from(be_i32(&d[..4])) / if la { UM_PER_M } else { MDEG_PER_RAD },
                    b: f64::from(be_i32(&d[4..])) / if lb { UM_PER_M } else { MDEG_PER_RAD },
                }
            }
            i if (self.shifted(id::JOINTS)..self.shifted(id::JOINTS) + 3).contains(&i) => {
                Message::Joints {
                    pair: rel(id::JOINTS) as u8,
                    a: f64::from(be_i32(&d[..4])) / MDEG_PER_RAD,
                    b: f64::from(be_i32(&d[4..])) / MDEG_PER_RAD,
                }
            }
            i if i == self.shifted(id::GRIPPER) => Message::Gripper(GripperFeedback {
                stroke_m: f64::from(be_i32(&d[..4])) / UM_PER_M,
                torque_nm: f64::from(be_i16(&d[4..6])) / 1000.0,
                status: d[6],
            }),
            i if (id::DRIVER_FAST..id::DRIVER_FAST + 6).contains(&i) => {
                Message::DriverFast(DriverFast {
                    motor: (i - id::DRIVER_FAST) as u8 + 1,
                    speed_rad_s: f64::from(be_i16(&d[..2])) / 1000.0,
                    current_a: f64::from(be_i16(&d[2..4])) / 1000.0,
                    position_rad: f64::from(be_i32(&d[4..])) / 1000.0,
                })
            }
            i if (id::DRIVER_SLOW..id::DRIVER_SLOW + 6).contains(&i) => {
                Message::DriverSlow(DriverSlow {
                    motor: (i - id::DRIVER_SLOW) as u8 + 1,
                    voltage_v: f64::from(be_u16(&d[..2])) / 10.0,
                    driver_temp_c: be_i16(&d[2..4]),
                    motor_temp_c: d[4] as i8,
                    status: d[5],
                    bus_current_a: f64::from(be_u16(&d[6..])) / 1000.0,
                })
            }
            id::LIMITS_REPLY | id::SET_LIMITS => {
                let angle =
                    |b: &[u8]| (be_i16(b) != 0x7FFF).then(|| f64::from(be_i16(b)) * PI / 1800.0);
                let l = MotorLimits {
                    motor: d[0],
                    max_angle_rad: angle(&d[1..3]),
                    min_angle_rad: angle(&d[3..5]),
                    max_speed_rad_s: (be_u16(&d[5..7]) != 0x7FFF)
                        .then(|| f64::from(be_u16(&d[5..7])) * fw.speed_unit),
                };
                if f.id == id::LIMITS_REPLY {
                    Message::MotorLimitsReply(l)
                } else {
                    Message::SetLimits(l)
                }
            }
            id::MAX_ACC_REPLY => Message::MotorMaxAccReply {
                motor: d[0],
                max_acc_rad_s2: f64::from(be_u16(&d[1..3])) / 100.0,
            },
            id::SET_ACK => Message::SetAck { acked_id_low: d[0], zero_set: d[1] },
            id::FIRMWARE => {
                if f.len >= 1 && d[0] == 0x01 && d[1..].iter().all(|&b| b == 0) {
                    Message::FirmwareRequest
                } else {
                    Message::FirmwareChunk(*d)
                }
            }
            i if i == self.shifted(id::MOTION_CTRL_1) => Message::MotionCtrl1 {
                stop: StopAction::from_u8(d[0]),
                track_ctrl: d[1],
                drag_teach: d[2],
            },
            i if i == self.shifted(id::MODE_CTRL) => Message::Mode(ModeCtrl {
                ctrl_mode: CtrlMode::from_u8(d[0]),
                move_mode: MoveMode::from_u8(d[1], fw),
                speed_percent: d[2],
                mit_flag: MitFlag::from_u8(d[3]),
                residence_time: d[4],
                install_position: d[5],
            }),
            i if (self.shifted(id::POSE_TARGET)..self.shifted(id::POSE_TARGET) + 3)
                .contains(&i) =>
            {
                let part = PosePart::from_index(rel(id::POSE_TARGET));
                let (la, lb) = part.lengths();
                Message::PoseTarget {
                    part,
                    a: f64::from(be_i32(&d[..4])) / if la { UM_PER_M } else { MDEG_PER_RAD },
                    b: f64::from(be_i32(&d[4..])) / if lb { UM_PER_M } else { MDEG_PER_RAD },
                }
            }
            i if (self.shifted(id::JOINT_TARGET)..self.shifted(id::JOINT_TARGET) + 3)
                .contains(&i) =>
            {
                Message::JointTarget {
                    pair: rel(id::JOINT_TARGET) as u8,
                    a: f64::from(be_i32(&d[..4])) / MDEG_PER_RAD,
                    b: f64::from(be_i32(&d[4..])) / MDEG_PER_RAD,
                }
            }
            i if i == self.shifted(id::GRIPPER_CTRL) => Message::GripperCtrl(GripperCtrl {
                stroke_m: f64::from(be_i32(&d[..4])) / UM_PER_M,
                torque_nm: f64::from(be_u16(&d[4..6])) / 1000.0,
                enable: GripperEnable::from_u8(d[6]),
                set_zero: d[7] == 0xAE,
            }),
            i if (self.shifted(id::MIT)..self.shifted(id::MIT) + 6).contains(&i) => {
                let p = u32::from(be_u16(&d[..2]));
                let v = (u32::from(d[2]) << 4) | (u32::from(d[3]) >> 4);
                let kp = ((u32::from(d[3]) & 0xF) << 8) | u32::from(d[4]);
                let kd = (u32::from(d[5]) << 4) | (u32::from(d[6]) >> 4);
                let torque = match fw.mit {
                    MitLayout::V2 => dequantise(
                        ((u32::from(d[6]) & 0xF) << 4) | (u32::from(d[7]) >> 4),
                        -8.0,
                        8.0,
                        8,
                    ),
                    MitLayout::V3 => dequantise(
                        ((u32::from(d[6]) & 0xF) << 8) | u32::from(d[7]),
                        -16.0,
                        16.0,
                        12,
                    ),
                };
                Message::Mit(MitCtrl {
                    motor: rel(id::MIT) as u8 + 1,
                    pos_rad: dequantise(p, MIT_POS.0, MIT_POS.1, 16),
                    vel_rad_s: dequantise(v, MIT_VEL.0, MIT_VEL.1, 12),
                    kp: dequantise(kp, MIT_KP.0, MIT_KP.1, 12),
                    kd: dequantise(kd, MIT_KD.0, MIT_KD.1, 12),
                    torque_nm: torque,
                })
            }
            id::LEADER_FOLLOWER => {
                Message::LeaderFollower { role: d[0], offsets: [d[1], d[2], d[3]] }
            }
            id::ENABLE => Message::Enable { motor: d[0], enable: d[1] == 0x02 },
            id::QUERY => Message::Query { motor: d[0], kind: d[1] },
            id::JOINT_CONFIG => Message::JointConfig(JointConfig {
                motor: d[0],
                set_zero: d[1] == 0xAE,
                apply_acceleration: d[2] == 0xAE,
                max_acc_rad_s2: f64::from(be_u16(&d[3..5])) / 100.0,
                clear_error: d[5] == 0xAE,
            }),
            id::PARAM_QUERY => Message::ParamQuery {
                query: d[0],
                setting: d[1],
                feedback_0x48x: d[2],
                load_setting_valid: d[3] == 0xAE,
                end_load: d[4],
            },
            _ => Message::Unknown(*f),
        })
    }

    fn known(&self, i: u16) -> bool {
        let s = |b: u16, n: u16| (self.shifted(b)..self.shifted(b) + n).contains(&i);
        let fixed = |b: u16, n: u16| (b..b + n).contains(&i);
        s(id::STATUS, 8)
            || fixed(id::DRIVER_FAST, 6)
            || fixed(id::DRIVER_SLOW, 6)
            || s(id::MOTION_CTRL_1, 16)
            || (0x470..=0x47C).contains(&i)
            || i == id::FIRMWARE
    }
}

/// Collects 0x4AF reply frames and finds the software version ("S-V" + 5 characters), as the
/// vendor SDK does.
#[derive(Default, Debug)]
pub struct FirmwareAssembler {
    bytes: Vec<u8>,
}

impl FirmwareAssembler {
    pub fn push(&mut self, chunk: [u8; 8]) {
        if self.bytes.len() < 4096 {
            self.bytes.extend_from_slice(&chunk);
        }
    }
    pub fn software_version(&self) -> Option<String> {
        let pos = self.bytes.windows(3).position(|w| w == b"S-V")?;
        let v = self.bytes.get(pos..pos + 8)?;
        Some(String::from_utf8_lossy(v).into_owned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(c: &Codec, m: Message) -> CanFrame {
        let f = c.encode(&m).unwrap_or_else(|e| panic!("{m:?}: {e}"));
        assert_eq!(c.decode(&f).unwrap(), m, "{f}");
        f
    }

    /// Values that are exact multiples of the wire units, so they survive the round trip.
    fn deg(raw: i32) -> f64 {
        f64::from(raw) / MDEG_PER_RAD
    }

    #[test]
    fn every_frame_round_trips() {
        let c = Codec::default();
        let status = ArmStatus {
            ctrl_mode: CtrlMode::Can,
            arm_state: ArmState::Collision,
            move_mode: MoveMode::J,
            teach_status: 3,
            motion_status: MotionStatus::NotReached,
            trajectory: 9,
            angle_limit: [true, false, true, false, false, true],
            comm_error: [false, true, false, false, true, false],
            spare_bits: 0,
        };
        let msgs = [
            Message::Status(status),
            Message::EndPose { part: PosePart::XY, a: 0.25, b: -0.125 },
            Message::EndPose { part: PosePart::ZRx, a: 0.5, b: deg(-90_000) },
            Message::EndPose { part: PosePart::RyRz, a: deg(1), b: deg(i32::MAX) },
            Message::Joints { pair: 0, a: deg(-12_345), b: deg(i32::MIN) },
            Message::Joints { pair: 2, a: deg(0), b: deg(179_999) },
            Message::Gripper(GripperFeedback { stroke_m: 0.035, torque_nm: -1.5, status: 0xC0 }),
            Message::DriverFast(DriverFast {
                motor: 4,
                speed_rad_s: -2.5,
                current_a: 1.25,
                position_rad: -3.0,
            }),
            Message::DriverSlow(DriverSlow {
                motor: 6,
                voltage_v: 24.5,
                driver_temp_c: -5,
                motor_temp_c: 41,
                status: 0x40,
                bus_current_a: 2.0,
            }),
            Message::MotorLimitsReply(MotorLimits {
                motor: 1,
                max_angle_rad: Some(1500.0 * PI / 1800.0),
                min_angle_rad: Some(-1500.0 * PI / 1800.0),
                max_speed_rad_s: Some(3.0),
            }),
            Message::SetLimits(MotorLimits {
                motor: 2,
                max_angle_rad: None,
                min_angle_rad: Some(0.0),
                max_speed_rad_s: None,
            }),
            Message::MotorMaxAccReply { motor: 3, max_acc_rad_s2: 5.0 },
            Message::SetAck { acked_id_low: 0x71, zero_set: 1 },
            Message::FirmwareChunk(*b"S-V1.8-2"),
            Message::MotionCtrl1 { stop: StopAction::QuickStop, track_ctrl: 0, drag_teach: 0 },
            Message::Mode(ModeCtrl::joint_streaming(30)),
            Message::PoseTarget { part: PosePart::ZRx, a: 0.3, b: deg(45_000) },
            Message::JointTarget { pair: 1, a: deg(-1), b: deg(1) },
            Message::GripperCtrl(GripperCtrl {
                stroke_m: 0.07,
                torque_nm: 1.0,
                enable: GripperEnable::Enable,
                set_zero: false,
            }),
            Message::LeaderFollower { role: 0xFC, offsets: [0, 0, 0] },
            Message::Enable { motor: 7, enable: true },
            Message::Query { motor: 5, kind: 2 },
            Message::JointConfig(JointConfig {
                motor: 7,
                set_zero: false,
                apply_acceleration: true,
                max_acc_rad_s2: 10.0,
                clear_error: true,
            }),
            Message::ParamQuery {
                query: 0x04,
                setting: 2,
                feedback_0x48x: 2,
                load_setting_valid: true,
                end_load: 2,
            },
            Message::FirmwareRequest,
            Message::Unknown(CanFrame::new(0x123, [1, 2, 3, 4, 5, 6, 7, 8])),
        ];
        for m in msgs {
            round_trip(&c, m);
        }
    }

    #[test]
    fn frames_of_the_reference_sheet() {
        let c = Codec::default();
        let hex = |m: Message| c.encode(&m).unwrap().to_string();
        assert_eq!(hex(Message::Mode(ModeCtrl::joint_streaming(50))), "151#0101320000000000");
        assert_eq!(hex(Message::Enable { motor: 7, enable: true }), "471#0702000000000000");
        assert_eq!(hex(Message::FirmwareRequest), "4AF#0100000000000000");
        assert_eq!(
            hex(Message::MotionCtrl1 { stop: StopAction::QuickStop, track_ctrl: 0, drag_teach: 0 }),
            "150#0100000000000000"
        );
        // Start-up gripper enable: stroke 0, torque 1000 (1 N m), B6 = 01.
        assert_eq!(
            hex(Message::GripperCtrl(GripperCtrl {
                stroke_m: 0.0,
                torque_nm: 1.0,
                enable: GripperEnable::Enable,
                set_zero: false
            })),
            "159#0000000003E80100"
        );
        // 12.345 deg = 12345 = 0x3039 millidegrees, big-endian.
        assert_eq!(
            hex(Message::JointTarget { pair: 0, a: deg(12_345), b: deg(-1) }),
            "155#00003039FFFFFFFF"
        );
    }

    #[test]
    fn unknown_enum_values_decode_and_re_encode_exactly() {
        let c = Codec::default();
        let f = CanFrame::new(0x2A1, [0xEE, 0xEE, 0xEE, 0xEE, 0xEE, 0xEE, 0xFF, 0xFF]);
        let Message::Status(s) = c.decode(&f).unwrap() else { panic!() };
        assert_eq!(
            (s.ctrl_mode, s.arm_state, s.move_mode, s.motion_status),
            (
                CtrlMode::Unknown(0xEE),
                ArmState::Unknown(0xEE),
                MoveMode::Unknown(0xEE),
                MotionStatus::Unknown(0xEE)
            )
        );
        assert_eq!(s.angle_limit, [true; 6]);
        assert_eq!(c.encode(&Message::Status(s)).unwrap(), f);
    }

    #[test]
    fn bad_frames_and_values_are_errors_not_panics() {
        let c = Codec::default();
        let mut short = CanFrame::new(0x2A5, [0; 8]);
        short.len = 3;
        assert_eq!(c.decode(&short).unwrap_err(), CodecError::Length { id: 0x2A5, len: 3 });
        assert!(matches!(c.decode(&CanFrame::new(0x7FF, [9; 8])).unwrap(), Message::Unknown(_)));
        let e = c
            .encode(&Message::GripperCtrl(GripperCtrl {
                stroke_m: 0.08,
                torque_nm: 1.0,
                enable: GripperEnable::Enable,
                set_zero: false,
            }))
            .unwrap_err();
        assert!(
            e.to_string().contains("gripper stroke = 0.08") && e.to_string().contains("0 to 0.07"),
            "{e}"
        );
        assert!(matches!(
            c.encode(&Message::JointTarget { pair: 0, a: f64::NAN, b: 0.0 }),
            Err(CodecError::NonFinite { .. })
        ));
        assert!(c.encode(&Message::JointTarget { pair: 0, a: 1e9, b: 0.0 }).is_err());
        assert!(
            c.encode(&Message::JointTarget { pair: 3, a: 0.0, b: 0.0 })
                .unwrap_err()
                .to_string()
                .contains("joint pair 3")
        );
        assert!(
            c.encode(&Message::Enable { motor: 9, enable: true })
                .unwrap_err()
                .to_string()
                .contains("motor 9")
        );
        assert!(c.encode(&Message::Query { motor: 1, kind: 3 }).is_err());
        let e = c.encode(&Message::Unknown(CanFrame::new(0x422, [0; 8]))).unwrap_err();
        assert!(e.to_string().contains("never sent"), "{e}");
    }

    #[test]
    fn firmware_decides_layouts_and_units() {
        let old = FirmwareProfile::from_version("S-V1.5-7").unwrap();
        let new = FirmwareProfile::from_version("S-V1.8-8").unwrap();
        assert_eq!((old.mit, old.speed_unit, old.mit_move_mode), (MitLayout::V2, 0.001, 0x04));
        assert_eq!((new.mit, new.speed_unit, new.mit_move_mode), (MitLayout::V3, 0.01, 0x06));
        assert_eq!(FirmwareProfile::from_version("S-V1.8-2").unwrap().mit, MitLayout::V2);
        assert!(FirmwareProfile::from_version("garbage").is_none());
        // The same 0x473 bytes read as different speeds.
        let f = CanFrame::new(0x473, [1, 0x05, 0xDC, 0xFA, 0x24, 0x01, 0x2C, 0]);
        let speed = |fw| match (Codec { offset: 0, firmware: fw }).decode(&f).unwrap() {
            Message::MotorLimitsReply(l) => l.max_speed_rad_s.unwrap(),
            _ => panic!(),
        };
        assert!((speed(new) - 3.0).abs() < 1e-12 && (speed(old) - 0.3).abs() < 1e-12);
        let mut a = FirmwareAssembler::default();
        a.push(*b"HW-01234");
        a.push(*b"xxS-V1.8");
        a.push(*b"-2\0\0\0\0\0\0");
        assert_eq!(a.software_version().as_deref(), Some("S-V1.8-2"));
    }

    #[test]
    fn mit_frames_follow_the_firmware_layout() {
        let cmd =
            MitCtrl { motor: 2, pos_rad: 1.0, vel_rad_s: -3.0, kp: 10.0, kd: 0.8, torque_nm: 2.0 };
        for fw in ["S-V1.8-2", "S-V1.8-8"] {
            let c = Codec { offset: 0, firmware: FirmwareProfile::from_version(fw).unwrap() };
            let f = c.encode(&Message::Mit(cmd)).unwrap();
            assert_eq!(f.id, 0x15B);
            if c.firmware.mit == MitLayout::V2 {
                assert_eq!(
                    f.data[7] & 0x0F,
                    f.data[..7].iter().fold(0, |a, b| a ^ b) & 0x0F,
                    "CRC nibble"
                );
            }
            let Message::Mit(back) = c.decode(&f).unwrap() else { panic!() };
            // Within one quantisation step of each field.
            assert!(
                (back.pos_rad - 1.0).abs() <= 25.0 / 65535.0
                    && (back.vel_rad_s + 3.0).abs() <= 90.0 / 4095.0
            );
            assert!(
                (back.kp - 10.0).abs() <= 500.0 / 4095.0
                    && (back.kd - 0.8).abs() <= 10.0 / 4095.0
                    && (back.torque_nm - 2.0).abs() <= 32.0 / 255.0
            );
        }
        let c = Codec::default();
        assert!(
            c.encode(&Message::Mit(MitCtrl { torque_nm: 9.0, ..cmd }))
                .unwrap_err()
                .to_string()
                .contains("MIT torque")
        );
    }

    #[test]
    fn id_offset_shifts_feedback_and_control() {
        let c = Codec { offset: 0x10, ..Codec::default() };
        assert_eq!(c.encode(&Message::Joints { pair: 0, a: 0.0, b: 0.0 }).unwrap().id, 0x2B5);
        assert_eq!(c.encode(&Message::JointTarget { pair: 2, a: 0.0, b: 0.0 }).unwrap().id, 0x167);
        assert!(matches!(c.decode(&CanFrame::new(0x2B1, [0; 8])).unwrap(), Message::Status(_)));
        assert!(matches!(c.decode(&CanFrame::new(0x2A1, [0; 8])).unwrap(), Message::Unknown(_)));
        assert!(matches!(
            c.decode(&CanFrame::new(0x251, [0; 8])).unwrap(),
            Message::DriverFast(DriverFast { motor: 1, .. })
        ));
    }
}
