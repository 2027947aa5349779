//! The physics world: a table (top at z = 0), the PiPER on it at the origin (from the project's
//! URDF via rapier3d-urdf, multibody joints: position motors on the six arm joints and force-based
//! finger motors for friction grasps), and the scene's objects as compound convex bodies.
//! dt 1/240 s; Z up; metres, kilograms.

use crate::catalog::{Body, ObjectSpec, Shape};
use bas_piper::kinematics::{ARM_JOINTS, Kinematics};
use bas_piper::model::DEFAULT_URDF as PIPER_URDF;
use rapier3d::glamx::{DMat4, DVec3, Quat, Vec3};
use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfMultibodyOptions, UrdfRobot};

/// The arm stands on a riser this high above the table top: with its 70-degree wrist pitch
/// limit a top-down TCP is reachable only from 0.2 m below the base to 0.05 m above it, so the
/// riser puts the whole table top (and carrying heights) inside that band.
pub const BASE_HEIGHT: f64 = 0.20;

/// Collider user data: which object (mask id) a collider belongs to.
pub const TABLE_ID: u32 = 1001;
pub const ARM_ID: u32 = 1000;

/// Half-extent of the table top, m.
pub const TABLE_HALF: [f32; 3] = [0.45, 0.55, 0.025];
/// Where the table's centre is (the arm stands at its back edge).
pub const TABLE_CENTER: [f32; 2] = [0.35, 0.0];

/// Natural frequency of dynamic-dynamic contacts, Hz.
const CONTACT_HZ: f32 = 120.0;

/// The approximate size of the scene's dynamic bodies, m (Rapier's `length_unit`).
const LENGTH_UNIT: f32 = 0.1;

/// Arm motor gains: acceleration-based position servo (stiff, gravity handled by the solver).
const ARM_STIFFNESS: f32 = 20000.0;
const ARM_DAMPING: f32 = 300.0;
/// Finger motors: force based, so a blocked finger squeezes with at most `FINGER_MAX_FORCE`.
const FINGER_STIFFNESS: f32 = 1000.0;
const FINGER_DAMPING: f32 = 20.0;
/// The gripper's closing and opening speed (total opening), m/s: slow enough that a pad
/// cannot pass through a 6 mm bowl wall in one physics step.
const FINGER_SPEED: f64 = 0.15;
/// A closing gripper aims this far past closed, so a thin object (a bowl's wall) is squeezed
/// with nearly the full force rather than k x (its half width); the finger joint limit stops
/// an empty grasp.
const FINGER_SQUEEZE: f32 = 0.015;
const FINGER_MAX_FORCE: f32 = 12.0;

pub struct Arm {
    joints: [MultibodyJointHandle; 6],
    fingers: [MultibodyJointHandle; 2],
    pub kinematics: Kinematics,
    target_q: [f64; 6],
    target_opening: f64,
    /// The finger drive's current set point (total opening, m): it follows `target_opening` at
    /// `FINGER_SPEED`, so the pads meet an object gently and both at once.
    drive_opening: f64,
}

pub struct Physics {
    pub world: PhysicsWorld,
    pub arm: Arm,
    pub table: ColliderHandle,
}

/// The resting pose the arm starts in: gripper down, above the table centre.
pub const READY_Q: [f64; 6] = [0.0, 1.2, -0.6, 0.0, 1.0, 0.0];
pub const GRIPPER_MAX: f64 = 0.07;

