//! Every PiPER frame of the reference sheet (`piper-can.md`), both directions, typed: SI units at
//! the API (rad, m, N m, A, V, s), raw units on the wire (0.001 deg, 0.001 mm, 0.001 N m, ...),
//! big-endian two's complement. Unknown enum values decode to `Unknown(u8)`; a frame that is too
//! short is an error, never a panic. Firmware-dependent layouts come from a `FirmwareProfile`.
//!
//! Here: the types and wire helpers both directions share; `feedback` holds the frames the arm
//! sends, `command` those the host sends, `firmware` what the firmware version decides.

use crate::frame::CanFrame;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("frame {id:03X}: {len} data bytes, expected 8 (a classic CAN frame holds at most 8)")]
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

// Defined before the submodules so they can use it.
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

mod command;
mod feedback;
mod firmware;
#[cfg(test)]
mod tests;

pub use command::{
    GripperCtrl, GripperEnable, JointConfig, MitCtrl, MitFlag, ModeCtrl, StopAction,
};
pub use feedback::{ArmState, ArmStatus, DriverFast, DriverSlow, GripperFeedback, MotionStatus};
pub use firmware::{FirmwareAssembler, FirmwareProfile, MitLayout, parse_version};

wire_enum!(CtrlMode { Standby = 0x00, Can = 0x01, Teach = 0x02, Ethernet = 0x03, Wifi = 0x04, Remote = 0x05, LeaderTeachInput = 0x06, OfflineTrajectory = 0x07 });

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

/// 0x473 (reply) and 0x474 (set; `None` = 0x7FFF, unchanged).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotorLimits {
    pub motor: u8,
    pub max_angle_rad: Option<f64>,
    pub min_angle_rad: Option<f64>,
    pub max_speed_rad_s: Option<f64>,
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

/// Motor numbers are 1-6; `all` allows 7 (all motors) where the sheet does.
fn motor_ok(m: u8, all: bool) -> Result<()> {
    if (1..=6).contains(&m) || (all && m == 7) {
        Ok(())
    } else {
        Err(CodecError::Invalid(format!(
            "motor {m}: expected 1-6{}",
            if all { " or 7 (all)" } else { "" }
        )))
    }
}

// Layouts both directions share: the end pose and its target, the joints and their target, the
// limits reply and the limits setting.

fn encode_pose(part: PosePart, a: f64, b: f64, d: &mut [u8; 8]) -> Result<()> {
    let (la, lb) = part.lengths();
    d[..4].copy_from_slice(&raw_i32("pose value a", a, if la { UM_PER_M } else { MDEG_PER_RAD })?);
    d[4..].copy_from_slice(&raw_i32("pose value b", b, if lb { UM_PER_M } else { MDEG_PER_RAD })?);
    Ok(())
}

fn decode_pose(part: PosePart, d: &[u8; 8]) -> (f64, f64) {
    let (la, lb) = part.lengths();
    (
        f64::from(be_i32(&d[..4])) / if la { UM_PER_M } else { MDEG_PER_RAD },
        f64::from(be_i32(&d[4..])) / if lb { UM_PER_M } else { MDEG_PER_RAD },
    )
}

fn encode_joint_pair(pair: u8, a: f64, b: f64, d: &mut [u8; 8]) -> Result<()> {
    if pair > 2 {
        return Err(CodecError::Invalid(format!(
            "joint pair {pair}: expected 0 (J1, J2), 1 (J3, J4) or 2 (J5, J6)"
        )));
    }
    d[..4].copy_from_slice(&raw_i32("joint angle", a, MDEG_PER_RAD)?);
    d[4..].copy_from_slice(&raw_i32("joint angle", b, MDEG_PER_RAD)?);
    Ok(())
}

fn decode_joint_pair(d: &[u8; 8]) -> (f64, f64) {
    (f64::from(be_i32(&d[..4])) / MDEG_PER_RAD, f64::from(be_i32(&d[4..])) / MDEG_PER_RAD)
}

