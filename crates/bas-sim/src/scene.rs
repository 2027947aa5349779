//! A task's scene in the physics world: objects placed from the task's seeded distribution, their
//! poses, and the goal predicates evaluated on them (checked after every step by the episode).

use crate::catalog::{DRAWER_TRAVEL, Kind, ObjectSpec, Shape};
use crate::physics::{ARM_ID, Physics};
use crate::task::{Goal, Predicate, Task};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::*;
use std::collections::HashMap;

pub struct SceneObject {
    pub name: String,
    pub spec: ObjectSpec,
    /// Mask id (1-based, in declaration order).
    pub id: u32,
    pub body: RigidBodyHandle,
    /// Drawers: pulled out.
    pub open: bool,
}

pub struct Scene {
    pub physics: Physics,
    pub objects: Vec<SceneObject>,
}

/// A sampled placement: where each object starts (its bottom centre) and its yaw.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Placed {
    pub name: String,
    pub position: [f32; 3],
    pub yaw: f32,
}

/// A centre shift of every movable object (layout interventions), and drawer states.
#[derive(Clone, Debug, Default)]
pub struct SceneChanges {
    pub shift: HashMap<String, [f32; 2]>,
    pub set_open: HashMap<String, bool>,
    /// Extra objects (clutter), placed as given.
    pub extra: Vec<(String, Kind, [f32; 2], f32)>,
}

const WALL: f32 = 0.006;

impl Scene {
    /// Builds the scene of `task` with placements drawn from its distribution with `seed`.
    pub fn build(task: &Task, seed: u64, changes: &SceneChanges) -> (Scene, Vec<Placed>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut physics = Physics::new();
        let mut objects: Vec<SceneObject> = Vec::new();
        let mut placed = Vec::new();
        let jitter =
            |rng: &mut ChaCha8Rng, j: f32| if j > 0.0 { rng.random_range(-j..=j) } else { 0.0 };
        for (i, o) in task.objects.iter().enumerate() {
            let spec = o.kind.spec();
            let p = &o.placement;
            let shift = changes.shift.get(&o.name).copied().unwrap_or([0.0; 2]);
            let (mut x, mut y) = (
                p.x + jitter(&mut rng, p.jitter) + shift[0],
                p.y + jitter(&mut rng, p.jitter) + shift[1],
            );
            let yaw = p.yaw + jitter(&mut rng, p.yaw_jitter);
            let mut z = 0.0;
            if let Some(on) = &p.on {
                // Stacked: centred on the support's top, whatever the support's jitter was.
                let s = placed
                    .iter()
                    .find(|s: &&Placed| &s.name == on)
                    .expect("validated: supports come first");
                let support = task.object(on).expect("validated").kind.spec();
                x = s.position[0];
                y = s.position[1];
                z = s.position[2] + support.height();
            }
            let open = changes.set_open.get(&o.name).copied().or(o.open).unwrap_or(false);
            if o.kind == Kind::Drawer && open {
                x -= DRAWER_TRAVEL;
            }
            let body = physics.add_object(&spec, i as u32 + 1, [x, y, z], yaw);
            placed.push(Placed { name: o.name.clone(), position: [x, y, z], yaw });
            objects.push(SceneObject { name: o.name.clone(), spec, id: i as u32 + 1, body, open });
        }
        for (name, kind, [x, y], yaw) in &changes.extra {
            let id = objects.len() as u32 + 1;
            let spec = kind.spec();
            let body = physics.add_object(&spec, id, [*x, *y, 0.0], *yaw);
            placed.push(Placed { name: name.clone(), position: [*x, *y, 0.0], yaw: *yaw });
            objects.push(SceneObject { name: name.clone(), spec, id, body, open: false });
        }
        (Scene { physics, objects }, placed)
    }

    pub fn object(&self, name: &str) -> Option<&SceneObject> {
        self.objects.iter().find(|o| o.name == name)
    }

    pub fn pose(&self, o: &SceneObject) -> (Vec3, Quat) {
        let b = &self.physics.world.bodies[o.body];
        (b.translation(), *b.rotation())
    }

