//! Recording an episode to MCAP with Foxglove's schemas: camera RGB and the colourised mask as
//! PNG (`foxglove.CompressedImage`), depth in millimetres (`foxglove.RawImage`, `16UC1`), joint states (`foxglove.JointStates`), the actions,
//! the goal status after every step, and the condition's changes as log lines. Times are
//! simulated time (20 Hz control steps) from the Unix epoch, so a rollout plays back at real speed.

use crate::SimError;
use crate::episode::{CONTROL_HZ, Controller, Episode, GoalStatus};
use crate::expert::Expert;
use crate::view::{CameraName, View};
use bas_record::{Channel, RecordError, Recorder, Schema, foxglove};
use bas_render::image::{colourise_mask, encode_png_rgb};
use serde::Serialize;
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub const ACTION: Schema = Schema {
    name: "bas.SimAction",
    json: r#"{"title":"bas.SimAction","type":"object","properties":{"timestamp":{"type":"object"},"step":{"type":"integer"},"controller":{"type":"string"},"action":{"type":"array","items":{"type":"number"}}},"required":["timestamp","step","controller","action"]}"#,
};

pub const GOAL_STATUS: Schema = Schema {
    name: "bas.GoalStatus",
    json: r#"{"title":"bas.GoalStatus","type":"object","properties":{"timestamp":{"type":"object"},"step":{"type":"integer"},"instruction":{"type":"string"},"clean":{"type":"boolean"},"changed":{"type":["boolean","null"]},"other":{"type":"boolean"}},"required":["timestamp","step","instruction","clean","other"]}"#,
};

#[derive(Serialize)]
struct ActionMsg<'a> {
    timestamp: foxglove::Time,
    step: usize,
    controller: Controller,
    action: &'a [f32],
}

#[derive(Serialize)]
struct GoalMsg<'a> {
    timestamp: foxglove::Time,
    step: usize,
    instruction: &'a str,
    #[serde(flatten)]
    goals: GoalStatus,
}

pub struct EpisodeRecorder {
    rec: Recorder,
    rgb: [Channel; 2],
    mask: Channel,
    depth: Channel,
    joints: Channel,
    action: Channel,
    goals: Channel,
    log: Channel,
}

const JOINTS: [&str; 7] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper"];

/// The simulated time of control step `step`.
pub fn sim_time(step: usize) -> SystemTime {
    UNIX_EPOCH + Duration::from_secs_f64(step as f64 / CONTROL_HZ)
}

impl EpisodeRecorder {
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let mut rec = Recorder::create(path)?;
        Ok(Self {
            rgb: [
                rec.channel("/camera/agent/rgb", foxglove::COMPRESSED_IMAGE)?,
                rec.channel("/camera/wrist/rgb", foxglove::COMPRESSED_IMAGE)?,
            ],
            mask: rec.channel("/camera/agent/mask", foxglove::COMPRESSED_IMAGE)?,
            depth: rec.channel("/camera/agent/depth", foxglove::RAW_IMAGE)?,
            joints: rec.channel("/robot/joint_states", foxglove::JOINT_STATES)?,
            action: rec.channel("/robot/action", ACTION)?,
            goals: rec.channel("/task/goal_status", GOAL_STATUS)?,
            log: rec.channel("/task/log", foxglove::LOG)?,
            rec,
        })
    }

    /// The episode's start: what the condition changed, as log lines.
    pub fn start(&mut self, ep: &Episode) -> Result<(), RecordError> {
        let t = sim_time(0);
        let head = format!(
            "task {} condition {} seed {}: {:?}",
            ep.task.name, ep.applied.condition, ep.seed, ep.applied.instruction
        );
        self.rec.log(
            self.log,
            t,
            &foxglove::Log::new(t, foxglove::Level::Info, "bas-sim", head),
        )?;
        for c in &ep.applied.changes {
            self.rec.log(
                self.log,
                t,
                &foxglove::Log::new(t, foxglove::Level::Info, "intervention", c.clone()),
            )?;
        }
        Ok(())
    }

    /// The state after a step (or the reset): images, joints, the action that led here, goals.
    pub fn frame(
        &mut self,
        ep: &Episode,
        view: &mut View,
        action: Option<(&[f32; 7], Controller)>,
        goals: GoalStatus,
    ) -> Result<(), SimError> {
        let t = sim_time(ep.steps);
        for (cam, ch) in [(CameraName::Agent, self.rgb[0]), (CameraName::Wrist, self.rgb[1])] {
            let f = view.render(ep, cam)?;
            let png = |rgb: &[u8]| encode_png_rgb(f.width, f.height, rgb);
            self.rec.log(
                ch,
                t,
                &foxglove::CompressedImage::png(t, cam_frame(cam), &png(&f.rgb)?),
            )?;
            if cam == CameraName::Agent {
                self.rec.log(
                    self.mask,
                    t,
                    &foxglove::CompressedImage::png(t, "agent", &png(&colourise_mask(&f.mask))?),
                )?;
                self.rec.log(
                    self.depth,
                    t,
                    &foxglove::RawImage::depth_mm(t, "agent", f.width, f.height, &f.depth),
                )?;
            }
        }
        let obs = ep.observation();
        let mut pos = [0.0; 7];
        pos[..6].copy_from_slice(&obs.joints);
        pos[6] = obs.opening;
        self.rec.log(self.joints, t, &foxglove::JointStates::positions(t, &JOINTS, &pos))?;
        if let Some((a, controller)) = action {
            self.rec.log(
                self.action,
                t,
                &ActionMsg { timestamp: t.into(), step: ep.steps, controller, action: a },
            )?;
        }
        self.rec.log(
            self.goals,
            t,
            &GoalMsg { timestamp: t.into(), step: ep.steps, instruction: ep.instruction(), goals },
        )?;
        Ok(())
    }

    pub fn finish(self) -> Result<u64, RecordError> {
        self.rec.finish()
    }
}

/// Records `expert` running `ep` to its end into a new MCAP file at `path`: the start, the reset
/// frame, then every step's frame. Returns the number of messages written.
pub fn record_expert(
    path: &Path,
    ep: &mut Episode,
    expert: &mut Expert,
    view: &mut View,
) -> Result<u64, SimError> {
    let mut rec = EpisodeRecorder::create(path)?;
    rec.start(ep)?;
    rec.frame(ep, view, None, GoalStatus::default())?;
    while !ep.done {
        let act = expert.act(ep);
        let s = ep.step(&act, Controller::EeDelta)?;
        rec.frame(ep, view, Some((&act, Controller::EeDelta)), s.goals)?;
    }
    Ok(rec.finish()?)
}

fn cam_frame(c: CameraName) -> &'static str {
    match c {
        CameraName::Agent => "agent",
        CameraName::Wrist => "wrist",
    }
}
