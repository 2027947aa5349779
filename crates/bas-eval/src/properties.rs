//! What the frozen carrier (or any policy) is on its tasks: clean and control success per task,
//! New / Old / Other under every break (`bas sim carrier-report`), and the carrier training that
//! ends with its clean check.

use crate::campaign::Rate;
use crate::rollout::{MaskSource, RolloutError, carrier_episode};
use bas_carrier::Carrier;
use bas_carrier::parallel::run_parallel;
use bas_carrier::policy::PolicySource;
use bas_carrier::training::{
    CHECK_SEED, CarrierTraining, TrainingError, TrainingProgress, train_carrier,
};
use bas_gate::Mode;
use bas_sim::episode::Outcome;
use bas_sim::intervention::Condition;
use bas_sim::task::{BreakFamily, Task};
use bas_sim::view::View;
use serde::Serialize;
use std::path::Path;

/// `train_carrier`, checked: the trained carrier's clean success per task on `o.eval_episodes`
/// episodes each (seeds from `CHECK_SEED`), recorded in its provenance and returned.
pub fn train_and_check(
    all: &[Task],
    tasks: &[Task],
    o: &CarrierTraining,
    out: &Path,
    command: &str,
    progress: impl FnMut(TrainingProgress),
) -> Result<(Carrier, CarrierProperties), TrainingError> {
    let (episodes, workers) = (o.eval_episodes, o.demos.workers);
    train_carrier(all, tasks, o, out, command, progress, |dir, tick| {
        let trained = PolicySource::Carrier { dir: dir.to_path_buf(), execute: None };
        let check = measure(tasks, &trained, episodes, Measure::Clean, workers, tick)?;
        let success: serde_json::Map<String, serde_json::Value> = check
            .tasks
            .iter()
            .map(|t| {
                (
                    t.task.clone(),
                    serde_json::json!({"success": t.clean.count, "episodes": t.clean.n}),
                )
            })
            .collect();
        Ok((check, serde_json::Value::Object(success)))
    })
}

/// One break of a task as the frozen carrier handles it: every episode is New (the break's goal
/// met), Old (the clean goal met instead: the carrier did not hear the change) or Other/timeout.
#[derive(Clone, Debug, Serialize)]
pub struct BreakProperties {
    pub family: BreakFamily,
    pub instruction: String,
    pub new: Rate,
    pub old: Rate,
    pub other: Rate,
}

#[derive(Clone, Debug, Serialize)]
pub struct TaskProperties {
    pub task: String,
    pub clean: Rate,
    /// Success under a control rewording (a seeded one per episode): a stale carrier keeps it.
    pub control: Rate,
    pub breaks: Vec<BreakProperties>,
}