impl Physics {
    pub fn new() -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = 1.0 / 240.0;
        // Stiffer contacts than Rapier's 30 Hz default: a 12 N squeeze on a light bowl's 6 mm wall
        // would otherwise sink the pads through it (soft-contact stiffness scales with mass).
        world.integration_parameters.contact_softness = SpringCoefficients::new(CONTACT_HZ, 5.0);
        // Rapier's tolerances (allowed penetration 5 mm, prediction distance 2 cm) are sized for
        // metre-scale bodies; scaled to these 5-10 cm objects, a can set down on a tilt settles
        // instead of wobbling on its rim for seconds.
        world.integration_parameters.length_unit = LENGTH_UNIT;
        // No contact recycling: it keeps a pair's contacts while its relative pose drifts less
        // than a tolerance, and a pad passing a bottle's rim then keeps pushing on a stale
        // diagonal normal and tips the bottle before the grasp.
        world.integration_parameters.contact_recycling = false;
        let table = world.colliders.insert(
            ColliderBuilder::cuboid(TABLE_HALF[0], TABLE_HALF[1], TABLE_HALF[2])
                .translation(Vec3::new(TABLE_CENTER[0], TABLE_CENTER[1], -TABLE_HALF[2]))
                .friction(0.8)
                .user_data(u128::from(TABLE_ID)),
        );
        // The riser the arm stands on (see `BASE_HEIGHT`).
        let h = BASE_HEIGHT as f32 / 2.0;
        world.colliders.insert(
            ColliderBuilder::cuboid(0.06, 0.06, h)
                .translation(Vec3::new(0.0, 0.0, h))
                .user_data(u128::from(ARM_ID)),
        );
        let arm = Arm::insert(&mut world);
        let mut p = Self { world, arm, table };
        p.arm.teleport(&mut p.world, READY_Q, GRIPPER_MAX);
        p
    }

    /// Adds an object at `position` (its origin: bottom centre) with `yaw`; returns its body.
    pub fn add_object(
        &mut self,
        spec: &ObjectSpec,
        id: u32,
        position: [f32; 3],
        yaw: f32,
    ) -> RigidBodyHandle {
        let builder = match spec.body {
            Body::Dynamic => RigidBodyBuilder::dynamic().can_sleep(false).ccd_enabled(false),
            Body::Fixed => RigidBodyBuilder::fixed(),
        };
        let body = self.world.bodies.insert(
            builder.pose(Pose::from_parts(Vec3::from_array(position), Quat::from_rotation_z(yaw))),
        );
        let volume: f32 = spec.parts.iter().map(|p| part_volume(p.shape)).sum();
        for part in &spec.parts {
            let shape = match part.shape {
                Shape::Cuboid([x, y, z]) => ColliderBuilder::cuboid(x, y, z),
                // Rapier's cylinders run along local Y: turn them to Z.
                Shape::Cylinder { radius, half_height } => {
                    ColliderBuilder::cylinder(half_height, radius)
                }
            };
            let rot = match part.shape {
                Shape::Cylinder { .. } => {
                    Quat::from_rotation_z(part.yaw)
                        * Quat::from_rotation_x(std::f32::consts::FRAC_PI_2)
                }
                Shape::Cuboid(_) => Quat::from_rotation_z(part.yaw),
            };
            let c = shape
                .position(Pose::from_parts(Vec3::from_array(part.offset), rot))
                .mass(spec.mass_kg * part_volume(part.shape) / volume)
                .friction(spec.friction)
                .user_data(u128::from(id));
            self.world.colliders.insert_with_parent(c, body, &mut self.world.bodies);
        }
        body
    }

    /// One physics step (dt), with the arm servoing to its targets.
    pub fn step(&mut self) {
        let dt = f64::from(self.world.integration_parameters.dt);
        self.arm.ramp_fingers(&mut self.world, dt);
        self.world.step();
    }

    pub fn dt(&self) -> f32 {
        self.world.integration_parameters.dt
    }
}

impl Default for Physics {
    fn default() -> Self {
        Self::new()
    }
}

fn part_volume(s: Shape) -> f32 {
    match s {
        Shape::Cuboid([x, y, z]) => 8.0 * x * y * z,
        Shape::Cylinder { radius, half_height } => {
            std::f32::consts::PI * radius * radius * 2.0 * half_height
        }
    }
}

