//! The paper's interventions as typed, seeded transforms of a clean episode. Preserving ones keep
//! the task's meaning and change how it looks or is worded: illumination, style, background, clutter, noise
//! (margin and hard band), layout/viewpoint, wording (paraphrase, redundant). Breaking ones change
//! the meaning: target object, destination, spatial relation, subgoal order, executability. Each
//! application records what it changed.

use crate::SimError;
use crate::catalog::Kind;
use crate::scene::SceneChanges;
use crate::task::{BreakFamily, Goal, Task};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::str::FromStr;

/// Preserving families: same meaning, other appearance or wording.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Preserving {
    Illumination,
    Style,
    /// The table's colour and texture only (LIBERO-Plus's background-texture shift): the arm and
    /// every object keep their look, so this is the shift Eq. 5's probe view can undo.
    Background,
    Clutter,
    NoiseMargin,
    NoiseHard,
    Viewpoint,
    Layout,
    Paraphrase,
    Redundant,
}

impl Preserving {
    pub const ALL: [Preserving; 10] = [
        Self::Illumination,
        Self::Style,
        Self::Background,
        Self::Clutter,
        Self::NoiseMargin,
        Self::NoiseHard,
        Self::Viewpoint,
        Self::Layout,
        Self::Paraphrase,
        Self::Redundant,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Illumination => "illumination",
            Self::Style => "style",
            Self::Background => "background",
            Self::Clutter => "clutter",
            Self::NoiseMargin => "noise_margin",
            Self::NoiseHard => "noise_hard",
            Self::Viewpoint => "viewpoint",
            Self::Layout => "layout",
            Self::Paraphrase => "paraphrase",
            Self::Redundant => "redundant",
        }
    }

    /// Does it change what the camera sees (so the probe view can undo it)?
    pub fn is_visual(self) -> bool {
        !matches!(self, Self::Paraphrase | Self::Redundant)
    }
}

/// The condition an episode runs under.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    Clean,
    /// A control rewording (an index into the task's list; None: drawn from the seed).
    Control(Option<usize>),
    /// The task's break of this family (None: its first break).
    Break(Option<BreakFamily>),
    Preserve(Preserving),
    /// A break seen through a visual shift: the 2 x 2 gate design's fourth cell, where the probe
    /// view undoes the shift but the meaning changed, so the gate must stay shut.
    BreakUnder(Option<BreakFamily>, Preserving),
}

impl FromStr for Condition {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, SimError> {
        parse_condition(s).map_err(SimError::Condition)
    }
}

/// `clean`, `control[:K]`, `break[:FAMILY]`, a preserving family name, or
/// `break[:FAMILY]+VISUAL` (a break under a visual preserving shift); the message names what was
/// wrong and what was expected.
fn parse_condition(s: &str) -> Result<Condition, String> {
    if let Some((b, v)) = s.split_once('+') {
        let visual = match v.parse::<Condition>() {
            Ok(Condition::Preserve(p)) if p.is_visual() => p,
            _ => {
                return Err(format!(
                    "condition `{s}`: after `+` expected a visual preserving family ({})",
                    Preserving::ALL
                        .iter()
                        .filter(|p| p.is_visual())
                        .map(|p| p.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            }
        };
        return match b.parse::<Condition>() {
            Ok(Condition::Break(f)) => Ok(Condition::BreakUnder(f, visual)),
            _ => Err(format!("condition `{s}`: before `+` expected break[:FAMILY]")),
        };
    }
    let (head, arg) = s.split_once(':').map_or((s, None), |(h, a)| (h, Some(a)));
    let families = "target_object, destination, spatial_relation, subgoal_order, executability";
    Ok(match (head, arg) {
        ("clean", None) => Condition::Clean,
        ("control", None) => Condition::Control(None),
        ("control", Some(k)) => Condition::Control(Some(
            k.parse().map_err(|_| format!("condition `{s}`: control:K takes a rewording index"))?,
        )),
        ("break", None) => Condition::Break(None),
        ("break", Some(f)) => Condition::Break(Some(match f {
            "target_object" => BreakFamily::TargetObject,
            "destination" => BreakFamily::Destination,
            "spatial_relation" => BreakFamily::SpatialRelation,
            "subgoal_order" => BreakFamily::SubgoalOrder,
            "executability" => BreakFamily::Executability,
            other => {
                return Err(format!(
                    "condition `{s}`: unknown break family `{other}`, expected one of {families}"
                ));
            }
        })),
        (p, None) => match Preserving::ALL.iter().find(|f| f.name() == p) {
            Some(&f) => Condition::Preserve(f),
            None => {
                return Err(format!(
                    "unknown condition `{s}`: expected clean, control[:K], break[:FAMILY] ({families}) or one of {}",
                    Preserving::ALL.map(|f| f.name()).join(", ")
                ));
            }
        },
        _ => return Err(format!("condition `{s}`: `{head}` takes no argument")),
    })
}

impl std::fmt::Display for Condition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Condition::Clean => write!(f, "clean"),
            Condition::Control(None) => write!(f, "control"),
            Condition::Control(Some(k)) => write!(f, "control:{k}"),
            Condition::Break(None) => write!(f, "break"),
            Condition::Break(Some(b)) => write!(f, "break:{}", b.name()),
            Condition::Preserve(p) => write!(f, "{}", p.name()),
            Condition::BreakUnder(b, p) => write!(f, "{}+{}", Condition::Break(*b), p.name()),
        }
    }
}

