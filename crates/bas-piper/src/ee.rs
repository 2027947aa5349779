//! LIBERO-style end-effector delta actions on the PiPER, one definition for the simulator and the
//! driver. A row is [dx, dy, dz, drx, dry, drz, g]: each value clipped to [-1, 1] (robosuite's OSC
//! clips its input the same way), the first six scaled by 0.05 m and 0.5 rad (the OSC's output
//! range) and applied to a TCP pose in the arm's base frame, the new pose solved with the DLS IK
//! seeded at the joints commanded last; g is the gripper, -1 open and +1 closed (LIBERO's sign).
//!
//! A closed-loop controller ([`Follower`]: the simulator's, and the campaign's CAN path) applies a
//! row per control step to the pose it commanded last (or the measured one after a contact held the
//! arm back) and holds when [`step`] refuses. `bas piper run` ([`EePlanner`]) turns whole chunks
//! into joint targets before their first row is sent, and refuses the chunk instead: the arm never
//! starts a motion it cannot finish.

use crate::driver::DriverError;
use crate::executor::JointChunk;
use crate::kinematics::Kinematics;
use glam::{DQuat, DVec3};

/// Metres per unit of dx, dy, dz.
pub const POS_SCALE: f64 = 0.05;
/// Radians per unit of drx, dry, drz (a rotation vector, applied in the base frame).
pub const ROT_SCALE: f64 = 0.5;
/// IK solutions further than this from the commanded TCP are not executed, m.
pub const IK_TOLERANCE_M: f64 = 0.005;
/// Nor ones that move a joint more than this in one row (a jump to another IK branch), rad.
pub const MAX_JOINT_STEP: f64 = 0.35;
/// The driver refuses targets closer than this to a singularity: the weighted Jacobian's smallest
/// singular value. Top-down grasp and carry poses over the simulator's tables (x 0.2-0.4 m,
/// y +-0.2 m, 0.02-0.22 m above the table) stay above 0.025; the aligned wrist (joint 5 at 0)
/// and the arm stretched straight up are below 0.0002 (tested).
pub const MIN_SINGULAR_VALUE: f64 = 0.005;

/// Commanded and measured TCP further apart than this (something holds the arm back): a
/// [`Follower`] restarts from the measured pose.
pub const RESYNC_M: f64 = 0.02;

/// A TCP pose: position (m) and orientation, in the base frame.
pub type Pose = (DVec3, DQuat);

/// Where one row takes the arm.
#[derive(Clone, Copy, Debug)]
pub struct EeTarget {
    pub joints: [f64; 6],
    /// The TCP pose the joints put the arm at (what the next row applies to).
    pub pose: Pose,
    /// Gripper opening, m.
    pub opening: f64,
}

/// Why a row cannot be executed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum EeRefusal {
    #[error("value {index} is {value}, expected a finite number")]
    NonFinite { index: usize, value: f64 },
    #[error(
        "the TCP target ({:.3}, {:.3}, {:.3}) m is out of reach: the IK ends {error_m:.4} m from it (tolerance {IK_TOLERANCE_M} m)",
        target[0], target[1], target[2]
    )]
    Unreachable { target: [f64; 3], error_m: f64 },
    #[error(
        "the IK solution moves joint {joint} by {rad:.3} rad in one row (another IK branch; at most {MAX_JOINT_STEP} rad)"
    )]
    Jump { joint: usize, rad: f64 },
    #[error(
        "the target is {sigma:.4} from a singularity (the Jacobian's smallest singular value; at least {MIN_SINGULAR_VALUE})"
    )]
    Singular { sigma: f64 },
}

/// The gripper opening (m) for g in [-1, 1] over `range` (m): -1 fully open, +1 closed.
pub fn opening(g: f64, range: (f64, f64)) -> f64 {
    let g = g.clamp(-1.0, 1.0);
    range.0 + (range.1 - range.0) * (1.0 - g) / 2.0
}

