//! The frames the arm sends: status, end pose, joints, gripper, the per-motor driver frames and
//! the replies to queries.

use super::{
    Codec, CtrlMode, Message, MoveMode, PosePart, Result, UM_PER_M, be_i16, be_i32, be_u16,
    decode_joint_pair, decode_limits, decode_pose, encode_joint_pair, encode_limits, encode_pose,
    id, motor_ok, raw, raw_i32,
};
use crate::frame::CanFrame;
use serde::{Deserialize, Serialize};

wire_enum!(ArmState {
    Normal = 0x00, EmergencyStop = 0x01, NoIkSolution = 0x02, Singularity = 0x03, TargetExceedsLimit = 0x04, JointCommError = 0x05,
    BrakeNotReleased = 0x06, Collision = 0x07, DragTeachOverspeed = 0x08, JointStatusError = 0x09, Other = 0x0A, TeachRecord = 0x0B,
    TeachExecute = 0x0C, TeachPause = 0x0D, MainNtcOverTemp = 0x0E, ResistorNtcOverTemp = 0x0F,
});
wire_enum!(MotionStatus { Reached = 0x00, NotReached = 0x01 });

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

fn bits6(b: u8) -> [bool; 6] {
    std::array::from_fn(|i| b & (1 << i) != 0)
}
fn from_bits6(b: [bool; 6]) -> u8 {
    b.iter().enumerate().fold(0, |acc, (i, &v)| acc | (u8::from(v) << i))
}

impl Codec {
    /// Fills `d` and gives the id of a feedback message; `None` for a command.
    pub(super) fn encode_feedback(&self, m: &Message, d: &mut [u8; 8]) -> Result<Option<u16>> {
        let fw = &self.firmware;
        Ok(Some(match *m {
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
            Message::EndPose { part, a, b } => {
                encode_pose(part, a, b, d)?;
                self.shifted(id::END_POSE + part.index())
            }
            Message::Joints { pair, a, b } => {
                encode_joint_pair(pair, a, b, d)?;
                self.shifted(id::JOINTS + u16::from(pair))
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
            // A reply carries whatever motor byte the arm sent.
            Message::MotorLimitsReply(l) => {
                encode_limits(&l, fw, d)?;
                id::LIMITS_REPLY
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
                *d = c;
                id::FIRMWARE
            }
            Message::MotionCtrl1 { .. }
            | Message::Mode(_)
            | Message::PoseTarget { .. }
            | Message::JointTarget { .. }
            | Message::GripperCtrl(_)
            | Message::Mit(_)
            | Message::LeaderFollower { .. }
            | Message::Enable { .. }
            | Message::Query { .. }
            | Message::SetLimits(_)
            | Message::JointConfig(_)
            | Message::ParamQuery { .. }
            | Message::FirmwareRequest
            | Message::Unknown(_) => return Ok(None),
        }))
    }

    /// The feedback message of a frame (and the 0x4AF request, which shares the reply's id);
    /// `None` for any other id.
    pub(super) fn decode_feedback(&self, f: &CanFrame) -> Option<Message> {
        let d = &f.data;
        let fw = &self.firmware;
        let rel = |base: u16| f.id.wrapping_sub(self.shifted(base));
        Some(match f.id {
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
                let (a, b) = decode_pose(part, d);
                Message::EndPose { part, a, b }
            }
            i if (self.shifted(id::JOINTS)..self.shifted(id::JOINTS) + 3).contains(&i) => {
                let (a, b) = decode_joint_pair(d);
                Message::Joints { pair: rel(id::JOINTS) as u8, a, b }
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
            id::LIMITS_REPLY => Message::MotorLimitsReply(decode_limits(d, fw)),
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
            _ => return None,
        })
    }
}
