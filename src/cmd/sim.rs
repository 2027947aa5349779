//! `bas sim`: the simulator's tasks, renders (PNG and a contact sheet of every intervention), MCAP
//! recordings of scripted-expert episodes, and the expert's success rate per task.

use anyhow::{Context, Result};
use bas_sim::episode::Episode;
use bas_sim::expert::{self, Expert};
use bas_sim::intervention::Condition;
use bas_sim::record::record_expert;
use bas_sim::snapshot::{self, Sheet};
use bas_sim::task::{self, Task, load_dir};
use bas_sim::view::{CameraName, View};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum SimCommand {
    /// List the tasks: name, suite, step budget, instructions and break families.
    Tasks(TasksArg),
    /// Render one state (after --steps expert steps) to PNGs: RGB, colourised mask, depth, and info.json.
    Render(RenderArgs),
    /// Record a scripted-expert episode to MCAP (opens in Foxglove).
    Record(RecordArgs),
    /// Run the scripted expert on seeded episodes and report its success per task.
    Expert(ExpertArgs),
    /// One image of every intervention family on a LIBERO-Object and a LIBERO-Spatial scene.
    Sheet(SheetArgs),
    /// Train the reference carrier by behaviour cloning on scripted-expert demos.
    TrainCarrier(super::carrier::TrainCarrierArgs),
    /// Triplet records (reference format) from the frozen carrier at states along expert rollouts.
    Collect(super::carrier::CollectArgs),
    /// The frozen carrier's properties: clean and control success per task, New / Old / Other under each break.
    CarrierReport(super::carrier::CarrierReportArgs),
}

#[derive(Args, Clone, Debug)]
pub struct TasksArg {
    /// Directory of task TOML files.
    #[arg(long, default_value = "assets/tasks")]
    pub tasks: PathBuf,
}

#[derive(Args, Clone, Debug)]
pub struct EpisodeArgs {
    #[command(flatten)]
    pub tasks: TasksArg,
    #[arg(long, default_value = "object_milk")]
    pub task: String,
    /// clean, control[:K], break[:FAMILY], or a preserving family (illumination, style, clutter,
    /// noise_margin, noise_hard, viewpoint, layout, paraphrase, redundant).
    #[arg(long, default_value = "clean")]
    pub condition: String,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Image size (square), pixels.
    #[arg(long, default_value_t = 256)]
    pub size: u32,
}

#[derive(Args, Clone, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub episode: EpisodeArgs,
    #[arg(long, value_enum, default_value = "agent")]
    pub camera: CameraArg,
    /// Expert steps to run before rendering.
    #[arg(long, default_value_t = 0)]
    pub steps: usize,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum CameraArg {
    Agent,
    Wrist,
}

#[derive(Args, Clone, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    pub episode: EpisodeArgs,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Clone, Debug)]
pub struct ExpertArgs {
    #[command(flatten)]
    pub tasks: TasksArg,
    /// Only these tasks (default: all).
    #[arg(long)]
    pub task: Vec<String>,
    #[arg(long, default_value = "clean")]
    pub condition: String,
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Seeds are first_seed, first_seed + 1, ...
    #[arg(long, default_value_t = 1000)]
    pub first_seed: u64,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args, Clone, Debug)]
pub struct SheetArgs {
    #[command(flatten)]
    pub tasks: TasksArg,
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    #[arg(long, default_value = "docs/sim-interventions.png")]
    pub out: PathBuf,
}

fn tasks(dir: &Path) -> Result<Vec<Task>> {
    let hint = "(run from the repository root or pass --tasks)";
    load_dir(dir).with_context(|| format!("loading tasks from {} {hint}", dir.display()))
}

fn start(a: &EpisodeArgs) -> Result<(Episode, Expert)> {
    let all = tasks(&a.tasks.tasks)?;
    Ok(expert::start(task::find(&all, &a.task)?, &a.condition, a.seed)?)
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Tasks(a) => {
            for t in tasks(&a.tasks)? {
                let fams: Vec<&str> = t.breaks.iter().map(|b| b.family.name()).collect();
                let (name, suite, steps, clean) =
                    (t.name, t.suite, t.max_steps, t.instructions.clean);
                println!(
                    "{name:46} {suite:15} {steps:4} steps  {clean:?}  breaks: {}",
                    fams.join(", ")
                );
            }
        }
        SimCommand::Render(a) => {
            let (mut ep, mut ex) = start(&a.episode)?;
            ex.advance(&mut ep, a.steps)?;
            let mut view = View::new(a.episode.size, a.episode.size)?;
            let cam = match a.camera {
                CameraArg::Agent => CameraName::Agent,
                CameraArg::Wrist => CameraName::Wrist,
            };
            let info = snapshot::write(&ep, &mut view, cam, &a.out)?;
            crate::cmd::write_json(&a.out.join("info.json"), &info)?;
            let (out, adapter) = (a.out.display(), view.adapter_info());
            println!("wrote {out}/{{rgb,mask,depth}}.png and info.json ({adapter})");
        }
        SimCommand::Record(a) => {
            let (mut ep, mut ex) = start(&a.episode)?;
            let mut view = View::new(a.episode.size, a.episode.size)?;
            let n = record_expert(&a.out, &mut ep, &mut ex, &mut view)?;
            let (name, outcome, steps) = (&ep.task.name, ep.outcome(), ep.steps);
            println!(
                "{name}: {outcome:?} after {steps} steps; {n} messages in {}",
                a.out.display()
            );
        }
        SimCommand::Expert(a) => expert(&a)?,
        SimCommand::Sheet(a) => {
            let sheet = Sheet::interventions(&tasks(&a.tasks.tasks)?, a.size, a.seed)?;
            sheet.write_png(&a.out)?;
            let legend = a.out.with_extension("json");
            crate::cmd::write_json(&legend, &sheet.legend)?;
            let (out, n) = (a.out.display(), sheet.tiles());
            println!("wrote {out} ({n} tiles, legend in {})", legend.display());
        }
        SimCommand::TrainCarrier(a) => super::carrier::run(a)?,
        SimCommand::Collect(a) => super::carrier::collect(a)?,
        SimCommand::CarrierReport(a) => super::carrier::report(a)?,
    }
    Ok(())
}

fn expert(a: &ExpertArgs) -> Result<()> {
    let all = tasks(&a.tasks.tasks)?;
    let c: Condition = a.condition.parse().map_err(anyhow::Error::msg)?;
    let chosen = task::select(&all, &a.task)?;
    let bar = indicatif::ProgressBar::new(chosen.len() as u64 * a.episodes);
    let rows = expert::success_rate(&chosen, c, a.first_seed, a.episodes, || bar.inc(1))?;
    bar.finish_and_clear();
    for r in &rows {
        // A NaN rate (no episodes) shows as 0.
        let (rate, steps) = (100.0 * r.rate.max(0.0), r.mean_steps);
        let (task, ok, n) = (&r.task, r.success, r.episodes);
        println!("{task:46} {ok}/{n}  {rate:5.1}%  mean steps {steps:5.1}");
    }
    let ok: u64 = rows.iter().map(|r| r.success).sum();
    let total: u64 = rows.iter().map(|r| r.episodes).sum();
    println!("all: {ok}/{total} ({:.1}%)", 100.0 * ok as f64 / total.max(1) as f64);
    if let Some(p) = &a.json {
        let first_seed = a.first_seed;
        let v = serde_json::json!({"condition": a.condition, "first_seed": first_seed,
            "tasks": rows, "success": ok, "episodes": total});
        crate::cmd::write_json(p, &v)?;
    }
    Ok(())
}
