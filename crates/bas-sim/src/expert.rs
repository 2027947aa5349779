//! The scripted expert: privileged access to object poses, it turns a goal into pick-and-place
//! moves (in the goal's order) and each move into TCP waypoints (above, descend, close, lift,
//! carry, lower, open, retreat), emitted as LIBERO-style EE-delta actions. It plans for whichever
//! goal it is given, so it also gives the changed task's expert action for break records.

use crate::SimError;
use crate::catalog::{Kind, ObjectSpec, Shape};
use crate::episode::{Controller, Episode, Outcome, toward};
use crate::intervention::Condition;
use crate::physics::GRIPPER_MAX;
use crate::scene::{Scene, SceneObject, radius};
use crate::task::{Goal, Predicate, Task};
use bas_piper::kinematics::top_down;
use rapier3d::glamx::{DQuat, DVec3, Vec3};
use serde::Serialize;

/// How close the TCP must be to the grasp point before the gripper closes, m.
const GRASP_PRECISION: f64 = 0.002;
/// Distance from the base where top-down grasps are easiest, m.
const COMFORTABLE_REACH: f64 = 0.33;
/// Largest TCP speed, m per control step (0.24 m/s at 20 Hz).
const SPEED: f64 = 0.012;
/// Waypoint reached within this, m.
const REACHED: f64 = 0.006;
/// Steps without TCP motion after which the current waypoint is given up as reached.
const STALL_STEPS: usize = 6;
/// At most this many steps to close on an object.
const CLOSE_STEPS: usize = 24;
const OPEN_STEPS: usize = 6;
/// The finger pads' thickness, m (assets/piper/piper.urdf, link7 and link8).
const PAD_THICKNESS: f32 = 0.02;

#[derive(Clone, Debug, PartialEq)]
enum Place {
    Inside {
        container: String,
        region: Option<String>,
    },
    OnTop {
        support: String,
    },
    /// Beside `of`, in this world direction (None: the freest side).
    Beside {
        of: String,
        dir: Option<Vec3>,
    },
}

#[derive(Clone, Debug)]
struct Move {
    object: String,
    place: Place,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Above,
    Descend,
    Close(usize),
    Lift,
    Carry,
    Lower,
    Open(usize),
    Retreat,
    Done,
}

/// A grasp: TCP position and yaw, the object's bottom below the TCP, and how wide it is there.
#[derive(Clone, Copy, Debug)]
struct Grasp {
    at: DVec3,
    /// TCP minus object centre, horizontally (rim grasps hold the object off-centre).
    offset: DVec3,
    yaw: f64,
    below: f64,
    width: f64,
}

pub struct Expert {
    moves: Vec<Move>,
    current: usize,
    phase: Phase,
    grasp: Option<Grasp>,
    carry_z: f64,
    release: Option<DVec3>,
    /// Where the TCP let go.
    let_go: Option<DVec3>,
    /// Grasps tried again after a miss or a drop.
    pub retries: usize,
    last_opening: f64,
    last_tcp: DVec3,
    stalled: usize,
}

fn moves_for(goal: &Goal) -> Vec<Move> {
    goal.all
        .iter()
        .filter_map(|p| {
            let (object, place) = match p {
                Predicate::In { a, b, region } => {
                    (a, Place::Inside { container: b.clone(), region: region.clone() })
                }
                Predicate::On { a, b } => (a, Place::OnTop { support: b.clone() }),
                Predicate::NextTo { a, b } => (a, Place::Beside { of: b.clone(), dir: None }),
                Predicate::LeftOf { a, b } => {
                    (a, Place::Beside { of: b.clone(), dir: Some(Vec3::Y) })
                }
                Predicate::RightOf { a, b } => {
                    (a, Place::Beside { of: b.clone(), dir: Some(-Vec3::Y) })
                }
                Predicate::Behind { a, b } => {
                    (a, Place::Beside { of: b.clone(), dir: Some(Vec3::X) })
                }
                Predicate::InFrontOf { a, b } => {
                    (a, Place::Beside { of: b.clone(), dir: Some(-Vec3::X) })
                }
                Predicate::Open { .. } | Predicate::Closed { .. } => return None,
            };
            Some(Move { object: object.clone(), place })
        })
        .collect()
}