/// Applies row `a` to `from` with the IK seeded at `seed`. When the orientation is what is out
/// of reach (far out and high the wrist is at its limit), the TCP still moves, keeping
/// `fallback_rot` (the orientation the arm has). `gripper` is the opening range, m.
pub fn step(
    k: &Kinematics,
    from: Pose,
    fallback_rot: DQuat,
    seed: [f64; 6],
    a: &[f64; 7],
    gripper: (f64, f64),
) -> Result<EeTarget, EeRefusal> {
    if let Some(index) = a.iter().position(|v| !v.is_finite()) {
        return Err(EeRefusal::NonFinite { index, value: a[index] });
    }
    let a: [f64; 7] = std::array::from_fn(|i| a[i].clamp(-1.0, 1.0));
    let (p, r) = from;
    let target_p = p + DVec3::new(a[0], a[1], a[2]) * POS_SCALE;
    let dr = DVec3::new(a[3], a[4], a[5]) * ROT_SCALE;
    let mut target_r = if dr.length() > 0.0 { DQuat::from_scaled_axis(dr) * r } else { r };
    let (mut q, mut err) = k.ik(target_p, target_r, seed, 30);
    if err > IK_TOLERANCE_M {
        let (q2, e2) = k.ik(target_p, fallback_rot, seed, 30);
        if e2 < err {
            (q, err, target_r) = (q2, e2, fallback_rot);
        }
    }
    if err > IK_TOLERANCE_M {
        return Err(EeRefusal::Unreachable { target: target_p.to_array(), error_m: err });
    }
    let (joint, rad) = q
        .iter()
        .zip(seed)
        .map(|(a, b)| (a - b).abs())
        .enumerate()
        .fold((0, 0.0), |m, (j, d)| if d > m.1 { (j, d) } else { m });
    if rad > MAX_JOINT_STEP {
        return Err(EeRefusal::Jump { joint: joint + 1, rad });
    }
    Ok(EeTarget { joints: q, pose: (target_p, target_r), opening: opening(a[6], gripper) })
}

/// `t`, unless its joints are nearer a singularity than [`MIN_SINGULAR_VALUE`] (the driver's guard).
fn off_singularities(k: &Kinematics, t: EeTarget) -> Result<EeTarget, EeRefusal> {
    match k.min_singular_value(&t.joints) {
        sigma if sigma < MIN_SINGULAR_VALUE => Err(EeRefusal::Singular { sigma }),
        _ => Ok(t),
    }
}

/// Rows applied one at a time as they are executed, each against the arm as measured then, as
/// robosuite's OSC re-reads the pose every step: from the pose commanded last while the arm
/// follows it, from the measured pose when something holds it back (a contact), so the target
/// never runs away. A refused row holds the joints commanded last while the gripper still follows
/// the row (a grasp just below reach still closes).
#[derive(Clone, Debug)]
pub struct Follower {
    commanded: Option<Pose>,
    /// Also refuse targets nearer a singularity than [`MIN_SINGULAR_VALUE`] (the driver's guard;
    /// the simulated arm has none, and its tables are far from singularities).
    refuse_singular: bool,
}

impl Follower {
    /// The simulator's controller.
    pub fn simulated() -> Self {
        Self { commanded: None, refuse_singular: false }
    }

    /// The driver side's controller: singular targets are refused too.
    pub fn guarded() -> Self {
        Self { commanded: None, refuse_singular: true }
    }

    /// Where row `a` takes the arm, whose joints are `measured` and were commanded to `seed` last
    /// (rad); `gripper` is the opening range, m. On a refusal the target holds `seed` and the
    /// refusal says why.
    pub fn row(
        &mut self,
        k: &Kinematics,
        measured: &[f64; 6],
        seed: [f64; 6],
        a: &[f64; 7],
        gripper: (f64, f64),
    ) -> (EeTarget, Option<EeRefusal>) {
        let now = k.tcp_pose(measured);
        let from = match self.commanded {
            Some(p) if (p.0 - now.0).length() < RESYNC_M => p,
            _ => now,
        };
        let planned = step(k, from, now.1, seed, a, gripper)
            .and_then(|t| if self.refuse_singular { off_singularities(k, t) } else { Ok(t) });
        match planned {
            Ok(t) => {
                self.commanded = Some(t.pose);
                (t, None)
            }
            Err(e) => {
                let g = if a[6].is_finite() { a[6] } else { 0.0 };
                let held = EeTarget { joints: seed, pose: from, opening: opening(g, gripper) };
                (held, Some(e))
            }
        }
    }
}

