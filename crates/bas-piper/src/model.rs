//! The arm's model from the project's own URDF (`assets/piper/piper.urdf`, read with urdf-rs):
//! joint limits, velocity limits and the gripper range the safety layer enforces. The simulator
//! reads the same file, so the simulated and the real arm share one definition.

use crate::kinematics::ARM_JOINTS;
use std::f64::consts::PI;

pub const DEFAULT_URDF: &str = include_str!("../../../assets/piper/piper.urdf");

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("URDF: {0}")]
    Parse(String),
    #[error("URDF has no joint `{0}`")]
    MissingJoint(&'static str),
    #[error("URDF joint `{joint}`: {message}")]
    BadLimit { joint: String, message: String },
}

#[derive(Clone, Debug, PartialEq)]
pub struct PiperModel {
    /// (lower, upper) in rad for joints 1-6.
    pub joint_limits: [(f64, f64); 6],
    /// rad/s for joints 1-6.
    pub velocity_limits: [f64; 6],
    /// Total opening of the two fingers, m.
    pub gripper_range: (f64, f64),
    /// How fast the opening can change: the sum of the fingers' velocity limits, m/s.
    pub gripper_speed_m_s: f64,
}

impl PiperModel {
    /// The project's PiPER (compiled in).
    pub fn piper() -> Self {
        Self::from_urdf(DEFAULT_URDF).expect("the bundled URDF is valid (tested)")
    }

    pub fn from_urdf(text: &str) -> Result<Self, ModelError> {
        let robot =
            urdf_rs::read_from_string(text).map_err(|e| ModelError::Parse(e.to_string()))?;
        let mut joint_limits = [(0.0, 0.0); 6];
        let mut velocity_limits = [0.0; 6];
        for (k, name) in ARM_JOINTS.iter().enumerate() {
            let j = robot
                .joints
                .iter()
                .find(|j| j.name == *name && j.joint_type == urdf_rs::JointType::Revolute)
                .ok_or(ModelError::MissingJoint(name))?;
            let (lo, hi, v) = (j.limit.lower, j.limit.upper, j.limit.velocity);
            let bad = |m: String| ModelError::BadLimit { joint: name.to_string(), message: m };
            if !(lo.is_finite() && hi.is_finite()) || lo >= hi || lo < -2.0 * PI || hi > 2.0 * PI {
                return Err(bad(format!(
                    "limits [{lo}, {hi}] rad: expected lower < upper within one turn"
                )));
            }
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(format!("velocity limit {v}: expected > 0")));
            }
            joint_limits[k] = (lo, hi);
            velocity_limits[k] = v;
        }
        // Two prismatic fingers; the opening is the sum of their strokes and moves as fast as
        // both fingers together.
        let fingers: Vec<&urdf_rs::Joint> = ["joint7", "joint8"]
            .iter()
            .filter_map(|n| {
                robot
                    .joints
                    .iter()
                    .find(|j| j.name == *n && j.joint_type == urdf_rs::JointType::Prismatic)
            })
            .collect();
        let stroke: f64 = fingers.iter().map(|j| j.limit.upper - j.limit.lower).sum();
        let speed: f64 = fingers.iter().map(|j| j.limit.velocity).sum();
        if !(speed.is_finite() && speed >= 0.0) {
            return Err(ModelError::BadLimit {
                joint: "joint7/joint8".into(),
                message: format!("finger velocity limits sum to {speed}: expected >= 0"),
            });
        }
        Ok(Self {
            joint_limits,
            velocity_limits,
            gripper_range: (0.0, if stroke > 0.0 { stroke } else { 0.07 }),
            // The sheet's fingers move at 1 m/s each; a URDF without them gets the same.
            gripper_speed_m_s: if speed > 0.0 { speed } else { 2.0 },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_project_urdf_has_the_sheet_limits() {
        let m = PiperModel::piper();
        assert_eq!(m.joint_limits, crate::emulator::SHEET_LIMITS);
        assert_eq!(m.velocity_limits, [5.0, 5.0, 5.0, 5.0, 5.0, 3.0]);
        assert!((m.gripper_range.1 - 0.07).abs() < 1e-12);
        assert_eq!(m.gripper_speed_m_s, 2.0);
    }

    #[test]
    fn broken_urdfs_are_refused_with_the_joint_named() {
        let swapped =
            DEFAULT_URDF.replace(r#"lower="0" upper="3.14""#, r#"lower="3.14" upper="0""#);
        let e = PiperModel::from_urdf(&swapped).unwrap_err().to_string();
        assert!(e.contains("joint2") && e.contains("lower < upper"), "{e}");
        let missing = DEFAULT_URDF.replace(r#"name="joint4""#, r#"name="wrist""#);
        assert_eq!(
            PiperModel::from_urdf(&missing).unwrap_err(),
            ModelError::MissingJoint("joint4")
        );
        assert!(matches!(PiperModel::from_urdf("<robot"), Err(ModelError::Parse(_))));
    }
}