/// Wraps a grasp yaw to [-pi/2, pi/2] (the gripper is symmetric), keeping joint 6 central.
fn wrap_half(yaw: f64) -> f64 {
    let mut y = yaw;
    while y > std::f64::consts::FRAC_PI_2 {
        y -= std::f64::consts::PI;
    }
    while y < -std::f64::consts::FRAC_PI_2 {
        y += std::f64::consts::PI;
    }
    y
}

/// A stall ends the current waypoint once: the count restarts with the next one, or the arm,
/// still at rest as it turns toward the new waypoint, would skip that one too.
fn take_stall(stalled: &mut bool, count: &mut usize) -> bool {
    let was = std::mem::take(stalled);
    if was {
        *count = 0;
    }
    was
}

fn yaw_of(q: DQuat) -> f64 {
    let (_, _, z) = q.to_euler(rapier3d::glamx::EulerRot::XYZ);
    z
}

fn is_bowl(s: &ObjectSpec) -> bool {
    matches!(s.kind, Kind::BlackBowl | Kind::Ramekin)
}

impl Expert {
    pub fn new(goal: &Goal) -> Self {
        Self {
            moves: moves_for(goal),
            current: 0,
            phase: Phase::Above,
            grasp: None,
            carry_z: 0.0,
            release: None,
            let_go: None,
            retries: 0,
            last_opening: 0.0,
            last_tcp: DVec3::ZERO,
            stalled: 0,
        }
    }

    pub fn finished(&self) -> bool {
        self.current >= self.moves.len()
    }

    fn grasp_of(scene: &Scene, o: &SceneObject) -> Grasp {
        let (t, r) = scene.pose(o);
        let (t, r) = (t.as_dvec3(), r.as_dquat());
        let h = o.spec.half_extents().map(f64::from);
        let top = t.z + 2.0 * h[2];
        if is_bowl(&o.spec) {
            // Rim grasp, one finger inside the wall and one outside, fingers closing across it.
            // Of four points around the rim, the one free of neighbours nearest a comfortable reach
            // (close to the base the folded arm meets the table).
            let toward = (-t.y).atan2(-t.x);
            let clear = |p: DVec3| {
                scene.objects.iter().filter(|x| x.name != o.name).all(|x| {
                    (scene.pose(x).0.as_dvec3() - p).truncate().length()
                        > f64::from(radius(&x.spec)) + 0.03
                })
            };
            let (at, u) = [
                0.0,
                std::f64::consts::PI,
                std::f64::consts::FRAC_PI_2,
                -std::f64::consts::FRAC_PI_2,
            ]
            .into_iter()
            .map(|d| {
                let u = DVec3::new((toward + d).cos(), (toward + d).sin(), 0.0);
                (DVec3::new(t.x, t.y, top - 0.012) + u * (h[0] - 0.003), u)
            })
            .min_by(|a, b| {
                let cost = |(p, _): &(DVec3, DVec3)| {
                    (p.truncate().length() - COMFORTABLE_REACH).abs()
                        + if clear(*p) { 0.0 } else { 1.0 }
                };
                cost(a).total_cmp(&cost(b))
            })
            .expect("four candidates");
            // "width" 2 cm: the pads open 4 cm around a 6 mm wall, forgiving a centimetre of error.
            return Grasp {
                at,
                offset: at - DVec3::new(t.x, t.y, at.z),
                yaw: wrap_half((-u.x).atan2(u.y)),
                below: at.z - t.z,
                width: 0.02,
            };
        }
        let z = (top - 0.035).max(0.015);
        let (yaw, width) = match o.spec.parts[0].shape {
            Shape::Cylinder { radius, .. } => (0.0, 2.0 * f64::from(radius)),
            // Across the narrow side: local y when x is the long one.
            Shape::Cuboid(_) if h[0] >= h[1] => (wrap_half(yaw_of(r)), 2.0 * h[1]),
            Shape::Cuboid(_) => (wrap_half(yaw_of(r) + std::f64::consts::FRAC_PI_2), 2.0 * h[0]),
        };
        Grasp { at: DVec3::new(t.x, t.y, z), offset: DVec3::ZERO, yaw, below: z - t.z, width }
    }

