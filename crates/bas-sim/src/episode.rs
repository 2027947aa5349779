//! The episode API: `reset(task, condition, seed)` builds the scene and applies the condition;
//! `step(action)` runs one control step (20 Hz, 12 physics steps) and checks every goal after it.
//! Same task, condition and seed: the same episode, bit for bit.
//!
//! Controllers (7-D actions):
//! - `EeDelta`, LIBERO-style: [dx, dy, dz, drx, dry, drz] in [-1, 1] scaled by 0.05 m and 0.5 rad
//!   (robosuite OSC's output range), applied to the commanded TCP pose and solved with DLS IK;
//!   gripper in [-1, 1], -1 open and +1 closed (LIBERO's sign). One definition with the real
//!   arm's driver: `bas_piper::ee`.
//! - `Joint`, as on the real arm: six joint targets (rad) and the gripper opening (m).

use crate::SimError;
use crate::intervention::{Applied, Condition};
use crate::physics::GRIPPER_MAX;
use crate::scene::{GoalTracker, Placed, Scene};
use crate::task::Task;
use bas_piper::ee::{self, POS_SCALE, ROT_SCALE};
use bas_piper::kinematics::rotation_error;
use rapier3d::glamx::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

pub const CONTROL_HZ: f64 = 20.0;
pub const SUBSTEPS: usize = 12;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Controller {
    EeDelta,
    Joint,
}

/// Which goals hold after a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct GoalStatus {
    /// The clean task's goal.
    pub clean: bool,
    /// The changed task's goal (break episodes only).
    pub changed: Option<bool>,
    /// Another of the scene's tasks' goals.
    pub other: bool,
}

/// How an episode ended. Break episodes are New (the changed goal), Old (the clean goal) or
/// Other/timeout; the others Success or Other/timeout.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Success,
    New,
    Old,
    OtherOrTimeout,
}

#[derive(Clone, Debug, Serialize)]
pub struct Observation {
    pub step: usize,
    pub instruction: String,
    /// LIBERO's 8-D state: TCP position (3), TCP axis-angle (3), finger positions (2).
    pub state: [f32; 8],
    pub joints: [f64; 6],
    pub opening: f64,
}

pub struct Step {
    pub observation: Observation,
    pub done: bool,
    pub goals: GoalStatus,
}

pub struct Episode {
    pub task: Task,
    pub applied: Applied,
    pub seed: u64,
    pub scene: Scene,
    pub placed: Vec<Placed>,
    pub steps: usize,
    /// The EE-delta controller. Deltas accumulate on the TCP pose it commanded last, so a held
    /// zero action does not sag under the servo's steady-state error.
    ee: ee::Follower,
    clean: GoalTracker,
    changed: Option<GoalTracker>,
    others: Vec<GoalTracker>,
    pub done: bool,
}

impl Episode {
    pub fn reset(
        task: &Task,
        condition: Condition,
        seed: u64,
    ) -> Result<(Episode, Observation), SimError> {
        let applied = Applied::new(task, condition, seed)?;
        let (mut scene, placed) = Scene::build(task, seed, &applied.scene);
        // Let contacts settle before the first observation.
        for _ in 0..SUBSTEPS {
            scene.physics.step();
        }
        let is_break = applied.family.is_some();
        let changed = is_break.then(|| GoalTracker::new(applied.goal.clone()));
        let others = task
            .breaks
            .iter()
            .filter(|b| !is_break || b.goal != applied.goal)
            .map(|b| GoalTracker::new(b.goal.clone()))
            .collect();
        let ep = Episode {
            task: task.clone(),
            applied,
            seed,
            scene,
            placed,
            steps: 0,
            ee: ee::Follower::simulated(),
            clean: GoalTracker::new(task.goal.clone()),
            changed,
            others,
            done: false,
        };
        let obs = ep.observation();
        Ok((ep, obs))
    }

    pub fn instruction(&self) -> &str {
        &self.applied.instruction
    }

