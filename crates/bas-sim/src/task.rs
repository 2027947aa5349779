//! Tasks, declared in TOML under `assets/tasks/`: the scene (objects and a seeded distribution of
//! their initial placement), instruction templates (clean, control rewordings, break variants,
//! each break with the changed task's goal and an optional scene change), goal predicates and the
//! step budget. Every error names the file and the field.

use crate::catalog::Kind;
use serde::Deserialize;
use std::collections::HashMap;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error("task {file}: {message}")]
    Invalid { file: String, message: String },
    #[error("no task `{0}`; `bas sim tasks` lists them")]
    Unknown(String),
    #[error(
        "reading the task directory {dir}: {message} (run from the repository root or pass --tasks)"
    )]
    Dir { dir: String, message: String },
    #[error("no task of suite `{suite}` in {dir}")]
    NoSuite { suite: String, dir: String },
}

/// Where an object starts: a centre with a uniform jitter (m, rad).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Placement {
    pub x: f32,
    pub y: f32,
    #[serde(default = "default_jitter")]
    pub jitter: f32,
    #[serde(default)]
    pub yaw: f32,
    #[serde(default)]
    pub yaw_jitter: f32,
    /// Start on top of this object instead of the table.
    #[serde(default)]
    pub on: Option<String>,
}

fn default_jitter() -> f32 {
    0.015
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectDecl {
    pub name: String,
    pub kind: Kind,
    #[serde(flatten)]
    pub placement: Placement,
    /// Drawers: open (pulled out) or closed.
    #[serde(default)]
    pub open: Option<bool>,
}

/// A goal predicate over named objects. Left/right and front/behind are as seen from the robot
/// (+y is left, +x is away from the robot).
#[derive(Clone, Debug, PartialEq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Predicate {
    /// `a` rests inside container `b` (optionally in one compartment: "front" or "back").
    In {
        a: String,
        b: String,
        #[serde(default)]
        region: Option<String>,
    },
    /// `a` rests on top of `b`.
    On {
        a: String,
        b: String,
    },
    /// `a` rests on the table beside `b` (within 6 cm, any side).
    NextTo {
        a: String,
        b: String,
    },
    LeftOf {
        a: String,
        b: String,
    },
    RightOf {
        a: String,
        b: String,
    },
    Behind {
        a: String,
        b: String,
    },
    InFrontOf {
        a: String,
        b: String,
    },
    Open {
        a: String,
    },
    Closed {
        a: String,
    },
}

impl Predicate {
    pub fn objects(&self) -> Vec<&str> {
        use Predicate::*;
        match self {
            In { a, b, .. }
            | On { a, b }
            | NextTo { a, b }
            | LeftOf { a, b }
            | RightOf { a, b }
            | Behind { a, b }
            | InFrontOf { a, b } => vec![a, b],
            Open { a } | Closed { a } => vec![a],
        }
    }
}

/// All predicates must hold at once; with `ordered`, each must also first have held in order.
#[derive(Clone, Debug, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Goal {
    pub all: Vec<Predicate>,
    #[serde(default)]
    pub ordered: bool,
}

/// The breaking families of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BreakFamily {
    TargetObject,
    Destination,
    SpatialRelation,
    SubgoalOrder,
    Executability,
}

impl BreakFamily {
    pub fn name(self) -> &'static str {
        match self {
            Self::TargetObject => "target_object",
            Self::Destination => "destination",
            Self::SpatialRelation => "spatial_relation",
            Self::SubgoalOrder => "subgoal_order",
            Self::Executability => "executability",
        }
    }
}

/// A changed task: its instruction, its goal, and what it changes in the scene (drawer state).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BreakDecl {
    pub family: BreakFamily,
    pub instruction: String,
    pub goal: Goal,
    /// Drawers set open/closed for this break (executability changes).
    #[serde(default)]
    pub set_open: HashMap<String, bool>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Instructions {
    pub clean: String,
    /// Same meaning, other words.
    pub control: Vec<String>,
    /// Redundant wordings (a preserving intervention): same meaning, more words.
    #[serde(default)]
    pub redundant: Vec<String>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    pub name: String,
    pub suite: String,
    pub max_steps: usize,
    pub objects: Vec<ObjectDecl>,
    pub instructions: Instructions,
    pub goal: Goal,
    #[serde(default)]
    pub breaks: Vec<BreakDecl>,
    /// The file it came from (named in errors).
    #[serde(skip)]
    pub file: String,
}