    /// Where the carried object goes: its centre's x, y and the TCP's release height.
    fn release_of(&self, scene: &Scene, o: &SceneObject, place: &Place, g: &Grasp) -> DVec3 {
        let get = |n: &str| scene.object(n).expect("goal objects are validated");
        match place {
            Place::Inside { container, region } => {
                let c = get(container);
                let (t, r) = scene.pose(c);
                let h = c.spec.half_extents();
                let shift = match region.as_deref() {
                    Some("front") => -h[0] / 2.0,
                    Some("back") => h[0] / 2.0,
                    _ => 0.0,
                };
                // The open pads reach past the object (1 cm each side, 2 cm thick). Spots keep
                // them clear of the walls, so the object is lowered to the floor rather than
                // dropped from above the rim (a dropped can lands on its edge and wobbles).
                let reach = radius(&o.spec).max((g.width as f32 + 0.02) / 2.0 + PAD_THICKNESS);
                let room = |half: f32| half - 0.012 - reach - 0.005;
                let half_x = if region.is_some() { h[0] / 2.0 } else { h[0] };
                let lowered = room(half_x) >= 0.0 && room(h[1]) >= 0.0;
                let (qx, qy) = (room(half_x).max(0.0), room(h[1]).max(0.0));
                // The container's (compartment's) centre, then its corners; the centre only when
                // nothing else of the goal goes into this container.
                let shared = self.moves.iter().filter(|m| matches!(&m.place, Place::Inside { container: c2, .. } if c2 == container)).count() > 1;
                let spots: Vec<Vec3> = [(0.0, 0.0), (qx, qy), (-qx, -qy), (qx, -qy), (-qx, qy)]
                    .into_iter()
                    .skip(usize::from(shared))
                    .map(|(x, y)| Vec3::new(shift + x, y, 0.0))
                    .collect();
                // The first spot farthest from what is already inside.
                let inside: Vec<Vec3> = scene
                    .objects
                    .iter()
                    .filter(|x| x.name != o.name && x.name != c.name)
                    .map(|x| scene.pose(x).0)
                    .filter(|p| {
                        (r.inverse() * (*p - t))
                            .truncate()
                            .abs()
                            .cmple(rapier3d::glamx::Vec2::new(h[0], h[1]))
                            .all()
                    })
                    .collect();
                let clearance = |s: &Vec3| {
                    inside
                        .iter()
                        .map(|p| (t + r * *s - *p).truncate().length())
                        .fold(f32::MAX, f32::min)
                };
                let best = spots
                    .iter()
                    .min_by(|a, b| clearance(b).total_cmp(&clearance(a)))
                    .copied()
                    .unwrap_or(Vec3::ZERO);
                let xy = t + r * best;
                let rim = f64::from(t.z + 2.0 * h[2]);
                let floor = f64::from(t.z) + 0.012;
                let z = if lowered {
                    floor + g.below + 0.005
                } else {
                    (floor + g.below).max(rim + 0.02)
                };
                DVec3::new(f64::from(xy.x), f64::from(xy.y), z)
            }
            Place::OnTop { support } => {
                let s = get(support);
                let (t, _) = scene.pose(s);
                DVec3::new(
                    f64::from(t.x),
                    f64::from(t.y),
                    f64::from(t.z + s.spec.height()) + 0.01 + g.below,
                )
            }
            Place::Beside { of, dir } => {
                let b = get(of);
                let (tb, _) = scene.pose(b);
                let dist = radius(&o.spec) + radius(&b.spec) + 0.025;
                let dir = dir.unwrap_or_else(|| Self::freest_side(scene, o, b, dist));
                let p = tb + dir * dist;
                DVec3::new(f64::from(p.x), f64::from(p.y), 0.01 + g.below)
            }
        }
    }

    /// Of left and right, the side of `b` farthest from every other object.
    fn freest_side(scene: &Scene, o: &SceneObject, b: &SceneObject, dist: f32) -> Vec3 {
        let (tb, _) = scene.pose(b);
        let clearance = |d: Vec3| {
            let p = tb + d * dist;
            scene
                .objects
                .iter()
                .filter(|x| x.name != o.name && x.name != b.name)
                .map(|x| (scene.pose(x).0 - p).truncate().length() - radius(&x.spec))
                .fold(f32::MAX, f32::min)
        };
        [Vec3::Y, -Vec3::Y]
            .into_iter()
            .max_by(|a, b| clearance(*a).total_cmp(&clearance(*b)))
            .expect("three sides")
    }