impl Arm {
    fn insert(world: &mut PhysicsWorld) -> Self {
        let opts = UrdfLoaderOptions {
            make_roots_fixed: true,
            shift: Pose::from_translation(Vec3::new(0.0, 0.0, BASE_HEIGHT as f32)),
            collider_blueprint: ColliderBuilder::default()
                .density(0.0)
                .friction(1.2)
                .user_data(u128::from(ARM_ID)),
            rigid_body_blueprint: RigidBodyBuilder::dynamic().can_sleep(false),
            ..Default::default()
        };
        let (robot, urdf) = UrdfRobot::from_str(PIPER_URDF, opts, std::path::Path::new("."))
            .expect("the bundled URDF loads (tested)");
        let names: Vec<String> = robot
            .joints
            .iter()
            .map(|j| urdf.joints[j.source_urdf_joint_index()].name.clone())
            .collect();
        let handles = robot.insert_using_multibody_joints(
            &mut world.bodies,
            &mut world.colliders,
            &mut world.multibody_joints,
            UrdfMultibodyOptions::DISABLE_SELF_CONTACTS,
        );
        let find = |name: &str| -> MultibodyJointHandle {
            let i =
                names.iter().position(|n| n == name).unwrap_or_else(|| panic!("URDF joint {name}"));
            handles.joints[i]
                .joint
                .unwrap_or_else(|| panic!("URDF joint {name} is in the multibody"))
        };
        let joints = ARM_JOINTS.map(find);
        let fingers = [find("joint7"), find("joint8")];
        let arm = Self {
            joints,
            fingers,
            kinematics: Kinematics::piper().on_base(DMat4::from_translation(DVec3::new(
                0.0,
                0.0,
                BASE_HEIGHT,
            ))),
            target_q: READY_Q,
            target_opening: GRIPPER_MAX,
            drive_opening: GRIPPER_MAX,
        };
        for (k, &h) in arm.joints.iter().enumerate() {
            let (mb, link) = world.multibody_joints.get_mut(h).expect("arm joint");
            let data = &mut mb.link_mut(link).expect("arm link").joint.data;
            data.set_motor_position(JointAxis::AngX, READY_Q[k] as f32, ARM_STIFFNESS, ARM_DAMPING);
        }
        for &h in &arm.fingers {
            let (mb, link) = world.multibody_joints.get_mut(h).expect("finger joint");
            mb.link_mut(link)
                .expect("finger link")
                .joint
                .data
                .set_motor_model(JointAxis::LinX, MotorModel::ForceBased)
                .set_motor_max_force(JointAxis::LinX, FINGER_MAX_FORCE);
        }
        arm.apply_targets(world);
        arm
    }

    fn coord(world: &PhysicsWorld, h: MultibodyJointHandle, axis: usize) -> f64 {
        let (mb, link) = world.multibody_joints.get(h).expect("arm joint");
        f64::from(mb.link(link).expect("arm link").joint().coords()[axis])
    }

    /// Measured joint angles, rad.
    pub fn joints(&self, world: &PhysicsWorld) -> [f64; 6] {
        self.joints.map(|h| Self::coord(world, h, 3))
    }

    /// Measured finger joint positions (joint7, joint8), m.
    pub fn fingers(&self, world: &PhysicsWorld) -> (f64, f64) {
        (Self::coord(world, self.fingers[0], 0), Self::coord(world, self.fingers[1], 0))
    }

    /// Measured total finger opening, m.
    pub fn opening(&self, world: &PhysicsWorld) -> f64 {
        Self::coord(world, self.fingers[0], 0) - Self::coord(world, self.fingers[1], 0)
    }

    pub fn target(&self) -> ([f64; 6], f64) {
        (self.target_q, self.target_opening)
    }

    /// New joint (clamped to the limits) and opening (clamped to 0..0.07 m) targets.
    pub fn set_targets(&mut self, world: &mut PhysicsWorld, q: [f64; 6], opening: f64) {
        let k = &self.kinematics;
        self.target_q = std::array::from_fn(|i| q[i].clamp(k.lower[i], k.upper[i]));
        self.target_opening = opening.clamp(0.0, GRIPPER_MAX);
        self.apply_targets(world);
    }

    fn apply_targets(&self, world: &mut PhysicsWorld) {
        for (k, &h) in self.joints.iter().enumerate() {
            let (mb, link) = world.multibody_joints.get_mut(h).expect("arm joint");
            mb.link_mut(link).expect("arm link").joint.data.set_motor_position(
                JointAxis::AngX,
                self.target_q[k] as f32,
                ARM_STIFFNESS,
                ARM_DAMPING,
            );
        }
        self.drive_fingers(world);
    }

    fn ramp_fingers(&mut self, world: &mut PhysicsWorld, dt: f64) {
        if self.drive_opening != self.target_opening {
            let step = FINGER_SPEED * dt;
            self.drive_opening += (self.target_opening - self.drive_opening).clamp(-step, step);
            self.drive_fingers(world);
        }
    }

    fn drive_fingers(&self, world: &mut PhysicsWorld) {
        let half = (self.drive_opening / 2.0) as f32;
        let half = if self.drive_opening < 0.01 { half - FINGER_SQUEEZE } else { half };
        for (h, target) in self.fingers.iter().zip([half, -half]) {
            let (mb, link) = world.multibody_joints.get_mut(*h).expect("finger joint");
            mb.link_mut(link).expect("finger link").joint.data.set_motor_position(
                JointAxis::LinX,
                target,
                FINGER_STIFFNESS,
                FINGER_DAMPING,
            );
        }
    }

