//! The simulated arm as the body of bas-piper's emulator (`bas piper emulate --physics TASK`):
//! the emulated firmware's set point drives the Rapier arm in a task's scene, so the driver, the
//! executor and the safety layer move something with mass, contacts and a gripper that can slip.
//! Physics advances in its own 1/240 s steps as the emulator's 5 ms periods accumulate, so the
//! world runs at wall-clock speed.
//!
//! Unlike a real PiPER, a disabled arm holds where it is instead of dropping (the motors keep their
//! last set point).

use crate::SimError;
use crate::episode::Episode;
use crate::intervention::Condition;
use crate::task::{Task, TaskDir, find};
use bas_piper::emulator::ArmBody;
use std::sync::{Arc, Mutex};

/// Which arm `bas piper emulate` moves (its flags).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct PhysicsOptions {
    /// Move the simulated arm in this task's scene (mass, contacts, a gripper that can slip)
    /// instead of a kinematic one.
    #[cfg_attr(feature = "cli", arg(long))]
    pub physics: Option<String>,
    /// The scene's seed with --physics.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 7))]
    pub seed: u64,
    #[cfg_attr(feature = "cli", command(flatten))]
    pub tasks: TaskDir,
}

impl PhysicsOptions {
    /// The physics arm asked for (None: the kinematic emulator).
    pub fn arm(&self) -> Result<Option<PhysicsArm>, SimError> {
        let Some(name) = &self.physics else { return Ok(None) };
        let all = self.tasks.load()?;
        Ok(Some(PhysicsArm::new(find(&all, name)?, self.seed)?))
    }
}

/// The arm of an episode's world as the emulator's body. The episode is shared: the campaign's
/// CAN path renders it and checks its goals while the emulator moves the arm.
pub struct PhysicsArm {
    episode: Arc<Mutex<Episode>>,
    /// Physics time owed to the world, s.
    pending: f64,
}

impl PhysicsArm {
    /// The arm at its ready pose in the clean scene of `task`, objects placed from `seed`.
    pub fn new(task: &Task, seed: u64) -> Result<Self, SimError> {
        let (episode, _) = Episode::reset(task, Condition::Clean, seed)?;
        Ok(Self::of(Arc::new(Mutex::new(episode))))
    }

    /// The arm of `episode`, whose world this body steps.
    pub fn of(episode: Arc<Mutex<Episode>>) -> Self {
        Self { episode, pending: 0.0 }
    }

    fn with<T>(&self, f: impl FnOnce(&Episode) -> T) -> T {
        f(&self.episode.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

impl ArmBody for PhysicsArm {
    fn step(&mut self, dt: f64, setpoint: [f64; 6], gripper: f64) {
        let mut ep = self.episode.lock().unwrap_or_else(|e| e.into_inner());
        let p = &mut ep.scene.physics;
        p.arm.set_targets(&mut p.world, setpoint, gripper);
        self.pending += dt;
        let h = f64::from(p.dt());
        while self.pending >= h {
            p.step();
            self.pending -= h;
        }
    }

    fn joints(&self) -> [f64; 6] {
        self.with(|ep| ep.scene.physics.arm.joints(&ep.scene.physics.world))
    }

    fn gripper(&self) -> f64 {
        self.with(|ep| ep.scene.physics.arm.opening(&ep.scene.physics.world))
    }
}