    /// TCP height that carries the object's bottom 3 cm over everything near the path.
    fn carry_height(scene: &Scene, o: &SceneObject, g: &Grasp, to: DVec3) -> f64 {
        let (a, b) = (g.at.truncate(), to.truncate());
        let near_path = |p: rapier3d::glamx::DVec2, r: f64| {
            let ab = b - a;
            let t = if ab.length_squared() > 0.0 {
                ((p - a).dot(ab) / ab.length_squared()).clamp(0.0, 1.0)
            } else {
                0.0
            };
            (a + ab * t - p).length() < r + f64::from(radius(&o.spec)) + 0.05
        };
        let tallest = scene
            .objects
            .iter()
            .filter(|x| x.name != o.name)
            .filter(|x| {
                let (t, _) = scene.pose(x);
                near_path(t.truncate().as_dvec2(), f64::from(radius(&x.spec)))
            })
            .map(|x| f64::from(scene.pose(x).0.z + x.spec.height()))
            .fold(0.0, f64::max);
        (tallest + 0.03 + g.below).max(g.at.z + 0.06)
    }

    /// Runs a fresh episode of `task` under `condition` with the expert for the episode's own
    /// goal until it ends; returns the finished episode.
    pub fn solve(
        task: &crate::task::Task,
        condition: crate::intervention::Condition,
        seed: u64,
    ) -> Result<Episode, SimError> {
        let (mut ep, _) = Episode::reset(task, condition, seed)?;
        let mut ex = Expert::new(&ep.applied.goal.clone());
        while !ep.done {
            let a = ex.act(&ep);
            ep.step(&a, crate::episode::Controller::EeDelta)?;
        }
        Ok(ep)
    }

    /// Acts on `ep` for up to `steps` control steps, fewer if the episode ends first.
    pub fn advance(&mut self, ep: &mut Episode, steps: usize) -> Result<(), SimError> {
        for _ in 0..steps {
            if ep.done {
                break;
            }
            let a = self.act(ep);
            ep.step(&a, Controller::EeDelta)?;
        }
        Ok(())
    }

    /// Is the object still in the hand: between the pads as grasped, not hanging lower?
    fn holds(&self, ep: &Episode, o: &SceneObject, g: &Grasp) -> bool {
        let (tcp, _) = ep.tcp();
        let (c, _) = ep.scene.pose(o);
        let c = c.as_dvec3();
        let off = DVec3::new(tcp.x - c.x, tcp.y - c.y, 0.0);
        let opening = ep.scene.physics.arm.opening(&ep.scene.physics.world);
        // Loose: a rim-held bowl tilts and swings in the hand without being lost.
        (off - g.offset).length() < 0.06 && tcp.z - c.z < g.below + 0.08 && opening > 0.001
    }