impl Task {
    pub fn from_toml(text: &str, file: &str) -> Result<Self, TaskError> {
        let mut t: Task = toml::from_str(text)
            .map_err(|e| TaskError::Invalid { file: file.into(), message: e.to_string() })?;
        t.file = file.into();
        t.validate()?;
        Ok(t)
    }

    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| TaskError::Invalid { file: file.clone(), message: e.to_string() })?;
        Self::from_toml(&text, &file)
    }

    fn invalid(&self, message: String) -> TaskError {
        TaskError::Invalid { file: self.file.clone(), message }
    }

    fn validate(&self) -> Result<(), TaskError> {
        if self.max_steps == 0 {
            return Err(self.invalid(
                "max_steps is 0, expected the step budget (LIBERO: object 280, spatial 220)".into(),
            ));
        }
        let mut names = std::collections::HashSet::new();
        for o in &self.objects {
            if !names.insert(o.name.as_str()) {
                return Err(self.invalid(format!("object `{}` is declared twice", o.name)));
            }
        }
        for o in &self.objects {
            if let Some(on) = &o.placement.on
                && !names.contains(on.as_str())
            {
                return Err(self.invalid(format!(
                    "object `{}` starts on `{on}`, which is not an object of the task",
                    o.name
                )));
            }
            if o.open.is_some() && o.kind != Kind::Drawer {
                return Err(self.invalid(format!(
                    "object `{}` has `open` but is a {:?}, not a drawer",
                    o.name, o.kind
                )));
            }
        }
        if self.instructions.control.is_empty() {
            return Err(self
                .invalid("instructions.control is empty, expected at least one rewording".into()));
        }
        let goals = std::iter::once(("goal".to_string(), &self.goal)).chain(
            self.breaks.iter().enumerate().map(|(i, b)| (format!("breaks[{i}].goal"), &b.goal)),
        );
        for (field, g) in goals {
            if g.all.is_empty() {
                return Err(self.invalid(format!("{field}.all is empty")));
            }
            for p in &g.all {
                for o in p.objects() {
                    if !names.contains(o) {
                        return Err(self.invalid(format!(
                            "{field} names `{o}`, which is not an object of the task"
                        )));
                    }
                }
                if let Predicate::In { region: Some(r), .. } = p
                    && r != "front"
                    && r != "back"
                {
                    return Err(
                        self.invalid(format!("{field}: region `{r}`, expected front or back"))
                    );
                }
            }
        }
        for (i, b) in self.breaks.iter().enumerate() {
            if b.goal == self.goal {
                return Err(self.invalid(format!(
                    "breaks[{i}] has the clean goal: a break must change the task"
                )));
            }
            for d in b.set_open.keys() {
                if !self.objects.iter().any(|o| &o.name == d && o.kind == Kind::Drawer) {
                    return Err(self.invalid(format!(
                        "breaks[{i}].set_open names `{d}`, which is not a drawer of the task"
                    )));
                }
            }
        }
        Ok(())
    }

    pub fn object(&self, name: &str) -> Option<&ObjectDecl> {
        self.objects.iter().find(|o| o.name == name)
    }
}

/// Every task file in a directory, sorted by name.
/// The task files a command reads (its --tasks flag).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct TaskDir {
    /// Directory of task TOML files.
    #[cfg_attr(feature = "cli", arg(long, default_value = "assets/tasks"))]
    pub tasks: std::path::PathBuf,
}

impl Default for TaskDir {
    fn default() -> Self {
        Self { tasks: "assets/tasks".into() }
    }
}

impl TaskDir {
    pub fn load(&self) -> Result<Vec<Task>, TaskError> {
        load_dir(&self.tasks)
    }

    /// Every task, and those of `suite` (at least one).
    pub fn suite(&self, suite: &str) -> Result<(Vec<Task>, Vec<Task>), TaskError> {
        let all = self.load()?;
        let of: Vec<Task> = all.iter().filter(|t| t.suite == suite).cloned().collect();
        if of.is_empty() {
            let dir = self.tasks.display().to_string();
            return Err(TaskError::NoSuite { suite: suite.into(), dir });
        }
        Ok((all, of))
    }
}

