//! Recording an arm run to MCAP: measured joint states (`foxglove.JointStates`), every command the
//! executor sent and its timing, so a run opens in Foxglove next to the simulator's episodes; a
//! closed loop adds the camera frames the chunks were made from (`foxglove.RawImage`) and each
//! chunk's calibration trace.

use crate::executor::Sent;
use bas_record::{Channel, RecordError, Recorder, Schema, foxglove};
use serde::Serialize;
use std::path::Path;
use std::time::SystemTime;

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

pub const CALIBRATION: Schema = Schema {
    name: "bas.CalibrationTrace",
    json: r#"{"title":"bas.CalibrationTrace","type":"object","properties":{"timestamp":{"type":"object"},"chunk":{"type":"integer"},"mode":{"type":"string"},"tau":{"type":"number","description":"the gate's value (pres, full)"},"residual_norm":{"type":"number"},"latency_us":{"type":"number","description":"the calibration round trip"}},"required":["timestamp","chunk","mode","tau","residual_norm"]}"#,
};

/// One chunk's calibration, as the loop that asked for it saw it.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationTrace {
    pub chunk: usize,
    pub mode: String,
    pub tau: f32,
    pub residual_norm: f32,
    pub latency_us: Option<f64>,
}

#[derive(Serialize)]
struct Traced<'a> {
    timestamp: foxglove::Time,
    #[serde(flatten)]
    trace: &'a CalibrationTrace,
}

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
    camera: Option<Channel>,
    calibration: Option<Channel>,
    /// The first write error; recording stops there, the run does not.
    error: Option<RecordError>,
}

impl PiperRecorder {
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let mut rec = Recorder::create(path)?;
        let joints = rec.channel("/piper/joint_states", foxglove::JOINT_STATES)?;
        let command = rec.channel("/piper/command", COMMAND)?;
        let timing = rec.channel("/piper/timing", TIMING)?;
        Ok(Self { rec, joints, command, timing, camera: None, calibration: None, error: None })
    }

    /// Records the RGB frame (`width` x `height`, row-major) a chunk was made from, on
    /// `/camera/agent`.
    pub fn camera(&mut self, t: SystemTime, width: u32, height: u32, rgb: &[u8]) {
        let image = foxglove::RawImage::rgb8(t, "agent", width, height, rgb);
        self.on(|s| {
            let c = match s.camera {
                Some(c) => c,
                None => *s.camera.insert(s.rec.channel("/camera/agent", foxglove::RAW_IMAGE)?),
            };
            s.rec.log(c, t, &image)
        });
    }

    /// Records a chunk's calibration trace on `/bas/calibration`.
    pub fn calibration(&mut self, t: SystemTime, trace: &CalibrationTrace) {
        self.on(|s| {
            let c = match s.calibration {
                Some(c) => c,
                None => *s.calibration.insert(s.rec.channel("/bas/calibration", CALIBRATION)?),
            };
            s.rec.log(c, t, &Traced { timestamp: t.into(), trace })
        });
    }

    /// Runs one write unless an earlier one failed; keeps the first error.
    fn on(&mut self, write: impl FnOnce(&mut Self) -> Result<(), RecordError>) {
        if self.error.is_some() {
            return;
        }
        if let Err(e) = write(self) {
            tracing::error!("recording stopped: {e}");
            self.error = Some(e);
        }
    }

    /// Records one sent command with the joint state measured when it went out.
    pub fn log(&mut self, sent: &Sent, measured_joints: [f64; 6], measured_gripper: f64) {
        let t = sent.at;
        let mut pos = [0.0; 7];
        pos[..6].copy_from_slice(&measured_joints);
        pos[6] = measured_gripper;
        let joints_rad = std::array::from_fn(|i| sent.row[i]);
        self.on(|s| {
            s.rec.log(s.joints, t, &foxglove::JointStates::positions(t, &JOINT_NAMES, &pos))?;
            let command = Command {
                timestamp: t.into(),
                chunk: sent.chunk,
                joints_rad,
                gripper_m: sent.row[6],
            };
            s.rec.log(s.command, t, &command)?;
            let timing =
                Timing { timestamp: t.into(), chunk: sent.chunk, lateness_us: sent.lateness_us };
            s.rec.log(s.timing, t, &timing)
        });
    }

    /// Finishes the file; returns its message count, or the first error met while recording.
    pub fn finish(self) -> Result<u64, RecordError> {
        match self.error {
            Some(e) => Err(e),
            None => self.rec.finish(),
        }
    }
}