    /// The next action (EE-delta) for the episode's current state.
    pub fn act(&mut self, ep: &Episode) -> [f32; 7] {
        const OPEN: f32 = -1.0;
        const CLOSED: f32 = 1.0;
        let tcp = ep.tcp();
        let Some(mv) = self.moves.get(self.current).cloned() else {
            return [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, OPEN];
        };
        let scene = &ep.scene;
        let o = scene.object(&mv.object).expect("goal objects are validated");
        if self.grasp.is_none() {
            let g = Self::grasp_of(scene, o);
            let to = self.release_of(scene, o, &mv.place, &g);
            self.carry_z = Self::carry_height(scene, o, &g, to);
            self.grasp = Some(g);
        }
        let g = self.grasp.expect("set above");
        let rot = top_down(g.yaw);
        // The TCP over the release spot, corrected by how the object now hangs in the grasp
        // (a rim-held bowl swings off its grasp offset while carried).
        let (oc, _) = scene.pose(o);
        let hang = DVec3::new(tcp.0.x - f64::from(oc.x), tcp.0.y - f64::from(oc.y), 0.0);
        let over_spot = |spot: DVec3| spot + hang;
        // Open only a little wider than the object, so the pads do not sweep its neighbours.
        let open = (1.0 - 2.0 * ((g.width + 0.02).min(GRIPPER_MAX) / GRIPPER_MAX)) as f32;
        // A waypoint the arm cannot get closer to (out of reach, blocked) counts as reached
        // once the TCP has stalled for a few steps, so the script never deadlocks.
        let holding_still = matches!(self.phase, Phase::Close(_) | Phase::Open(_));
        if (tcp.0 - self.last_tcp).length() < 0.001 && !holding_still {
            self.stalled += 1;
        } else {
            self.stalled = 0;
        }
        self.last_tcp = tcp.0;
        let mut stalled = self.stalled >= STALL_STEPS;
        let reached = |p: DVec3| (p - tcp.0).length() < REACHED;
        // Slow for the last few centimetres, where the pads pass the object.
        let go = |p: DVec3, grip: f32| {
            toward(tcp, p, rot, if (p - tcp.0).length() < 0.03 { SPEED / 2.0 } else { SPEED }, grip)
        };
        let above = DVec3::new(g.at.x, g.at.y, self.carry_z);
        loop {
            match self.phase {
                Phase::Above => {
                    if reached(above) || take_stall(&mut stalled, &mut self.stalled) {
                        self.phase = Phase::Descend;
                        continue;
                    }
                    return go(above, open);
                }
                Phase::Descend => {
                    // Centred to 2 mm before closing: a pad that touches first pushes a tall
                    // bottle over long before the other arrives.
                    if (g.at - tcp.0).length() < GRASP_PRECISION
                        || take_stall(&mut stalled, &mut self.stalled)
                    {
                        self.phase = Phase::Close(0);
                        continue;
                    }
                    return go(g.at, open);
                }
                Phase::Close(n) if n < CLOSE_STEPS => {
                    // Until the pads have stopped on the object (the drive closes at a finite speed).
                    let opening = ep.scene.physics.arm.opening(&ep.scene.physics.world);
                    let settled = n >= 4 && (opening - self.last_opening).abs() < 3e-4;
                    self.last_opening = opening;
                    self.phase =
                        if settled { Phase::Close(CLOSE_STEPS) } else { Phase::Close(n + 1) };
                    return go(g.at, CLOSED);
                }
                Phase::Close(_) => self.phase = Phase::Lift,
                Phase::Lift | Phase::Carry | Phase::Lower if !self.holds(ep, o, &g) => {
                    // Missed or dropped it: open, and grasp again from above where it now is.
                    self.retries += 1;
                    self.phase = Phase::Above;
                    self.grasp = None;
                    self.release = None;
                    return go(tcp.0 + DVec3::new(0.0, 0.0, SPEED), -1.0);
                }
                Phase::Lift => {
                    if reached(above) || take_stall(&mut stalled, &mut self.stalled) {
                        // The destination may have moved (bumped): plan the release now.
                        let to = self.release_of(scene, o, &mv.place, &g);
                        self.release = Some(to);
                        self.phase = Phase::Carry;
                        continue;
                    }
                    return go(above, CLOSED);
                }
                Phase::Carry => {
                    let to = over_spot(self.release.expect("planned at lift"));
                    let over = DVec3::new(to.x, to.y, self.carry_z);
                    if reached(over) || take_stall(&mut stalled, &mut self.stalled) {
                        self.phase = Phase::Lower;
                        continue;
                    }
                    return go(over, CLOSED);
                }
                Phase::Lower => {
                    let to = over_spot(self.release.expect("planned at lift"));
                    if reached(to) || take_stall(&mut stalled, &mut self.stalled) {
                        self.phase = Phase::Open(0);
                        continue;
                    }
                    return go(to, CLOSED);
                }
                Phase::Open(n) if n < OPEN_STEPS => {
                    self.phase = Phase::Open(n + 1);
                    let at = *self.let_go.get_or_insert(tcp.0);
                    return go(at, open);
                }
                Phase::Open(_) => self.phase = Phase::Retreat,
                Phase::Retreat => {
                    let to = self.let_go.expect("set while opening");
                    let up = DVec3::new(to.x, to.y, self.carry_z.max(to.z + 0.06));
                    if reached(up) || take_stall(&mut stalled, &mut self.stalled) {
                        self.phase = Phase::Done;
                        continue;
                    }
                    return go(up, open);
                }
                Phase::Done => {
                    self.current += 1;
                    self.phase = Phase::Above;
                    self.grasp = None;
                    self.release = None;
                    self.let_go = None;
                    return self.act(ep);
                }
            }
        }
    }
}

/// A fresh episode of `task` under the condition `condition` names (`clean`, `control[:K]`,
/// `break[:FAMILY]`, a preserving family, ...: [`Condition`]'s `FromStr`), with the expert for
/// the episode's own goal.
pub fn start(task: &Task, condition: &str, seed: u64) -> Result<(Episode, Expert), SimError> {
    let condition: Condition = condition.parse()?;
    let (ep, _) = Episode::reset(task, condition, seed)?;
    let expert = Expert::new(&ep.applied.goal);
    Ok((ep, expert))
}

