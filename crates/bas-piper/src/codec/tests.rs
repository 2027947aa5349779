//! Round trips, the reference sheet's frames, and what bad frames and values give.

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

#[test]
fn only_a_frames_own_bytes_are_decoded() {
    // Found by fuzzing: a 0-byte 0x4AF frame whose buffer still held 01 00 .. decoded as a chunk
    // of those stale bytes (and one holding the request's bytes as the request).
    let c = Codec::default();
    let stale = CanFrame { id: id::FIRMWARE, len: 0, data: [1, 0, 0, 0, 0, 0, 0, 0] };
    assert_eq!(c.decode(&stale).unwrap(), Message::FirmwareChunk([0; 8]));
    let short = CanFrame { id: id::FIRMWARE, len: 3, data: *b"S-V1.8-2" };
    assert_eq!(c.decode(&short).unwrap(), Message::FirmwareChunk(*b"S-V\0\0\0\0\0"));
    let unknown = CanFrame { id: 0x123, len: 2, data: [9; 8] };
    assert_eq!(
        c.decode(&unknown).unwrap(),
        Message::Unknown(CanFrame { data: [9, 9, 0, 0, 0, 0, 0, 0], ..unknown })
    );
    // A classic CAN frame holds at most 8 bytes.
    let long = CanFrame { id: id::STATUS, len: 9, data: [0; 8] };
    assert!(c.decode(&long).unwrap_err().to_string().contains("at most 8"));
}