/// How the frame is made to look: light, object colours/textures, camera, pixel noise.
#[derive(Clone, Debug, Serialize)]
pub struct Appearance {
    /// Multiplies the light (1 = the clean scene's).
    pub light_intensity: f32,
    /// Multiplies the light colour.
    pub light_tint: [f32; 3],
    /// Style: a palette seed (object colours hue-rotated, procedural textures) or none.
    pub style_seed: Option<u64>,
    /// Background: a palette seed for the table alone, or none.
    pub background_seed: Option<u64>,
    /// Camera eye and target offsets, m.
    pub eye_offset: [f32; 3],
    pub target_offset: [f32; 3],
    /// Gaussian pixel noise standard deviation (of 255) and its seed.
    pub noise_sigma: f32,
    pub noise_seed: u64,
}

impl Default for Appearance {
    fn default() -> Self {
        Self {
            light_intensity: 1.0,
            light_tint: [1.0; 3],
            style_seed: None,
            background_seed: None,
            eye_offset: [0.0; 3],
            target_offset: [0.0; 3],
            noise_sigma: 0.0,
            noise_seed: 0,
        }
    }
}

/// A condition applied to a task with a seed: everything the episode needs, and what changed.
#[derive(Clone, Debug, Serialize)]
pub struct Applied {
    pub condition: Condition,
    pub instruction: String,
    /// The goal this episode is for (the clean goal unless the meaning changed).
    pub goal: Goal,
    /// The break family when the meaning changed.
    pub family: Option<BreakFamily>,
    #[serde(skip)]
    pub scene: SceneChanges,
    pub appearance: Appearance,
    /// What the intervention changed, for the record.
    pub changes: Vec<String>,
}

/// Noise bands: margin = still readable, hard = heavy (sigma of 255).
pub const NOISE_MARGIN: (f32, f32) = (8.0, 16.0);
pub const NOISE_HARD: (f32, f32) = (24.0, 40.0);