    /// Is any collider of `o` touching the arm? Measured (parry's distance): a pair's contact
    /// manifold also holds predictive points of shapes that are not touching yet.
    pub fn touches_arm(&self, o: &SceneObject) -> bool {
        let w = &self.physics.world;
        w.bodies[o.body].colliders().iter().any(|&c| {
            let mine = &w.colliders[c];
            w.narrow_phase.contact_pairs_with(c).any(|pair| {
                let other = if pair.collider1 == c { pair.collider2 } else { pair.collider1 };
                w.colliders.get(other).is_some_and(|oc| {
                    oc.user_data == u128::from(ARM_ID)
                        && rapier3d::parry::query::distance(
                            mine.position(),
                            mine.shape(),
                            oc.position(),
                            oc.shape(),
                        )
                        .is_ok_and(|d| d.distance < 0.002)
                })
            })
        })
    }

    /// At rest and let go of: what a placement predicate requires.
    fn resting(&self, o: &SceneObject) -> bool {
        self.physics.world.bodies[o.body].linvel().length() < 0.05 && !self.touches_arm(o)
    }

    pub fn holds(&self, p: &Predicate) -> bool {
        let get =
            |n: &str| self.object(n).expect("predicates are validated against the task's objects");
        match p {
            Predicate::In { a, b, region } => {
                let (a, b) = (get(a), get(b));
                self.resting(a) && self.inside(a, b, region.as_deref())
            }
            Predicate::On { a, b } => {
                let (a, b) = (get(a), get(b));
                self.resting(a) && self.on_top(a, b)
            }
            Predicate::NextTo { a, b } => {
                let (a, b) = (get(a), get(b));
                let (d, _) = self.offset(a, b);
                self.resting(a)
                    && self.on_table(a)
                    && d.length() <= radius(&a.spec) + radius(&b.spec) + 0.06
            }
            Predicate::LeftOf { a, b } => self.beside(get(a), get(b), Vec3::Y),
            Predicate::RightOf { a, b } => self.beside(get(a), get(b), -Vec3::Y),
            Predicate::Behind { a, b } => self.beside(get(a), get(b), Vec3::X),
            Predicate::InFrontOf { a, b } => self.beside(get(a), get(b), -Vec3::X),
            Predicate::Open { a } => get(a).open,
            Predicate::Closed { a } => !get(a).open,
        }
    }

    /// Horizontal offset of a's centre from b's, in the world and in b's frame.
    fn offset(&self, a: &SceneObject, b: &SceneObject) -> (Vec3, Vec3) {
        let (ta, _) = self.pose(a);
        let (tb, rb) = self.pose(b);
        let mut d = ta - tb;
        d.z = 0.0;
        (d, rb.inverse() * d)
    }

    fn bottom(&self, o: &SceneObject) -> f32 {
        self.pose(o).0.z
    }

    fn on_table(&self, o: &SceneObject) -> bool {
        self.bottom(o).abs() < 0.02
    }

    fn inside(&self, a: &SceneObject, b: &SceneObject, region: Option<&str>) -> bool {
        let (_, local) = self.offset(a, b);
        let h = b.spec.half_extents();
        let within = if is_round(&b.spec) {
            local.truncate().length() < h[0] - WALL
        } else {
            local.x.abs() < h[0] - WALL && local.y.abs() < h[1] - WALL
        };
        let region_ok = match region {
            Some("front") => local.x < 0.0,
            Some("back") => local.x > 0.0,
            _ => true,
        };
        let rise = self.bottom(a) - self.bottom(b);
        within && region_ok && rise > -0.01 && rise < 2.0 * h[2]
    }

    fn on_top(&self, a: &SceneObject, b: &SceneObject) -> bool {
        let (_, local) = self.offset(a, b);
        let h = b.spec.half_extents();
        let within = if is_round(&b.spec) {
            local.truncate().length() < h[0]
        } else {
            local.x.abs() < h[0] && local.y.abs() < h[1]
        };
        let gap = self.bottom(a) - (self.bottom(b) + b.spec.height());
        within && gap > -0.02 && gap < 0.025
    }

    /// a rests on the table on the `dir` side of b: clear of it along `dir`, roughly level across.
    fn beside(&self, a: &SceneObject, b: &SceneObject, dir: Vec3) -> bool {
        let (d, _) = self.offset(a, b);
        let along = d.dot(dir);
        let across = (d - dir * along).length();
        self.resting(a)
            && self.on_table(a)
            && along > 0.5 * (radius(&a.spec) + radius(&b.spec))
            && along < radius(&a.spec) + radius(&b.spec) + 0.12
            && across < 0.10
    }
}