/// Turns end-effector delta chunks into joint chunks on the driver's side, chunk by chunk, each
/// whole before its first row is sent. Rows apply to the pose commanded last (open loop: the
/// plan is made ahead of the motion), starting from the arm's measured joints.
#[derive(Clone, Debug)]
pub struct EePlanner {
    kinematics: Kinematics,
    gripper: (f64, f64),
    joints: [f64; 6],
    pose: Pose,
}

impl EePlanner {
    /// A planner starting where the arm is (`joints`, rad); `gripper` is its opening range, m.
    pub fn new(kinematics: Kinematics, joints: [f64; 6], gripper: (f64, f64)) -> Self {
        let pose = kinematics.tcp_pose(&joints);
        Self { kinematics, gripper, joints, pose }
    }

    /// The TCP pose the last planned row commands (where the next chunk starts).
    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// The joint targets for the first `rows` rows of chunk `index` (the ones executed), each
    /// refused as the driver would name it, plus singular targets. On a refusal the planner
    /// stays where it was.
    pub fn chunk(
        &mut self,
        index: usize,
        chunk: &[[f64; 7]],
        rows: usize,
    ) -> Result<JointChunk, DriverError> {
        let (joints, pose) = (self.joints, self.pose);
        let mut out = Vec::with_capacity(rows.min(chunk.len()));
        for (row, a) in chunk.iter().take(rows).enumerate() {
            let refused =
                |e: EeRefusal| DriverError::Plan { chunk: index, row, problem: e.to_string() };
            let k = &self.kinematics;
            let planned = step(k, self.pose, self.pose.1, self.joints, a, self.gripper)
                .and_then(|t| off_singularities(k, t));
            let t = match planned {
                Ok(t) => t,
                Err(e) => {
                    (self.joints, self.pose) = (joints, pose);
                    return Err(refused(e));
                }
            };
            (self.joints, self.pose) = (t.joints, t.pose);
            let [j1, j2, j3, j4, j5, j6] = t.joints;
            out.push([j1, j2, j3, j4, j5, j6, t.opening]);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::top_down;
    use glam::DMat4;

    /// The simulator's ready pose (bas-sim's READY_Q): above the table, gripper down.
    const READY: [f64; 6] = [0.0, 1.2, -0.6, 0.0, 1.0, 0.0];

    #[test]
    fn rows_move_the_tcp_by_their_scaled_deltas() {
        let k = Kinematics::piper();
        let mut p = EePlanner::new(k.clone(), READY, (0.0, 0.07));
        let (start, _) = k.tcp_pose(&READY);
        let rows = [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], [0.0, 0.5, -0.5, 0.0, 0.0, 0.0, 1.0]];
        let out = p.chunk(0, &rows, 2).unwrap();
        assert_eq!(out.len(), 2);
        let (p1, _) = k.tcp_pose(&out[0][..6].try_into().unwrap());
        assert!((p1 - start - DVec3::new(0.05, 0.0, 0.0)).length() < IK_TOLERANCE_M, "{p1}");
        let (p2, _) = k.tcp_pose(&out[1][..6].try_into().unwrap());
        let want = start + DVec3::new(0.05, 0.025, -0.025);
        assert!((p2 - want).length() < IK_TOLERANCE_M, "{p2} vs {want}");
        assert_eq!((out[0][6], out[1][6]), (0.07, 0.0), "-1 open, +1 closed");
        // Out-of-range values are clipped as the OSC clips them: 3.0 moves as far as 1.0.
        let mut q = EePlanner::new(k.clone(), READY, (0.0, 0.07));
        let clipped = q.chunk(0, &[[3.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]], 1).unwrap();
        assert_eq!(clipped[0], out[0]);
    }

    #[test]
    fn unreachable_singular_and_non_finite_rows_are_refused_with_the_row_named() {
        let k = Kinematics::piper();
        let mut p = EePlanner::new(k.clone(), READY, (0.0, 0.07));
        // Keep reaching out: the arm runs out of reach within the chunk.
        let out = [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]; 40];
        let e = p.chunk(3, &out, 40).unwrap_err().to_string();
        assert!(
            e.contains("chunk 3 row") && (e.contains("out of reach") || e.contains("singularity")),
            "{e}"
        );
        // The refused chunk left the planner where it was: a small step still plans from READY.
        let ok = p.chunk(4, &[[0.0; 7]], 1).unwrap();
        let (back, _) = k.tcp_pose(&ok[0][..6].try_into().unwrap());
        assert!((back - k.tcp_pose(&READY).0).length() < IK_TOLERANCE_M);
        let mut nan = [0.0; 7];
        nan[2] = f64::NAN;
        let e = p.chunk(0, &[[0.0; 7], nan], 2).unwrap_err().to_string();
        assert!(e.contains("chunk 0 row 1") && e.contains("value 2 is NaN"), "{e}");
        // Stretched straight up (joints 2 and 3 at zero, joint 5 at zero): singular.
        let mut s = EePlanner::new(k.clone(), [0.0; 6], (0.0, 0.07));
        let e = s.chunk(0, &[[0.0; 7]], 1).unwrap_err().to_string();
        assert!(e.contains("singularity"), "{e}");
    }

