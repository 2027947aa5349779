//! The PiPER's kinematics from the project's URDF (the file `PiperModel` takes its limits from),
//! shared by the simulated arm and the driver: forward kinematics of the tool centre point
//! (between the finger pads) and a damped-least-squares IK over a numerical Jacobian (nalgebra),
//! clamped to the joint limits. Poses are glam's f64 types (what Rapier speaks, so the simulator
//! passes them straight through). f64, independent of any physics state, so planning is
//! deterministic.

use crate::model::{DEFAULT_URDF, ModelError};
use glam::{DMat3, DMat4, DQuat, DVec3};
use nalgebra::{Matrix6, Vector6};

/// The arm joints (the fingers are separate).
pub const ARM_JOINTS: [&str; 6] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"];

#[derive(Clone, Debug)]
struct Joint {
    origin: DMat4,
    axis: DVec3,
}

#[derive(Clone, Debug)]
pub struct Kinematics {
    /// World-from-base: where the arm's base stands (identity: poses in the base frame).
    base: DMat4,
    joints: Vec<Joint>,
    pub lower: [f64; 6],
    pub upper: [f64; 6],
    /// TCP in the last link's frame: the finger joints' origin (mid-pad).
    tcp: DMat4,
}

fn origin(p: &urdf_rs::Pose) -> DMat4 {
    let [r, pch, y] = p.rpy.0;
    // URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
    let rot = DQuat::from_rotation_z(y) * DQuat::from_rotation_y(pch) * DQuat::from_rotation_x(r);
    DMat4::from_rotation_translation(rot, DVec3::from_array(p.xyz.0))
}

/// An orientation error as a rotation vector (axis * angle) taking `from` to `to`, world frame.
pub fn rotation_error(from: DQuat, to: DQuat) -> DVec3 {
    let mut d = to * from.inverse();
    if d.w < 0.0 {
        d = -d;
    }
    let (axis, angle) = d.to_axis_angle();
    if angle.abs() < 1e-12 { DVec3::ZERO } else { axis * angle }
}

impl Kinematics {
    pub fn piper() -> Self {
        Self::from_urdf(DEFAULT_URDF).expect("the bundled URDF is valid (tested)")
    }

    /// The same arm whose IK stays inside `limits` too (rad, per joint): the ones an arm reports
    /// are its own, and a target beyond them would be refused by the driver.
    pub fn within(mut self, limits: &[(f64, f64); 6]) -> Self {
        for (j, &(lo, hi)) in limits.iter().enumerate() {
            self.lower[j] = self.lower[j].max(lo);
            self.upper[j] = self.upper[j].min(hi);
        }
        self
    }

    /// The same arm with its base at `base` in the world (the simulator's riser).
    pub fn on_base(self, base: DMat4) -> Self {
        Self { base, ..self }
    }

    pub fn from_urdf(text: &str) -> Result<Self, ModelError> {
        let robot =
            urdf_rs::read_from_string(text).map_err(|e| ModelError::Parse(e.to_string()))?;
        let mut joints = Vec::new();
        let (mut lower, mut upper) = ([0.0; 6], [0.0; 6]);
        for (i, name) in ARM_JOINTS.iter().enumerate() {
            let j = robot
                .joints
                .iter()
                .find(|j| j.name == *name)
                .ok_or(ModelError::MissingJoint(name))?;
            joints.push(Joint { origin: origin(&j.origin), axis: DVec3::from_array(j.axis.xyz.0) });
            lower[i] = j.limit.lower;
            upper[i] = j.limit.upper;
        }
        let finger = robot
            .joints
            .iter()
            .find(|j| j.name == "joint7")
            .ok_or(ModelError::MissingJoint("joint7"))?;
        let tcp = DMat4::from_translation(DVec3::from_array(finger.origin.xyz.0));
        Ok(Self { base: DMat4::IDENTITY, joints, lower, upper, tcp })
    }

    /// World-from-TCP for joint angles `q`.
    pub fn tcp(&self, q: &[f64; 6]) -> DMat4 {
        let mut t = self.base;
        for (j, &qi) in self.joints.iter().zip(q) {
            t = t * j.origin * DMat4::from_axis_angle(j.axis, qi);
        }
        t * self.tcp
    }

    pub fn tcp_pose(&self, q: &[f64; 6]) -> (DVec3, DQuat) {
        let (_, r, p) = self.tcp(q).to_scale_rotation_translation();
        (p, r.normalize())
    }