impl Applied {
    pub fn new(task: &Task, condition: Condition, seed: u64) -> Result<Self, SimError> {
        // Its own stream, so an intervention's draws do not shift the scene's placements.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let mut a = Applied {
            condition,
            instruction: task.instructions.clean.clone(),
            goal: task.goal.clone(),
            family: None,
            scene: SceneChanges::default(),
            appearance: Appearance::default(),
            changes: Vec::new(),
        };
        match condition {
            Condition::Clean => {}
            Condition::Control(k) => a.reword(task, k, &mut rng)?,
            Condition::Break(family) => a.break_task(task, family)?,
            Condition::Preserve(p) => a.preserve(task, p, &mut rng)?,
            Condition::BreakUnder(family, p) => {
                a.break_task(task, family)?;
                a.preserve(task, p, &mut rng)?;
            }
        }
        Ok(a)
    }

    /// The task's break of `family` (None: its first): its instruction, goal and scene changes.
    fn break_task(&mut self, task: &Task, family: Option<BreakFamily>) -> Result<(), SimError> {
        let b = match family {
            Some(f) => task
                .breaks
                .iter()
                .find(|b| b.family == f)
                .ok_or_else(|| missing(task, format!("no {} break", f.name())))?,
            None => task.breaks.first().ok_or_else(|| missing(task, "no break".into()))?,
        };
        self.instruction = b.instruction.clone();
        self.goal = b.goal.clone();
        self.family = Some(b.family);
        self.scene.set_open = b.set_open.clone();
        self.changes.push(format!("{} break: {:?}", b.family.name(), b.instruction));
        for (d, open) in &b.set_open {
            self.changes.push(format!("{d} {}", if *open { "opened" } else { "closed" }));
        }
        Ok(())
    }

    /// A preserving intervention: the scene, appearance or wording changes of `p`.
    fn preserve(
        &mut self,
        task: &Task,
        p: Preserving,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), SimError> {
        let pick = |rng: &mut ChaCha8Rng, v: &[String], what: &str| -> Result<String, SimError> {
            if v.is_empty() {
                return Err(missing(task, format!("no {what} instructions")));
            }
            Ok(v[rng.random_range(0..v.len())].clone())
        };
        match p {
            Preserving::Illumination => {
                let dim = rng.random_bool(0.5);
                self.appearance.light_intensity =
                    if dim { rng.random_range(0.35..0.6) } else { rng.random_range(1.5..2.0) };
                let tint = [
                    rng.random_range(0.75..1.0),
                    rng.random_range(0.75..1.0),
                    rng.random_range(0.75..1.0),
                ];
                self.appearance.light_tint = tint;
                self.changes.push(format!(
                    "light x{:.2}, tint {:.2?}",
                    self.appearance.light_intensity, tint
                ));
            }
            Preserving::Style => {
                let s = rng.random();
                self.appearance.style_seed = Some(s);
                self.changes.push(format!("palette and textures swapped (style seed {s})"));
            }
            Preserving::Background => {
                let s = rng.random();
                self.appearance.background_seed = Some(s);
                self.changes.push(format!("table colour and texture swapped (seed {s})"));
            }
            Preserving::Clutter => {
                let used: Vec<Kind> = task.objects.iter().map(|o| o.kind).collect();
                let spare: Vec<Kind> =
                    Kind::GROCERIES.into_iter().filter(|k| !used.contains(k)).collect();
                let n = rng.random_range(2..=3).min(spare.len());
                // The perimeter: the far edge and the two side edges of the reachable table.
                let spots = [
                    [0.55, 0.0],
                    [0.55, 0.22],
                    [0.55, -0.22],
                    [0.12, 0.33],
                    [0.30, 0.33],
                    [0.12, -0.33],
                    [0.30, -0.33],
                ];
                let mut free: Vec<[f32; 2]> = spots.to_vec();
                for i in 0..n {
                    let k = spare[(rng.random_range(0..spare.len()) + i) % spare.len()];
                    let at = free.remove(rng.random_range(0..free.len()));
                    let name = format!("clutter_{i}");
                    self.changes.push(format!("{name}: {:?} at ({:.2}, {:.2})", k, at[0], at[1]));
                    self.scene.extra.push((name, k, at, rng.random_range(-0.5..0.5)));
                }
            }
            Preserving::NoiseMargin | Preserving::NoiseHard => {
                let (lo, hi) = if p == Preserving::NoiseMargin { NOISE_MARGIN } else { NOISE_HARD };
                self.appearance.noise_sigma = rng.random_range(lo..hi);
                self.appearance.noise_seed = rng.random();
                self.changes
                    .push(format!("pixel noise sigma {:.1}/255", self.appearance.noise_sigma));
            }
            Preserving::Viewpoint => {
                let j = |rng: &mut ChaCha8Rng, m: f32| {
                    [rng.random_range(-m..m), rng.random_range(-m..m), rng.random_range(-m..m)]
                };
                self.appearance.eye_offset = j(rng, 0.06);
                self.appearance.target_offset = j(rng, 0.02);
                self.changes.push(format!(
                    "camera eye moved {:.3?} m, target {:.3?} m",
                    self.appearance.eye_offset, self.appearance.target_offset
                ));
            }
            Preserving::Layout => {
                let shift = [rng.random_range(-0.03..0.03), rng.random_range(-0.03..0.03)];
                for o in &task.objects {
                    if o.kind.spec().body == crate::catalog::Body::Dynamic
                        && o.placement.on.is_none()
                    {
                        self.scene.shift.insert(o.name.clone(), shift);
                    }
                }
                self.changes
                    .push(format!("objects shifted by ({:.3}, {:.3}) m", shift[0], shift[1]));
            }
            Preserving::Redundant => {
                self.instruction = pick(rng, &task.instructions.redundant, "redundant")?;
                self.changes.push(format!("redundant wording: {:?}", self.instruction));
            }
            Preserving::Paraphrase => self.reword(task, None, rng)?,
        }
        Ok(())
    }

    /// A control rewording: same meaning, other words.
    fn reword(
        &mut self,
        task: &Task,
        k: Option<usize>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), SimError> {
        let v = &task.instructions.control;
        self.instruction = match k {
            Some(k) => v.get(k).cloned().ok_or_else(|| {
                missing(task, format!("{} control rewordings, not {}", v.len(), k + 1))
            })?,
            None if v.is_empty() => return Err(missing(task, "no control instructions".into())),
            None => v[rng.random_range(0..v.len())].clone(),
        };
        self.changes.push(format!("instruction reworded: {:?}", self.instruction));
        Ok(())
    }
}

