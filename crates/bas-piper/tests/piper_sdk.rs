//! Byte-for-byte cross-check against the vendor's `piper-sdk` (PyPI 0.6.2): its own encoder and
//! parser produce the vectors (`piper_sdk_vectors.py`, run here; `scripts/test.sh` installs the
//! package), this codec must produce and read the same bytes for every frame both implement.

use bas_piper::CanFrame;
use bas_piper::codec::*;
use serde_json::Value;
use std::f64::consts::PI;

fn vectors() -> Value {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/piper_sdk_vectors.py");
    let out = std::process::Command::new("python3").arg(script).output().expect("python3");
    assert!(
        out.status.success(),
        "{script} failed (pip install piper-sdk==0.6.2):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn hex(s: &str) -> [u8; 8] {
    let mut d = [0u8; 8];
    for i in 0..8 {
        d[i] = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap();
    }
    d
}

fn f(c: &Value, k: &str) -> i64 {
    c["fields"][k].as_i64().unwrap_or_else(|| panic!("{}: no field {k}", c["frame"]))
}

/// The typed message for an SDK encode case (raw wire values -> SI), or None when the frame is not
/// one of the reference sheet's.
fn message(c: &Value) -> Option<Message> {
    let g = |k: &str| f(c, k);
    let deg = |v: i64| v as f64 / MDEG_PER_RAD;
    let um = |v: i64| v as f64 / UM_PER_M;
    let name = c["frame"].as_str().unwrap();
    let pair = |n: &str| match n.rsplit('_').next().unwrap() {
        "12" => 0u8,
        "34" => 1,
        _ => 2,
    };
    Some(match name {
        "motion_ctrl_1" => Message::MotionCtrl1 {
            stop: StopAction::from_u8(g("emergency_stop") as u8),
            track_ctrl: g("track_ctrl") as u8,
            drag_teach: g("grag_teach_ctrl") as u8,
        },
        "motion_ctrl_2" => Message::Mode(ModeCtrl {
            ctrl_mode: CtrlMode::from_u8(g("ctrl_mode") as u8),
            move_mode: MoveMode::from_u8(g("move_mode") as u8, &FirmwareProfile::default_current()),
            speed_percent: g("move_spd_rate_ctrl") as u8,
            mit_flag: MitFlag::from_u8(g("is_mit_mode") as u8),
            residence_time: g("residence_time") as u8,
            install_position: g("installation_pos") as u8,
        }),
        n if n.starts_with("end_pose_ctrl_") => {
            let part = [PosePart::XY, PosePart::ZRx, PosePart::RyRz][pair(n) as usize];
            let (a, b) = match part {
                PosePart::XY => (um(g("a")), um(g("b"))),
                PosePart::ZRx => (um(g("a")), deg(g("b"))),
                PosePart::RyRz => (deg(g("a")), deg(g("b"))),
            };
            Message::PoseTarget { part, a, b }
        }
        n if n.starts_with("joint_ctrl_") => {
            Message::JointTarget { pair: pair(n), a: deg(g("a")), b: deg(g("b")) }
        }
        "gripper_ctrl" => Message::GripperCtrl(GripperCtrl {
            stroke_m: um(g("grippers_angle")),
            torque_nm: g("grippers_effort") as f64 / 1000.0,
            enable: GripperEnable::from_u8(g("status_code") as u8),
            set_zero: g("set_zero") == 0xAE,
        }),
        "mit_ctrl" => {
            let dq = |q: i64, min: f64, max: f64, bits: u32| {
                q as f64 * (max - min) / f64::from((1u32 << bits) - 1) + min
            };
            Message::Mit(MitCtrl {
                motor: g("motor_num") as u8,
                pos_rad: dq(g("pos_ref"), -12.5, 12.5, 16),
                vel_rad_s: dq(g("vel_ref"), -45.0, 45.0, 12),
                kp: dq(g("kp"), 0.0, 500.0, 12),
                kd: dq(g("kd"), -5.0, 5.0, 12),
                torque_nm: dq(g("t_ref"), -8.0, 8.0, 8),
            })
        }
        "master_slave_config" => Message::LeaderFollower {
            role: g("linkage_config") as u8,
            offsets: [
                g("feedback_offset") as u8,
                g("ctrl_offset") as u8,
                g("linkage_offset") as u8,
            ],
        },
        "motor_enable" => {
            Message::Enable { motor: g("motor_num") as u8, enable: g("enable_flag") == 2 }
        }
        "search_motor_max_angle_spd_acc_limit" => {
            Message::Query { motor: g("motor_num") as u8, kind: g("search_content") as u8 }
        }
        "motor_angle_limit_max_spd_set" => {
            let angle = |v: i64| (v != 0x7FFF).then(|| v as f64 * PI / 1800.0);
            Message::SetLimits(MotorLimits {
                motor: g("motor_num") as u8,
                max_angle_rad: angle(g("max_angle_limit")),
                min_angle_rad: angle(g("min_angle_limit")),
                max_speed_rad_s: (g("max_joint_spd") != 0x7FFF)
                    .then(|| g("max_joint_spd") as f64 * 0.01),
            })
        }
        "joint_config" => Message::JointConfig(JointConfig {
            motor: g("joint_motor_num") as u8,
            set_zero: g("set_motor_current_pos_as_zero") == 0xAE,
            apply_acceleration: g("acc_param_config_is_effective_or_not") == 0xAE,
            max_acc_rad_s2: g("max_joint_acc") as f64 / 100.0,
            clear_error: g("clear_joint_err") == 0xAE,
        }),
        "param_enquiry_and_config" => Message::ParamQuery {
            query: g("param_enquiry") as u8,
            setting: g("param_setting") as u8,
            feedback_0x48x: g("data_feedback_0x48x") as u8,
            load_setting_valid: g("end_load_param_setting_effective") == 0xAE,
            end_load: g("set_end_load") as u8,
        },
        _ => return None,
    })
}

#[test]
fn encodes_exactly_what_piper_sdk_encodes() {
    let v = vectors();
    let codec = Codec::default();
    let (mut same, mut refused) = (0, Vec::new());
    for c in v["encode"].as_array().unwrap() {
        if c["bypass_class_validation"].as_bool() == Some(true) {
            continue; // values the SDK's own message classes refuse
        }
        let Some(m) = message(c) else { continue };
        let want =
            CanFrame::new(c["id"].as_u64().unwrap() as u16, hex(c["data"].as_str().unwrap()));
        match codec.encode(&m) {
            Ok(got) => {
                assert_eq!(got, want, "{}: {}", c["frame"], c["note"]);
                same += 1;
            }
            // This codec refuses what the arm cannot take and the SDK passes on: gripper strokes
            // outside 0-0.07 m, MIT fields wider than their bits (the SDK masks them silently).
            Err(e) => {
                let motor_ff = c["frame"] == "motor_enable" && c["fields"]["motor_num"] == 255;
                assert!(
                    c["frame"] == "gripper_ctrl" || c["frame"] == "mit_ctrl" || motor_ff,
                    "{}: {e}",
                    c["frame"]
                );
                refused.push(e.to_string());
            }
        }
    }
    assert!(same >= 45, "only {same} frames compared");
    assert!(
        refused
            .iter()
            .all(|e| e.contains("gripper stroke") || e.contains("MIT") || e.contains("motor 255")),
        "{refused:?}"
    );
}

#[test]
fn decodes_what_piper_sdk_decodes() {
    let v = vectors();
    let codec = Codec::default();
    let mut compared = 0;
    for c in v["decode"].as_array().unwrap() {
        let frame =
            CanFrame::new(c["id"].as_u64().unwrap() as u16, hex(c["data"].as_str().unwrap()));
        let m = codec.decode(&frame).unwrap();
        let g = |k: &str| f(c, k);
        let close = |ours: f64, raw: i64, k: &str| {
            assert_eq!(ours.round() as i64, raw, "{} {k} ({frame})", c["frame"])
        };
        // Enum bytes the SDK does not know it reports as 0xFF; this codec keeps the byte.
        let byte = |ours: u8, sdk: i64, k: &str| {
            assert!(
                sdk == i64::from(ours) || (sdk == 0xFF && ours != 0xFF),
                "{} {k}: {ours} vs {sdk}",
                c["frame"]
            )
        };
        match (c["frame"].as_str().unwrap(), m) {
            ("arm_status", Message::Status(s)) => {
                byte(s.ctrl_mode.to_u8(), g("ctrl_mode"), "ctrl_mode");
                byte(s.arm_state.to_u8(), g("arm_status"), "arm_status");
                byte(frame.data[2], g("mode_feed"), "mode_feed");
                byte(s.teach_status, g("teach_status"), "teach_status");
                byte(s.motion_status.to_u8(), g("motion_status"), "motion_status");
                assert_eq!(i64::from(s.trajectory), g("trajectory_num"));
                let enc = codec.encode(&Message::Status(s)).unwrap();
                assert_eq!(
                    (i64::from(enc.data[6]) << 8) | i64::from(enc.data[7]),
                    g("err_code"),
                    "err_code = B6 << 8 | B7"
                );
            }
            (n, Message::EndPose { part, a, b }) if n.starts_with("end_pose_") => {
                let (la, lb) = match part {
                    PosePart::XY => (UM_PER_M, UM_PER_M),
                    PosePart::ZRx => (UM_PER_M, MDEG_PER_RAD),
                    PosePart::RyRz => (MDEG_PER_RAD, MDEG_PER_RAD),
                };
                close(a * la, g("a"), "a");
                close(b * lb, g("b"), "b");
            }
            (n, Message::Joints { a, b, .. } | Message::JointTarget { a, b, .. })
                if n.starts_with("joint_") =>
            {
                close(a * MDEG_PER_RAD, g("a"), "a");
                close(b * MDEG_PER_RAD, g("b"), "b");
            }
            ("gripper_feedback", Message::Gripper(gr)) => {
                close(gr.stroke_m * UM_PER_M, g("grippers_angle"), "stroke");
                close(gr.torque_nm * 1000.0, g("grippers_effort"), "torque");
                assert_eq!(i64::from(gr.status), g("status_code"));
            }
            ("high_speed_feedback", Message::DriverFast(d)) => {
                close(d.speed_rad_s * 1000.0, g("motor_speed"), "speed");
                close(d.current_a * 1000.0, g("current"), "current");
                close(d.position_rad * 1000.0, g("pos"), "pos");
            }
            ("low_speed_feedback", Message::DriverSlow(d)) => {
                close(d.voltage_v * 10.0, g("vol"), "vol");
                assert_eq!(
                    (i64::from(d.driver_temp_c), i64::from(d.motor_temp_c), i64::from(d.status)),
                    (g("foc_temp"), g("motor_temp"), g("foc_status"))
                );
                close(d.bus_current_a * 1000.0, g("bus_current"), "bus current");
            }
            ("motor_limit_feedback", Message::MotorLimitsReply(l)) => {
                assert_eq!(i64::from(l.motor), g("motor_num"));
                close(
                    l.max_angle_rad.map_or(32767.0, |r| r * 1800.0 / PI),
                    g("max_angle_limit"),
                    "max angle",
                );
                close(
                    l.min_angle_rad.map_or(32767.0, |r| r * 1800.0 / PI),
                    g("min_angle_limit"),
                    "min angle",
                );
                close(
                    l.max_speed_rad_s.map_or(32767.0, |r| r / 0.01),
                    g("max_joint_spd"),
                    "max speed",
                );
            }
            ("motor_max_acc_feedback", Message::MotorMaxAccReply { motor, max_acc_rad_s2 }) => {
                assert_eq!(i64::from(motor), g("motor_num"));
                close(max_acc_rad_s2 * 100.0, g("max_joint_acc"), "max acc");
            }
            ("set_response", Message::SetAck { acked_id_low, zero_set }) => {
                assert_eq!(i64::from(acked_id_low), g("instruction_index"));
                assert_eq!(i64::from(zero_set), g("is_set_zero_successfully"));
            }
            ("gripper_ctrl_readback", Message::GripperCtrl(gc)) => {
                close(gc.stroke_m * UM_PER_M, g("grippers_angle"), "stroke");
                assert_eq!(i64::from(gc.enable.to_u8()), g("status_code"));
                // The SDK reads the command's torque as signed; on the wire it is u16 (0-5000).
                assert_eq!(gc.torque_nm, 65.535);
            }
            ("motion_ctrl_2_readback", Message::Mode(mc)) => {
                assert_eq!(i64::from(mc.ctrl_mode.to_u8()), g("ctrl_mode"));
                assert_eq!(i64::from(mc.speed_percent), g("move_spd_rate_ctrl"));
                assert_eq!(i64::from(mc.mit_flag.to_u8()), g("is_mit_mode"));
                assert_eq!(i64::from(mc.residence_time), g("residence_time"));
                assert_eq!(frame.data[1] as i64, g("move_mode"));
            }
            ("firmware", Message::FirmwareChunk(_)) | ("unknown_id", Message::Unknown(_)) => {}
            (name, other) => panic!("{name}: decoded as {other:?}"),
        }
        compared += 1;
        // And what we decode re-encodes to the same bytes (nothing is lost), up to the bytes the
        // sheet calls unused (both implementations ignore them).
        if c["frame"] == "gripper_ctrl_readback" {
            // 65.535 N m read back from the wire is not a torque this codec will send.
            assert!(codec.encode(&m).unwrap_err().to_string().contains("gripper torque"));
        } else if !matches!(m, Message::Unknown(_)) {
            let used = match frame.id {
                0x2A8 | 0x473 => 7,
                0x47C => 3,
                0x476 => 2,
                _ => 8,
            };
            let mut want = frame;
            want.data[used..].iter_mut().for_each(|b| *b = 0);
            assert_eq!(codec.encode(&m).unwrap(), want, "{} re-encodes", c["frame"]);
        }
    }
    assert!(compared >= 40, "only {compared} frames compared");
    // Firmware version assembly over 0x4AF replies.
    for a in v["firmware"]["assembly"].as_array().unwrap() {
        let mut fa = FirmwareAssembler::default();
        for fr in a["frames"].as_array().unwrap() {
            fa.push(hex(fr.as_str().unwrap()));
        }
        let sdk = a["version"].as_str();
        if sdk.is_some_and(|v| v.len() == 8) {
            assert_eq!(fa.software_version().as_deref(), sdk, "{a}");
        } else {
            // The SDK returns a truncated string; this assembler waits for all 8 bytes.
            assert_eq!(fa.software_version(), None, "{a}");
        }
    }
}
