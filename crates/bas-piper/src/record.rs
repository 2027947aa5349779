//! Recording an arm run to MCAP: measured joint states (`foxglove.JointStates`), every command the
//! executor sent and its timing, so a run opens in Foxglove next to the simulator's episodes.

use crate::executor::Sent;
use bas_record::{Channel, RecordError, Recorder, Schema, foxglove};
use serde::Serialize;
use std::path::Path;

pub const JOINT_NAMES: [&str; 7] =
    ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper"];

pub const COMMAND: Schema = Schema {
    name: "bas.PiperCommand",
    json: r#"{"title":"bas.PiperCommand","type":"object","properties":{"timestamp":{"type":"object"},"chunk":{"type":"integer"},"joints_rad":{"type":"array","items":{"type":"number"}},"gripper_m":{"type":"number"}},"required":["timestamp","chunk","joints_rad","gripper_m"]}"#,
};

pub const TIMING: Schema = Schema {
    name: "bas.PiperTiming",
    json: r#"{"title":"bas.PiperTiming","type":"object","properties":{"timestamp":{"type":"object"},"chunk":{"type":"integer"},"lateness_us":{"type":"number","description":"how late the command was sent after its deadline"}},"required":["timestamp","chunk","lateness_us"]}"#,
};

#[derive(Serialize)]
struct Command {
    timestamp: foxglove::Time,
    chunk: usize,
    joints_rad: [f64; 6],
    gripper_m: f64,
}

#[derive(Serialize)]
struct Timing {
    timestamp: foxglove::Time,
    chunk: usize,
    lateness_us: f64,
}

pub struct PiperRecorder {
    rec: Recorder,
    joints: Channel,
    command: Channel,
    timing: Channel,
    /// The first write error; recording stops there, the run does not.
    error: Option<RecordError>,
}

impl PiperRecorder {
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let mut rec = Recorder::create(path)?;
        let joints = rec.channel("/piper/joint_states", foxglove::JOINT_STATES)?;
        let command = rec.channel("/piper/command", COMMAND)?;
        let timing = rec.channel("/piper/timing", TIMING)?;
        Ok(Self { rec, joints, command, timing, error: None })
    }

    /// Records one sent command with the joint state measured when it went out.
    pub fn log(&mut self, sent: &Sent, measured_joints: [f64; 6], measured_gripper: f64) {
        if self.error.is_some() {
            return;
        }
        let t = sent.at;
        let mut pos = [0.0; 7];
        pos[..6].copy_from_slice(&measured_joints);
        pos[6] = measured_gripper;
        let joints_rad = std::array::from_fn(|i| sent.row[i]);
        let r = self
            .rec
            .log(self.joints, t, &foxglove::JointStates::positions(t, &JOINT_NAMES, &pos))
            .and_then(|()| {
                self.rec.log(
                    self.command,
                    t,
                    &Command {
                        timestamp: t.into(),
                        chunk: sent.chunk,
                        joints_rad,
                        gripper_m: sent.row[6],
                    },
                )
            })
            .and_then(|()| {
                self.rec.log(
                    self.timing,
                    t,
                    &Timing {
                        timestamp: t.into(),
                        chunk: sent.chunk,
                        lateness_us: sent.lateness_us,
                    },
                )
            });
        if let Err(e) = r {
            tracing::error!("recording stopped: {e}");
            self.error = Some(e);
        }
    }

    /// Finishes the file; returns its message count, or the first error met while recording.
    pub fn finish(self) -> Result<u64, RecordError> {
        match self.error {
            Some(e) => Err(e),
            None => self.rec.finish(),
        }
    }
}