    #[test]
    fn a_follower_re_bases_on_the_measured_arm_and_holds_refused_rows() {
        let k = Kinematics::piper();
        let g = (0.0, 0.07);
        let (start, _) = k.tcp_pose(&READY);
        let down = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0];
        let mut f = Follower::guarded();
        // The arm follows: the second row applies to the first row's commanded pose.
        let (t1, none) = f.row(&k, &READY, READY, &down, g);
        assert!(none.is_none());
        let (t2, _) = f.row(&k, &t1.joints, t1.joints, &down, g);
        assert!((t2.pose.0 - start + DVec3::new(0.0, 0.0, 0.1)).length() < 1e-9);
        // Held back (a contact: the arm still measures READY): the third row starts from the
        // measured pose, 5 cm below it, not 15 cm below the start.
        let (t3, _) = f.row(&k, &READY, t2.joints, &down, g);
        assert!((t3.pose.0 - start + DVec3::new(0.0, 0.0, 0.05)).length() < 1e-9, "{}", t3.pose.0);
        assert!((k.tcp_pose(&t3.joints).0 - t3.pose.0).length() < IK_TOLERANCE_M);
        // A refused row (here a NaN) holds the joints commanded last; the gripper follows the row
        // and the next good row plans from where the follower was.
        let nan = [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        let (held, why) = f.row(&k, &t3.joints, t3.joints, &nan, g);
        assert!(matches!(why, Some(EeRefusal::NonFinite { index: 0, .. })), "{why:?}");
        assert_eq!((held.joints, held.opening), (t3.joints, 0.07));
        let (t4, _) = f.row(&k, &t3.joints, t3.joints, &down, g);
        assert!((t4.pose.0 - t3.pose.0 + DVec3::new(0.0, 0.0, 0.05)).length() < 1e-9);
        // The guarded follower refuses singular targets; the simulated one does not.
        let (_, why) = Follower::guarded().row(&k, &[0.0; 6], [0.0; 6], &[0.0; 7], g);
        assert!(matches!(why, Some(EeRefusal::Singular { .. })), "{why:?}");
        assert!(Follower::simulated().row(&k, &[0.0; 6], [0.0; 6], &[0.0; 7], g).1.is_none());
    }

    #[test]
    fn the_task_workspace_is_far_from_singularities() {
        // Grasp and carry poses across the simulator's table (the arm on its 0.2 m riser).
        let k = Kinematics::piper().on_base(DMat4::from_translation(DVec3::new(0.0, 0.0, 0.2)));
        let mut min = f64::INFINITY;
        for x in [0.2, 0.3, 0.4] {
            for y in [-0.2, 0.0, 0.2] {
                for z in [0.02, 0.1, 0.22] {
                    let (q, err) = k.ik(DVec3::new(x, y, z), top_down(0.3), READY, 200);
                    assert!(err < 1e-3);
                    min = min.min(k.min_singular_value(&q));
                }
            }
        }
        assert!(min > 4.0 * MIN_SINGULAR_VALUE, "{min}");
        assert!(k.min_singular_value(&READY) > 4.0 * MIN_SINGULAR_VALUE);
        // Joint 5 at zero lines joints 4 and 6 up: a rotation about that axis has two solutions.
        let aligned = [0.0, 1.2, -0.6, 0.0, 0.0, 0.0];
        assert!(k.min_singular_value(&aligned) < 0.04 * MIN_SINGULAR_VALUE);
    }
}