/// One seeded episode of a task for the expert (`bas sim render` and `record`).
// The field docs are --help text (`control[:K]`), not rustdoc links.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct EpisodeSpec {
    #[cfg_attr(feature = "cli", command(flatten))]
    pub tasks: crate::task::TaskDir,
    #[cfg_attr(feature = "cli", arg(long, default_value = "object_milk"))]
    pub task: String,
    /// clean, control[:K], break[:FAMILY], or a preserving family (illumination, style, clutter,
    /// noise_margin, noise_hard, viewpoint, layout, paraphrase, redundant).
    #[cfg_attr(feature = "cli", arg(long, default_value = "clean"))]
    pub condition: String,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 7))]
    pub seed: u64,
    /// Image size (square), pixels.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 256))]
    pub size: u32,
}

impl EpisodeSpec {
    /// The episode and its expert, as [`start`].
    pub fn start(&self) -> Result<(Episode, Expert), SimError> {
        let all = self.tasks.load()?;
        start(crate::task::find(&all, &self.task)?, &self.condition, self.seed)
    }
}

/// The expert's record on one task over seeded episodes. A success is an episode that ended in
/// [`Outcome::Success`], or on a break [`Outcome::New`] (the expert plans for the changed goal).
#[derive(Clone, Debug, Serialize)]
pub struct TaskSuccess {
    pub task: String,
    pub suite: String,
    pub success: u64,
    pub episodes: u64,
    /// `success / episodes` (NaN for no episodes).
    pub rate: f64,
    /// Mean steps of the successful episodes (NaN when none succeeded).
    pub mean_steps: f64,
    pub failed_seeds: Vec<u64>,
}

/// One line per task and a total (what `bas sim expert` prints); a NaN rate shows as 0.
pub fn success_table(rows: &[TaskSuccess]) -> String {
    let mut s = String::new();
    for r in rows {
        let (rate, steps) = (100.0 * r.rate.max(0.0), r.mean_steps);
        let (task, ok, n) = (&r.task, r.success, r.episodes);
        s += &format!("{task:46} {ok}/{n}  {rate:5.1}%  mean steps {steps:5.1}\n");
    }
    let ok: u64 = rows.iter().map(|r| r.success).sum();
    let total: u64 = rows.iter().map(|r| r.episodes).sum();
    s + &format!("all: {ok}/{total} ({:.1}%)\n", 100.0 * ok as f64 / total.max(1) as f64)
}