fn is_round(s: &ObjectSpec) -> bool {
    matches!(s.parts[0].shape, Shape::Cylinder { .. })
}

/// Horizontal radius of an object (half its largest horizontal extent).
pub fn radius(s: &ObjectSpec) -> f32 {
    let h = s.half_extents();
    h[0].max(h[1])
}

/// Tracks a goal over an episode: which predicates hold now and when each first held.
#[derive(Clone, Debug)]
pub struct GoalTracker {
    pub goal: Goal,
    first: Vec<Option<usize>>,
    pub reached_at: Option<usize>,
}

impl GoalTracker {
    pub fn new(goal: Goal) -> Self {
        let n = goal.all.len();
        Self { goal, first: vec![None; n], reached_at: None }
    }

    /// Evaluates after step `step`; true once the goal has been reached.
    pub fn update(&mut self, scene: &Scene, step: usize) -> bool {
        if self.reached_at.is_some() {
            return true;
        }
        let now: Vec<bool> = self.goal.all.iter().map(|p| scene.holds(p)).collect();
        for (f, &h) in self.first.iter_mut().zip(&now) {
            if h && f.is_none() {
                *f = Some(step);
            }
        }
        let in_order = !self.goal.ordered
            || self.first.windows(2).all(|w| matches!((w[0], w[1]), (Some(a), Some(b)) if a < b));
        if now.iter().all(|&h| h) && in_order {
            self.reached_at = Some(step);
        }
        self.reached_at.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::load_dir;

    fn tasks() -> Vec<Task> {
        load_dir(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks"))
            .unwrap()
    }

    #[test]
    fn every_task_starts_settled_with_no_goal_holding() {
        for t in tasks() {
            let (mut s, placed) = Scene::build(&t, 7, &SceneChanges::default());
            for _ in 0..120 {
                s.physics.step();
            }
            for (o, p) in s.objects.iter().zip(&placed) {
                let (pos, _) = s.pose(o);
                let moved = (pos - Vec3::from_array(p.position)).length();
                assert!(moved < 0.01, "{}: {} moved {moved} m while settling", t.name, o.name);
            }
            assert!(
                !GoalTracker::new(t.goal.clone()).update(&s, 0),
                "{}: the clean goal holds at the start",
                t.name
            );
            for b in &t.breaks {
                assert!(
                    !GoalTracker::new(b.goal.clone()).update(&s, 0),
                    "{}: a break goal holds at the start",
                    t.name
                );
            }
        }
    }

    #[test]
    fn placements_are_seeded() {
        let t = &tasks()[0];
        let (_, a) = Scene::build(t, 11, &SceneChanges::default());
        let (_, b) = Scene::build(t, 11, &SceneChanges::default());
        let (_, c) = Scene::build(t, 12, &SceneChanges::default());
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        assert_ne!(format!("{a:?}"), format!("{c:?}"));
    }

    #[test]
    fn predicates_follow_object_poses() {
        let t = tasks().into_iter().find(|t| t.name == "object_milk").unwrap();
        let (mut s, _) = Scene::build(&t, 7, &SceneChanges::default());
        let milk = s.object("milk").unwrap().body;
        let (basket, _) = s.pose(s.object("basket").unwrap());
        // Drop the milk into the basket: In holds once it rests there.
        s.physics.world.bodies[milk].set_translation(basket + Vec3::new(0.0, 0.0, 0.02), true);
        for _ in 0..240 {
            s.physics.step();
        }
        let milk_in = Predicate::In { a: "milk".into(), b: "basket".into(), region: None };
        assert!(s.holds(&milk_in));
        assert!(!s.holds(&Predicate::On { a: "milk".into(), b: "basket".into() }));
        // Beside it on the left (+y).
        s.physics.world.bodies[milk].set_translation(basket + Vec3::new(0.0, 0.15, 0.0), true);
        s.physics.world.bodies[milk].set_linvel(Vec3::ZERO, true);
        for _ in 0..120 {
            s.physics.step();
        }
        assert!(!s.holds(&milk_in));
        assert!(s.holds(&Predicate::LeftOf { a: "milk".into(), b: "basket".into() }));
        assert!(!s.holds(&Predicate::RightOf { a: "milk".into(), b: "basket".into() }));
        assert!(s.holds(&Predicate::NextTo { a: "milk".into(), b: "basket".into() }));
    }
}