    /// Joint angles putting the TCP at `pos` with orientation `rot`, starting from `q0`
    /// (damped least squares, at most `iters` iterations). Returns the angles and the final
    /// position error (m).
    pub fn ik(&self, pos: DVec3, rot: DQuat, q0: [f64; 6], iters: usize) -> ([f64; 6], f64) {
        let mut q = q0;
        let lambda2 = 1e-4;
        for _ in 0..iters {
            let (p, r) = self.tcp_pose(&q);
            let ep = pos - p;
            let er = rotation_error(r, rot);
            if ep.length() < 1e-5 && er.length() < 1e-4 {
                break;
            }
            // Orientation weighs less than position (m per rad): where a joint limit makes the
            // pose unreachable (far out and high, the wrist at its limit) the TCP still gets to
            // the point, tilted, instead of the error spreading over both and the step failing.
            let er = er * ROT_WEIGHT;
            let e = Vector6::new(ep.x, ep.y, ep.z, er.x, er.y, er.z);
            let jac = self.jacobian_at(&q, p, r);
            let jjt = jac * jac.transpose() + Matrix6::identity() * lambda2;
            let Some(inv) = jjt.try_inverse() else { break };
            let dq = jac.transpose() * (inv * e);
            for k in 0..6 {
                q[k] = (q[k] + dq[k].clamp(-0.3, 0.3)).clamp(self.lower[k], self.upper[k]);
            }
        }
        let err = (self.tcp_pose(&q).0 - pos).length();
        (q, err)
    }

    /// The TCP's Jacobian at `q` (numerical, rows: position in m/rad, then rotation weighted by
    /// `ROT_WEIGHT`, as the IK sees it).
    pub fn jacobian(&self, q: &[f64; 6]) -> Matrix6<f64> {
        let (p, r) = self.tcp_pose(q);
        self.jacobian_at(q, p, r)
    }

    /// How far `q` is from a singularity: the Jacobian's smallest singular value (0 at one:
    /// some TCP motion needs unbounded joint speed).
    pub fn min_singular_value(&self, q: &[f64; 6]) -> f64 {
        self.jacobian(q).singular_values().min()
    }

    fn jacobian_at(&self, q: &[f64; 6], p: DVec3, r: DQuat) -> Matrix6<f64> {
        let mut jac = Matrix6::<f64>::zeros();
        let h = 1e-6;
        for k in 0..6 {
            let mut qk = *q;
            qk[k] += h;
            let (pk, rk) = self.tcp_pose(&qk);
            let dp = (pk - p) / h;
            let dr = rotation_error(r, rk) / h * ROT_WEIGHT;
            for (row, v) in [dp.x, dp.y, dp.z, dr.x, dr.y, dr.z].into_iter().enumerate() {
                jac[(row, k)] = v;
            }
        }
        jac
    }
}

/// IK weight of the rotation error against the position error, m/rad.
const ROT_WEIGHT: f64 = 0.3;

/// The grasp orientation: gripper pointing straight down, fingers closing along the world axis
/// at `yaw` (rad) from world y.
pub fn top_down(yaw: f64) -> DQuat {
    // TCP z (approach) = world -z; TCP y (finger travel) = world y rotated by yaw.
    let y = DVec3::new(-yaw.sin(), yaw.cos(), 0.0);
    let z = DVec3::new(0.0, 0.0, -1.0);
    let x = y.cross(z);
    DQuat::from_mat3(&DMat3::from_cols(x, y, z)).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_pose_matches_the_urdf_chain_and_ik_reaches_table_targets() {
        // On the simulator's 0.2 m riser, where the table-top targets below are reachable.
        const BASE_HEIGHT: f64 = 0.20;
        assert!(
            (Kinematics::piper().tcp_pose(&[0.0; 6]).0 - DVec3::new(0.191, 0.0, 0.225)).length()
                < 2e-3,
            "in the base frame"
        );
        let k =
            Kinematics::piper().on_base(DMat4::from_translation(DVec3::new(0.0, 0.0, BASE_HEIGHT)));
        // Computed independently from the URDF numbers (numpy): TCP at the zero pose.
        let (p, _) = k.tcp_pose(&[0.0; 6]);
        assert!((p - DVec3::new(0.191, 0.0, 0.225 + BASE_HEIGHT)).length() < 2e-3, "{p}");
        let seed = [0.0, 1.2, -0.6, 0.0, 1.0, 0.0];
        // Grasp heights on the table up to carrying heights, across the table.
        for (x, y, z, yaw) in [
            (0.30, 0.0, 0.10, 0.0),
            (0.25, 0.15, 0.05, 0.5),
            (0.35, -0.15, 0.22, -0.3),
            (0.22, 0.0, 0.02, 1.2),
            (0.42, 0.2, 0.03, 0.0),
            (0.15, -0.2, 0.2, 0.8),
        ] {
            let target = top_down(yaw);
            let (q, err) = k.ik(DVec3::new(x, y, z), target, seed, 200);
            assert!(err < 1e-3, "({x},{y},{z}) unreachable: {err}");
            let (_, r) = k.tcp_pose(&q);
            assert!(rotation_error(r, target).length() < 1e-2, "orientation at ({x},{y},{z})");
            for j in 0..6 {
                assert!(q[j] >= k.lower[j] && q[j] <= k.upper[j]);
            }
        }
    }
}
