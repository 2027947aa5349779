//! `bas sim`: the simulator's tasks, renders (PNG and a contact sheet of every intervention), MCAP
//! recordings of scripted-expert episodes, and the expert's success rate per task.

use anyhow::Result;
use bas_sim::expert::{self, EpisodeSpec};
use bas_sim::intervention::Condition;
use bas_sim::record::record_expert;
use bas_sim::snapshot::{self, Sheet};
use bas_sim::task::{self, TaskDir};
use bas_sim::view::{CameraName, View};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum SimCommand {
    /// List the tasks: name, suite, step budget, instructions and break families.
    Tasks(TaskDir),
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
pub struct RenderArgs {
    #[command(flatten)]
    pub episode: EpisodeSpec,
    #[arg(long, value_enum, default_value = "agent")]
    pub camera: CameraName,
    /// Expert steps to run before rendering.
    #[arg(long, default_value_t = 0)]
    pub steps: usize,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Clone, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    pub episode: EpisodeSpec,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args, Clone, Debug)]
pub struct ExpertArgs {
    #[command(flatten)]
    pub tasks: TaskDir,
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
    pub tasks: TaskDir,
    #[arg(long, default_value_t = 224)]
    pub size: u32,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    #[arg(long, default_value = "docs/sim-interventions.png")]
    pub out: PathBuf,
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Tasks(a) => {
            for t in a.load()? {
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
            let (mut ep, mut ex) = a.episode.start()?;
            ex.advance(&mut ep, a.steps)?;
            let mut view = View::new(a.episode.size, a.episode.size)?;
            let info = snapshot::write(&ep, &mut view, a.camera, &a.out)?;
            crate::cmd::write_json(&a.out.join("info.json"), &info)?;
            let (out, adapter) = (a.out.display(), view.adapter_info());
            println!("wrote {out}/{{rgb,mask,depth}}.png and info.json ({adapter})");
        }
        SimCommand::Record(a) => {
            let (mut ep, mut ex) = a.episode.start()?;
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
            let sheet = Sheet::interventions(&a.tasks.load()?, a.size, a.seed)?;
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
    let all = a.tasks.load()?;
    let c: Condition = a.condition.parse().map_err(anyhow::Error::msg)?;
    let chosen = task::select(&all, &a.task)?;
    let bar = indicatif::ProgressBar::new(chosen.len() as u64 * a.episodes);
    let rows = expert::success_rate(&chosen, c, a.first_seed, a.episodes, || bar.inc(1))?;
    bar.finish_and_clear();
    print!("{}", expert::success_table(&rows));
    let ok: u64 = rows.iter().map(|r| r.success).sum();
    let total: u64 = rows.iter().map(|r| r.episodes).sum();
    if let Some(p) = &a.json {
        let first_seed = a.first_seed;
        let v = serde_json::json!({"condition": a.condition, "first_seed": first_seed,
            "tasks": rows, "success": ok, "episodes": total});
        crate::cmd::write_json(p, &v)?;
    }
    Ok(())
}