    pub fn observation(&self) -> Observation {
        let arm = &self.scene.physics.arm;
        let w = &self.scene.physics.world;
        let q = arm.joints(w);
        let (p, r) = arm.kinematics.tcp_pose(&q);
        let aa = r.to_scaled_axis();
        let half = (arm.opening(w) / 2.0) as f32;
        Observation {
            step: self.steps,
            instruction: self.applied.instruction.clone(),
            state: [
                p.x as f32,
                p.y as f32,
                p.z as f32,
                aa.x as f32,
                aa.y as f32,
                aa.z as f32,
                half,
                -half,
            ],
            joints: q,
            opening: arm.opening(w),
        }
    }

    /// The measured TCP pose.
    pub fn tcp(&self) -> (DVec3, DQuat) {
        let arm = &self.scene.physics.arm;
        arm.kinematics.tcp_pose(&arm.joints(&self.scene.physics.world))
    }

    /// One control step. Non-finite actions are refused (nothing moves).
    pub fn step(&mut self, action: &[f32; 7], controller: Controller) -> Result<Step, SimError> {
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value: action[index] });
        }
        let physics = &mut self.scene.physics;
        let (q_target, opening) = match controller {
            Controller::Joint => {
                self.ee = ee::Follower::simulated();
                (std::array::from_fn(|i| f64::from(action[i])), f64::from(action[6]))
            }
            Controller::EeDelta => {
                let a: [f64; 7] = std::array::from_fn(|i| f64::from(action[i]));
                let q = physics.arm.joints(&physics.world);
                let (seed, _) = physics.arm.target();
                // Out of reach (or a jump to another IK branch): holds, as a real arm's limits
                // would.
                let (t, _) = self.ee.row(&physics.arm.kinematics, &q, seed, &a, (0.0, GRIPPER_MAX));
                (t.joints, t.opening)
            }
        };
        physics.arm.set_targets(&mut physics.world, q_target, opening);
        for _ in 0..SUBSTEPS {
            physics.step();
        }
        let goals = self.tick();
        Ok(Step { observation: self.observation(), done: self.done, goals })
    }

    /// One control step's worth of time has passed while something else moved the arm (the CAN
    /// path: the physics-backed emulator steps the world in real time): count it, check the goals
    /// and the step budget as `step` does. Returns whether the episode is done.
    pub fn advance_clock(&mut self) -> bool {
        self.tick();
        self.done
    }

    /// A step has passed: count it, check the goals, end the episode when one is reached (the
    /// changed goal counts too under a break) or the budget is spent.
    fn tick(&mut self) -> GoalStatus {
        self.steps += 1;
        let goals = self.check();
        let reached = self
            .changed
            .as_ref()
            .map_or(goals.clean, |_| goals.clean || goals.changed == Some(true));
        self.done = reached || self.steps >= self.task.max_steps;
        goals
    }

    fn check(&mut self) -> GoalStatus {
        let s = self.steps;
        let clean = self.clean.update(&self.scene, s);
        let changed = self.changed.as_mut().map(|t| t.update(&self.scene, s));
        let mut other = false;
        for t in &mut self.others {
            other |= t.update(&self.scene, s);
        }
        GoalStatus { clean, changed, other }
    }

    pub fn outcome(&self) -> Outcome {
        match &self.changed {
            Some(changed) => match (changed.reached_at, self.clean.reached_at) {
                (Some(n), Some(o)) => {
                    if n <= o {
                        Outcome::New
                    } else {
                        Outcome::Old
                    }
                }
                (Some(_), None) => Outcome::New,
                (None, Some(_)) => Outcome::Old,
                (None, None) => Outcome::OtherOrTimeout,
            },
            None if self.clean.reached_at.is_some() => Outcome::Success,
            None => Outcome::OtherOrTimeout,
        }
    }
}

/// The EE-delta action that moves the TCP toward `pos`/`rot` at most `speed` m per step.
pub fn toward(from: (DVec3, DQuat), pos: DVec3, rot: DQuat, speed: f64, gripper: f32) -> [f32; 7] {
    let mut d = pos - from.0;
    if d.length() > speed {
        d = d.normalize() * speed;
    }
    let mut r = rotation_error(from.1, rot);
    if r.length() > 0.15 {
        r = r.normalize() * 0.15;
    }
    let (d, r) = (d / POS_SCALE, r / ROT_SCALE);
    [d.x as f32, d.y as f32, d.z as f32, r.x as f32, r.y as f32, r.z as f32, gripper]
}
