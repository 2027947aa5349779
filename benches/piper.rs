//! Bench of the PiPER codec: encode + decode of one frame (the per-frame budget of a
//! 200 Hz loop that sends 5 frames and receives ~15 per cycle).

use bas_piper::CanFrame;
use bas_piper::codec::{Codec, GripperCtrl, GripperEnable, Message, ModeCtrl};
use std::hint::black_box;

mod support;
use support::Bench;

fn main() {
    let mut b = Bench::from_args();
    let codec = Codec::default();
    let target = Message::JointTarget { pair: 1, a: 0.5, b: -1.25 };
    b.run("piper/encode+decode joint target", || {
        let f = codec.encode(black_box(&target)).unwrap();
        codec.decode(black_box(&f)).unwrap()
    });
    // One 200 Hz cycle's commands, and a spread of feedback frames.
    let cycle = [
        Message::Mode(ModeCtrl::joint_streaming(50)),
        Message::JointTarget { pair: 0, a: 0.1, b: 0.2 },
        Message::JointTarget { pair: 1, a: -0.3, b: 0.4 },
        Message::JointTarget { pair: 2, a: 0.5, b: -0.6 },
        Message::GripperCtrl(GripperCtrl {
            stroke_m: 0.03,
            torque_nm: 1.0,
            enable: GripperEnable::Enable,
            set_zero: false,
        }),
    ];
    let feedback: Vec<CanFrame> = [
        "2A1#0101010000000000",
        "2A5#0001E240FFF6050F",
        "2A8#0001117003E84000",
        "251#03E8FC1800002710",
        "261#01E0002D284003E8",
        "473#0105DCFA24012C00",
    ]
    .iter()
    .map(|s| CanFrame::parse(s).unwrap())
    .collect();
    b.run("piper/encode 5-frame command cycle", || {
        cycle.iter().map(|m| codec.encode(black_box(m)).unwrap()).for_each(|f| {
            black_box(f);
        })
    });
    b.run("piper/decode 6 feedback frames", || {
        feedback.iter().map(|f| codec.decode(black_box(f)).unwrap()).for_each(|m| {
            black_box(m);
        })
    });
}