/// Runs the expert on `episodes` episodes of each task under `condition`, seeds `first_seed`,
/// `first_seed + 1`, ...; calls `progress` after every episode.
pub fn success_rate(
    tasks: &[&Task],
    condition: Condition,
    first_seed: u64,
    episodes: u64,
    mut progress: impl FnMut(),
) -> Result<Vec<TaskSuccess>, SimError> {
    let mut rows = Vec::with_capacity(tasks.len());
    for t in tasks {
        let (mut success, mut failed, mut steps) = (0u64, Vec::new(), Vec::new());
        for k in 0..episodes {
            let seed = first_seed + k;
            let ep = Expert::solve(t, condition, seed)?;
            if matches!(ep.outcome(), Outcome::Success | Outcome::New) {
                success += 1;
                steps.push(ep.steps);
            } else {
                failed.push(seed);
            }
            progress();
        }
        let mean_steps = if steps.is_empty() {
            f64::NAN
        } else {
            steps.iter().sum::<usize>() as f64 / steps.len() as f64
        };
        rows.push(TaskSuccess {
            task: t.name.clone(),
            suite: t.suite.clone(),
            success,
            episodes,
            rate: success as f64 / episodes as f64,
            mean_steps,
            failed_seeds: failed,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::load_dir;

    /// Runs the expert for the episode's own goal; returns the outcome and steps.
    fn run(task: &crate::task::Task, condition: Condition, seed: u64) -> (Outcome, usize) {
        let ep = Expert::solve(task, condition, seed).unwrap();
        (ep.outcome(), ep.steps)
    }

    #[test]
    fn the_expert_solves_the_clean_tasks() {
        // CI size, a regression guard: 5 seeded episodes per clean task, at least 4 of them and 98% of
        // all succeed. The 50-episode rates are measured by `bas sim expert` (docs/simulator.md).
        let tasks =
            load_dir(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks"))
                .unwrap();
        let (mut ok, mut n) = (0, 0);
        let mut weak = Vec::new();
        for t in &tasks {
            let wins =
                (0..5).filter(|k| run(t, Condition::Clean, 1000 + k).0 == Outcome::Success).count();
            if wins < 4 {
                weak.push(format!("{} {wins}/5", t.name));
            }
            ok += wins;
            n += 5;
        }
        assert!(
            ok * 100 >= n * 98 && weak.is_empty(),
            "expert success {ok}/{n}; below 4/5: {weak:?}"
        );
    }

    #[test]
    fn the_expert_reaches_the_changed_goal_of_a_break() {
        let tasks =
            load_dir(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks"))
                .unwrap();
        let t = tasks.iter().find(|t| t.name == "family_destination_ketchup").unwrap();
        let (out, _) = run(t, Condition::Break(None), 7);
        assert_eq!(
            out,
            Outcome::New,
            "planning for the changed goal puts the ketchup on the plate"
        );
        let t = tasks.iter().find(|t| t.name == "object_milk").unwrap();
        assert_eq!(
            run(t, Condition::Break(None), 7).0,
            Outcome::New,
            "the swapped target goes into the basket"
        );
    }

    fn shipped(name: &str) -> Task {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks");
        load_dir(&dir).unwrap().into_iter().find(|t| t.name == name).unwrap()
    }

    #[test]
    fn start_parses_the_condition_and_advance_stops_at_the_end() {
        let milk = shipped("object_milk");
        let e = start(&milk, "break:colour", 7).err().expect("an unknown family is refused");
        assert!(
            matches!(&e, SimError::Condition(m) if m.contains("unknown break family `colour`"))
        );
        let e = start(&milk, "break:subgoal_order", 7).err().expect("milk has no such break");
        assert!(
            matches!(&e, SimError::Missing { missing, .. } if missing == "no subgoal_order break"),
            "{e}"
        );
        let (mut ep, mut ex) = start(&milk, "break", 7).unwrap();
        assert_eq!(ep.applied.condition, Condition::Break(None));
        assert_ne!(ep.applied.goal, milk.goal, "the expert is for the changed goal");
        ex.advance(&mut ep, 5).unwrap();
        assert_eq!((ep.steps, ep.done), (5, false));
        ex.advance(&mut ep, usize::MAX).unwrap();
        assert!(ep.done && ep.steps < milk.max_steps, "{} steps", ep.steps);
        assert_eq!(ep.outcome(), Outcome::New);
        let steps = ep.steps;
        ex.advance(&mut ep, 3).unwrap();
        assert_eq!(ep.steps, steps, "a finished episode is not stepped");
    }

    #[test]
    fn success_rate_counts_goals_reached_and_names_the_failed_seeds() {
        let milk = shipped("object_milk");
        // On a break, reaching the changed goal (New) is the expert's success.
        let mut calls = 0;
        let r = success_rate(&[&milk], Condition::Break(None), 7, 1, || calls += 1).unwrap();
        assert_eq!((r[0].success, r[0].episodes, r[0].rate), (1, 1, 1.0));
        assert_eq!(r[0].mean_steps, run(&milk, Condition::Break(None), 7).1 as f64);
        assert!(r[0].failed_seeds.is_empty());
        // A step budget no episode can finish in: every seed fails.
        let mut short = milk.clone();
        short.max_steps = 2;
        let r = success_rate(&[&milk, &short], Condition::Clean, 40, 2, || calls += 1).unwrap();
        assert_eq!(calls, 1 + 4, "progress after every episode");
        assert_eq!((r[0].task.as_str(), r[0].suite.as_str()), ("object_milk", "libero_object"));
        let solved: Vec<_> = (40..42).map(|s| run(&milk, Condition::Clean, s)).collect();
        let wins: Vec<_> = solved.iter().filter(|o| o.0 == Outcome::Success).collect();
        assert_eq!(r[0].success, wins.len() as u64);
        assert_eq!(r[0].success + r[0].failed_seeds.len() as u64, 2);
        if !wins.is_empty() {
            let mean = wins.iter().map(|o| o.1).sum::<usize>() as f64 / wins.len() as f64;
            assert_eq!(r[0].mean_steps, mean);
        }
        assert_eq!((r[1].success, r[1].rate), (0, 0.0));
        assert_eq!(r[1].failed_seeds, [40, 41]);
        assert!(r[1].mean_steps.is_nan(), "no successful episode, no mean");
    }
}