    /// Puts the arm at `q` and `opening` at once (episode reset), at rest.
    pub fn teleport(&mut self, world: &mut PhysicsWorld, q: [f64; 6], opening: f64) {
        let now = self.joints(world);
        let half = opening.clamp(0.0, GRIPPER_MAX) / 2.0;
        let mut moves: Vec<(MultibodyJointHandle, f64)> =
            self.joints.iter().zip(q.iter().zip(now)).map(|(&h, (&t, n))| (h, t - n)).collect();
        moves.push((self.fingers[0], half - Self::coord(world, self.fingers[0], 0)));
        moves.push((self.fingers[1], -half - Self::coord(world, self.fingers[1], 0)));
        let (mb, _) = world.multibody_joints.get_mut(self.joints[0]).expect("arm joint");
        let mut disp = vec![0.0f32; mb.ndofs()];
        for (h, delta) in moves {
            disp[dof_index(mb, h)] = delta as f32;
        }
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&world.bodies, true);
        mb.update_rigid_bodies(&mut world.bodies, false);
        self.drive_opening = opening.clamp(0.0, GRIPPER_MAX);
        self.set_targets(world, q, opening);
    }
}

/// The generalized-coordinate index of the joint whose child body is `h`.
fn dof_index(mb: &rapier3d::dynamics::Multibody, h: MultibodyJointHandle) -> usize {
    let link = mb
        .links()
        .find(|l| l.rigid_body_handle() == RigidBodyHandle(h.0))
        .expect("joint in multibody");
    link.assembly_id()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::Kind;
    use bas_piper::kinematics::top_down;
    use rapier3d::glamx::DVec3;

    fn run(p: &mut Physics, secs: f32) {
        for _ in 0..(secs / p.dt()) as usize {
            p.step();
        }
    }

    /// Drives the TCP to `pos` (top-down) in a straight line over `secs`.
    fn move_to(p: &mut Physics, pos: DVec3, opening: f64, secs: f32) {
        let k = p.arm.kinematics.clone();
        let (q0, _) = p.arm.target();
        let (start, _) = k.tcp_pose(&q0);
        let n = (secs / p.dt()) as usize;
        let mut q = q0;
        for i in 1..=n {
            let s = i as f64 / n as f64;
            let (qi, _) = k.ik(start.lerp(pos, s), top_down(0.0), q, 20);
            q = qi;
            p.arm.set_targets(&mut p.world, q, opening);
            p.step();
        }
    }

    #[test]
    fn the_arm_holds_its_pose_and_follows_targets() {
        let mut p = Physics::new();
        run(&mut p, 0.5);
        let q = p.arm.joints(&p.world);
        for j in 0..6 {
            assert!((q[j] - READY_Q[j]).abs() < 0.01, "joint {j}: {q:?}");
        }
        assert!(
            (p.arm.opening(&p.world) - GRIPPER_MAX).abs() < 0.003,
            "{}",
            p.arm.opening(&p.world)
        );
        let goal = [0.3, 1.0, -0.8, 0.2, 0.9, -0.3];
        p.arm.set_targets(&mut p.world, goal, 0.02);
        run(&mut p, 1.0);
        let q = p.arm.joints(&p.world);
        for j in 0..6 {
            assert!((q[j] - goal[j]).abs() < 0.01, "joint {j}: {q:?}");
        }
        assert!((p.arm.opening(&p.world) - 0.02).abs() < 0.003);
    }

    #[test]
    fn a_friction_grasp_lifts_the_milk() {
        let mut p = Physics::new();
        let milk = p.add_object(&Kind::Milk.spec(), 1, [0.28, 0.0, 0.0], 0.0);
        run(&mut p, 0.3);
        let h = Kind::Milk.spec().height() as f64;
        move_to(&mut p, DVec3::new(0.28, 0.0, h + 0.08), GRIPPER_MAX, 1.0);
        move_to(&mut p, DVec3::new(0.28, 0.0, h - 0.03), GRIPPER_MAX, 1.0);
        let (q, _) = p.arm.target();
        p.arm.set_targets(&mut p.world, q, 0.0);
        run(&mut p, 0.5);
        move_to(&mut p, DVec3::new(0.28, 0.0, h + 0.10), 0.0, 1.0);
        run(&mut p, 0.5);
        let z = p.world.bodies[milk].translation().z;
        assert!(z > 0.08, "milk lifted to {z}");
        assert!(
            p.arm.opening(&p.world) > 0.03,
            "the fingers are stopped by the carton: {}",
            p.arm.opening(&p.world)
        );
    }
}
