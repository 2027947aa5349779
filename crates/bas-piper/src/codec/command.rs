//! The frames the host sends: motion control, mode, pose/joint/gripper/MIT targets, enable,
//! queries and settings (some written to flash, see `driver::writes_flash`).

use super::{
    Codec, CodecError, CtrlMode, Message, MitLayout, MoveMode, PosePart, Result, UM_PER_M, be_i32,
    be_u16, decode_joint_pair, decode_limits, decode_pose, encode_joint_pair, encode_limits,
    encode_pose, id, motor_ok, raw,
};
use crate::frame::CanFrame;
use serde::{Deserialize, Serialize};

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
    /// Fills `d` and gives the id of a command. `encode` handles feedback and `Unknown` first.
    pub(super) fn encode_command(&self, m: &Message, d: &mut [u8; 8]) -> Result<u16> {
        let fw = &self.firmware;
        Ok(match *m {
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
            Message::PoseTarget { part, a, b } => {
                encode_pose(part, a, b, d)?;
                self.shifted(id::POSE_TARGET + part.index())
            }
            Message::JointTarget { pair, a, b } => {
                encode_joint_pair(pair, a, b, d)?;
                self.shifted(id::JOINT_TARGET + u16::from(pair))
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
            // A command must name a motor (a reply carries whatever byte the arm sent).
            Message::SetLimits(l) => {
                motor_ok(l.motor, false)?;
                encode_limits(&l, fw, d)?;
                id::SET_LIMITS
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
            Message::Status(_)
            | Message::EndPose { .. }
            | Message::Joints { .. }
            | Message::Gripper(_)
            | Message::DriverFast(_)
            | Message::DriverSlow(_)
            | Message::MotorLimitsReply(_)
            | Message::MotorMaxAccReply { .. }
            | Message::SetAck { .. }
            | Message::FirmwareChunk(_)
            | Message::Unknown(_) => unreachable!("encode handles feedback and unknown frames"),
        })
    }

    /// The command of a frame; `None` for any other id. 0x474 first: it came right after the
    /// 0x473 reply in the one match this was split from, before any shifted command id.
    pub(super) fn decode_command(&self, f: &CanFrame) -> Option<Message> {
        let d = &f.data;
        let fw = &self.firmware;
        let rel = |base: u16| f.id.wrapping_sub(self.shifted(base));
        Some(match f.id {
            id::SET_LIMITS => Message::SetLimits(decode_limits(d, fw)),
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
                let (a, b) = decode_pose(part, d);
                Message::PoseTarget { part, a, b }
            }
            i if (self.shifted(id::JOINT_TARGET)..self.shifted(id::JOINT_TARGET) + 3)
                .contains(&i) =>
            {
                let (a, b) = decode_joint_pair(d);
                Message::JointTarget { pair: rel(id::JOINT_TARGET) as u8, a, b }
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
            _ => return None,
        })
    }
}