/// What `bas sim carrier-report` measures: per task clean and control success, and New / Old /
/// Other under each of its breaks, frozen, `episodes` scene seeds from `CHECK_SEED` per cell.
#[derive(Clone, Debug, Serialize)]
pub struct CarrierProperties {
    pub episodes: usize,
    pub seed_start: u64,
    pub tasks: Vec<TaskProperties>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Measure {
    /// Clean success only (what `train-carrier` checks).
    Clean,
    /// Clean, control and every break.
    All,
}

/// Runs the frozen carrier saved in `carrier_dir` on `tasks` (each worker loads its own copy).
pub fn measure(
    tasks: &[Task],
    policy: &PolicySource,
    episodes: usize,
    measure: Measure,
    workers: usize,
    mut tick: impl FnMut(),
) -> Result<CarrierProperties, RolloutError> {
    let image = policy.shape_and_description()?.0.image as u32;
    // (task, condition) cells; a break cell per break of the task.
    let mut cells: Vec<(usize, Condition)> = Vec::new();
    for (t, task) in tasks.iter().enumerate() {
        cells.push((t, Condition::Clean));
        if measure == Measure::All {
            cells.push((t, Condition::Control(None)));
            cells.extend(task.breaks.iter().map(|b| (t, Condition::Break(Some(b.family)))));
        }
    }
    let jobs: Vec<(usize, u64)> = (0..cells.len())
        .flat_map(|c| (0..episodes as u64).map(move |k| (c, CHECK_SEED + k)))
        .collect();
    let mut counts = vec![[0usize; 4]; cells.len()];
    let mut errors = 0usize;
    run_parallel(
        &jobs,
        workers,
        || -> Result<_, RolloutError> { Ok((policy.open()?, View::new(image, image)?)) },
        |(c, v), &(cell, seed)| {
            let (t, condition) = cells[cell];
            carrier_episode(
                &tasks[t],
                condition,
                seed,
                &**c,
                v,
                Mode::Frozen,
                None,
                MaskSource::None,
            )
        },
        |i, r| {
            tick();
            match r {
                Ok(r) => counts[jobs[i].0][r.outcome as usize] += 1,
                Err(e) => {
                    errors += 1;
                    tracing::warn!("carrier episode: {e}");
                }
            }
            true
        },
    )?;
    if errors > 0 {
        return Err(RolloutError::EpisodesFailed { failed: errors, total: jobs.len() });
    }
    let at = |o: Outcome, cell: usize| Rate::new(counts[cell][o as usize], episodes);
    let mut out = CarrierProperties { episodes, seed_start: CHECK_SEED, tasks: Vec::new() };
    for (cell, (t, condition)) in cells.iter().enumerate() {
        match condition {
            Condition::Clean => out.tasks.push(TaskProperties {
                task: tasks[*t].name.clone(),
                clean: at(Outcome::Success, cell),
                control: Rate::new(0, 0),
                breaks: Vec::new(),
            }),
            Condition::Control(_) => {
                out.tasks.last_mut().expect("clean cell first").control = at(Outcome::Success, cell)
            }
            Condition::Break(Some(family)) => {
                let b = tasks[*t]
                    .breaks
                    .iter()
                    .find(|b| b.family == *family)
                    .expect("a break of the task");
                out.tasks.last_mut().expect("clean cell first").breaks.push(BreakProperties {
                    family: *family,
                    instruction: b.instruction.clone(),
                    new: at(Outcome::New, cell),
                    old: at(Outcome::Old, cell),
                    other: at(Outcome::OtherOrTimeout, cell),
                });
            }
            _ => unreachable!("only clean, control and break cells are made above"),
        }
    }
    Ok(out)
}

impl CarrierProperties {
    /// Clean success over every task, then per task (what `train-carrier` prints).
    pub fn clean_summary(&self) -> String {
        let total: usize = self.tasks.iter().map(|t| t.clean.count).sum();
        let n: usize = self.tasks.iter().map(|t| t.clean.n).sum();
        let mut s = format!(
            "clean success of the frozen carrier: {total}/{n} ({:.1}%)\n",
            100.0 * total as f64 / n.max(1) as f64
        );
        for t in &self.tasks {
            s += &format!("  {:<28} {}/{}\n", t.task, t.clean.count, t.clean.n);
        }
        s
    }

    /// The line saying where the carrier stands against [`Self::against_target`].
    pub fn target_summary(&self) -> String {
        let (clean_ok, stale) = self.against_target();
        format!(
            "target (clean >= 85% on every task, Old >= 70% under a target swap on >= 3 tasks): clean {}, stale swaps on {stale} task(s)",
            if clean_ok { "met" } else { "not met" }
        )
    }

    /// The target for a carrier in LIBERO's regime: clean success >= 85% on every task and
    /// Old >= 70% under target swaps on at least 3 tasks. Returns (clean ok, tasks with a stale swap).
    pub fn against_target(&self) -> (bool, usize) {
        let clean = self.tasks.iter().all(|t| t.clean.rate >= 0.85);
        let stale = self
            .tasks
            .iter()
            .filter(|t| {
                t.breaks.iter().any(|b| b.family == BreakFamily::TargetObject && b.old.rate >= 0.70)
            })
            .count();
        (clean, stale)
    }

    /// A Markdown table: task, clean, control, then per break its family and New / Old / Other.
    pub fn markdown(&self) -> String {
        let r = |x: &Rate| format!("{:.0}% ({}/{})", 100.0 * x.rate, x.count, x.n);
        let mut s = String::from(
            "| task | clean | control | break | New | Old | Other/timeout |\n|---|---|---|---|---|---|---|\n",
        );
        for t in &self.tasks {
            if t.breaks.is_empty() {
                s.push_str(&format!(
                    "| {} | {} | {} | | | | |\n",
                    t.task,
                    r(&t.clean),
                    if t.control.n > 0 { r(&t.control) } else { String::new() }
                ));
            }
            for (i, b) in t.breaks.iter().enumerate() {
                let (clean, control) = if i == 0 {
                    (r(&t.clean), r(&t.control))
                } else {
                    (String::new(), String::new())
                };
                s.push_str(&format!(
                    "| {} | {clean} | {control} | {}: {} | {} | {} | {} |\n",
                    t.task,
                    b.family.name(),
                    b.instruction,
                    r(&b.new),
                    r(&b.old),
                    r(&b.other)
                ));
            }
        }
        s
    }
}