fn encode_limits(l: &MotorLimits, fw: &FirmwareProfile, d: &mut [u8; 8]) -> Result<()> {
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
        Some(v) => (raw("max speed", v, 1.0 / fw.speed_unit, 0, 65535)? as u16).to_be_bytes(),
    });
    Ok(())
}

fn decode_limits(d: &[u8; 8], fw: &FirmwareProfile) -> MotorLimits {
    let angle = |b: &[u8]| (be_i16(b) != 0x7FFF).then(|| f64::from(be_i16(b)) * PI / 1800.0);
    MotorLimits {
        motor: d[0],
        max_angle_rad: angle(&d[1..3]),
        min_angle_rad: angle(&d[3..5]),
        max_speed_rad_s: (be_u16(&d[5..7]) != 0x7FFF)
            .then(|| f64::from(be_u16(&d[5..7])) * fw.speed_unit),
    }
}

/// Which codec `bas piper decode` and `encode` use (their flags).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct CodecOptions {
    /// Firmware software version (decides MIT layout and speed units), e.g. S-V1.8-2.
    #[cfg_attr(feature = "cli", arg(long, default_value = "S-V1.8-2"))]
    pub firmware: String,
    /// Id offset set with 0x470: 0, 16 (0x10) or 32 (0x20).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0))]
    pub offset: u16,
}

impl CodecOptions {
    pub fn codec(&self) -> Result<Codec> {
        Codec::for_firmware(&self.firmware, self.offset)
    }
}

impl Codec {
    /// The codec of a firmware version (e.g. S-V1.8-2) and a 0x470 id offset (0, 0x10 or 0x20).
    pub fn for_firmware(version: &str, offset: u16) -> Result<Self> {
        let firmware = FirmwareProfile::from_version(version).ok_or_else(|| {
            CodecError::Invalid(format!("firmware `{version}`: expected a version like S-V1.8-2"))
        })?;
        if !matches!(offset, 0 | 0x10 | 0x20) {
            return Err(CodecError::Invalid(format!("offset {offset}: expected 0, 16 or 32")));
        }
        Ok(Codec { offset, firmware })
    }

    fn shifted(&self, base: u16) -> u16 {
        base + self.offset
    }

    /// The frame of a message. Refuses values that do not fit the wire field, non-finite values
    /// and motor numbers outside 1-6 (7 = all where the sheet allows it).
    pub fn encode(&self, m: &Message) -> Result<CanFrame> {
        if let Message::Unknown(f) = *m {
            if f.id == id::FIRMWARE_UPGRADE {
                return Err(CodecError::Invalid(
                    "0x422 (firmware upgrade silent mode) is never sent".into(),
                ));
            }
            return Ok(f);
        }
        let mut d = [0u8; 8];
        let id = match self.encode_feedback(m, &mut d)? {
            Some(id) => id,
            None => self.encode_command(m, &mut d)?,
        };
        Ok(CanFrame::new(id, d))
    }

    /// The message of a frame. Ids the sheet does not describe become `Unknown`; a short frame of
    /// a known id is an error.
    pub fn decode(&self, f: &CanFrame) -> Result<Message> {
        let known = self.known(f.id);
        if f.len > 8 || (known && f.len < 8 && f.id != id::FIRMWARE) {
            return Err(CodecError::Length { id: f.id, len: f.len });
        }
        // Only the frame's own bytes count: what a short frame's buffer holds past its length is
        // not on the wire (found by fuzzing: a 0-byte 0x4AF read the stale bytes as a chunk).
        let mut frame = *f;
        frame.data[usize::from(f.len)..].fill(0);
        let f = &frame;
        // Feedback ids first: with an offset a shifted id can meet a fixed one, and this order
        // decides which reading wins.
        Ok(self
            .decode_feedback(f)
            .or_else(|| self.decode_command(f))
            .unwrap_or(Message::Unknown(*f)))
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