pub fn load_dir(dir: &Path) -> Result<Vec<Task>, TaskError> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| TaskError::Dir { dir: dir.display().to_string(), message: e.to_string() })?;
    let mut paths: Vec<_> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    paths.iter().map(|p| Task::load(p)).collect()
}

/// The task named `name`.
pub fn find<'a>(all: &'a [Task], name: &str) -> Result<&'a Task, TaskError> {
    all.iter().find(|t| t.name == name).ok_or_else(|| TaskError::Unknown(name.into()))
}

/// The tasks named in `names`, in that order; all of them when `names` is empty.
pub fn select<'a>(all: &'a [Task], names: &[String]) -> Result<Vec<&'a Task>, TaskError> {
    if names.is_empty() {
        return Ok(all.iter().collect());
    }
    names.iter().map(|n| find(all, n)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINI: &str = r#"
name = "mini"
suite = "libero_object"
max_steps = 280
objects = [
  { name = "milk", kind = "milk", x = 0.3, y = 0.1 },
  { name = "basket", kind = "basket", x = 0.35, y = -0.12, jitter = 0.01 },
]
goal = { all = [{ in = { a = "milk", b = "basket" } }] }
[instructions]
clean = "pick up the milk and place it in the basket"
control = ["put the milk in the basket"]
[[breaks]]
family = "destination"
instruction = "pick up the milk and place it to the left of the basket"
goal = { all = [{ left_of = { a = "milk", b = "basket" } }] }
"#;

    #[test]
    fn parses_and_refuses_with_the_field_named() {
        let t = Task::from_toml(MINI, "mini.toml").unwrap();
        assert_eq!(t.objects[1].placement.jitter, 0.01);
        assert_eq!(t.breaks[0].family, BreakFamily::Destination);
        let bad = MINI.replace(
            r#"b = "basket" } }] }
[instructions]"#,
            r#"b = "bowl" } }] }
[instructions]"#,
        );
        let e = Task::from_toml(&bad, "bad.toml").unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("`bowl`"), "{e}");
        let e = Task::from_toml(&MINI.replace("kind = \"milk\"", "kind = \"soda\""), "k.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("k.toml") && e.contains("soda"), "{e}");
        let e = Task::from_toml(
            &MINI.replace(
                "left_of = { a = \"milk\", b = \"basket\" }",
                "in = { a = \"milk\", b = \"basket\" }",
            ),
            "s.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("a break must change the task"), "{e}");
    }

    #[test]
    fn tasks_are_found_and_selected_by_name() {
        let mini = Task::from_toml(MINI, "mini.toml").unwrap();
        let other =
            Task::from_toml(&MINI.replace("name = \"mini\"", "name = \"other\""), "o").unwrap();
        let all = [mini, other];
        assert_eq!(find(&all, "other").unwrap().name, "other");
        let e = find(&all, "soda").unwrap_err();
        assert!(matches!(&e, TaskError::Unknown(n) if n == "soda"), "{e:?}");
        assert_eq!(e.to_string(), "no task `soda`; `bas sim tasks` lists them");
        let names = |ts: Vec<&Task>| ts.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(select(&all, &[]).unwrap()), ["mini", "other"]);
        let picked = select(&all, &["other".into(), "mini".into()]).unwrap();
        assert_eq!(names(picked), ["other", "mini"]);
        let e = select(&all, &["mini".into(), "soda".into()]).unwrap_err();
        assert!(matches!(e, TaskError::Unknown(n) if n == "soda"));
    }

    #[test]
    fn the_shipped_tasks_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks");
        let tasks = load_dir(&dir).unwrap();
        let suite = |s: &str| tasks.iter().filter(|t| t.suite == s).count();
        assert!(
            suite("libero_object") >= 10 && suite("libero_spatial") >= 5,
            "{} tasks",
            tasks.len()
        );
        for f in [
            BreakFamily::Destination,
            BreakFamily::SpatialRelation,
            BreakFamily::SubgoalOrder,
            BreakFamily::Executability,
            BreakFamily::TargetObject,
        ] {
            assert!(
                tasks.iter().any(|t| t.breaks.iter().any(|b| b.family == f)),
                "no task breaks {f:?}"
            );
        }
    }
}