fn missing(task: &Task, missing: String) -> SimError {
    SimError::Missing { task: task.name.clone(), missing }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::load_dir;

    #[test]
    fn conditions_parse_and_print_back() {
        for s in [
            "clean",
            "control",
            "control:2",
            "break",
            "break:destination",
            "illumination",
            "noise_hard",
            "redundant",
            "break+style",
            "break:destination+viewpoint",
        ] {
            assert_eq!(s.parse::<Condition>().unwrap().to_string(), s);
        }
        assert!(
            "break:colour".parse::<Condition>().unwrap_err().to_string().contains("target_object")
        );
        assert!("sunny".parse::<Condition>().unwrap_err().to_string().contains("illumination"));
        // A composite is a break under a visual shift, nothing else.
        assert!(
            "break+paraphrase"
                .parse::<Condition>()
                .unwrap_err()
                .to_string()
                .contains("visual preserving family")
        );
        assert!(
            "clean+style"
                .parse::<Condition>()
                .unwrap_err()
                .to_string()
                .contains("before `+` expected break")
        );
    }

    #[test]
    fn every_family_applies_seeded_and_records_its_change() {
        let tasks =
            load_dir(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks"))
                .unwrap();
        let t = tasks.iter().find(|t| t.name == "object_milk").unwrap();
        for p in Preserving::ALL {
            let a = Applied::new(t, Condition::Preserve(p), 7).unwrap();
            let b = Applied::new(t, Condition::Preserve(p), 7).unwrap();
            assert_eq!(a.changes, b.changes, "{p:?} is seeded");
            assert!(!a.changes.is_empty(), "{p:?} records what it changed");
            assert_eq!(a.goal, t.goal, "{p:?} keeps the meaning");
        }
        let a = Applied::new(t, Condition::Break(None), 7).unwrap();
        assert_ne!(a.goal, t.goal);
        assert_eq!(a.family, Some(BreakFamily::TargetObject));
        // break+style: the break's instruction and goal with the style shift's appearance.
        let both = Applied::new(t, Condition::BreakUnder(None, Preserving::Style), 7).unwrap();
        let style = Applied::new(t, Condition::Preserve(Preserving::Style), 7).unwrap();
        assert_eq!(
            (&both.instruction, &both.goal, both.family),
            (&a.instruction, &a.goal, a.family)
        );
        assert_eq!(both.appearance.style_seed, style.appearance.style_seed);
        assert!(
            both.appearance.style_seed.is_some()
                && both.changes.len() == a.changes.len() + style.changes.len()
        );
        let d = tasks.iter().find(|t| t.name == "family_executability_drawer").unwrap();
        let a = Applied::new(d, Condition::Break(Some(BreakFamily::Executability)), 7).unwrap();
        assert_eq!(a.scene.set_open.get("drawer"), Some(&false));
        assert!(
            Applied::new(t, Condition::Break(Some(BreakFamily::SubgoalOrder)), 7)
                .unwrap_err()
                .to_string()
                .contains("no subgoal_order break")
        );
        assert!(
            Applied::new(t, Condition::Control(Some(9)), 7)
                .unwrap_err()
                .to_string()
                .contains("4 control rewordings")
        );
    }
}
