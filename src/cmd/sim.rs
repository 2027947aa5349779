//! `bas sim`: the simulator's tasks, renders (PNG and a contact sheet of every intervention), MCAP
//! recordings of scripted-expert episodes, and the expert's success rate per task.

use anyhow::{Context, Result};
use bas_render::image::{
    colourise_mask, contact_sheet, depth_to_gray, write_png_gray, write_png_rgb,
};
use bas_sim::episode::{Controller, Episode, Outcome};
use bas_sim::expert::Expert;
use bas_sim::intervention::{Condition, Preserving};
use bas_sim::record::EpisodeRecorder;
use bas_sim::task::{BreakFamily, Task, load_dir};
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
    load_dir(dir).with_context(|| {
        format!(
            "loading tasks from {} (run from the repository root or pass --tasks)",
            dir.display()
        )
    })
}

fn find<'a>(all: &'a [Task], name: &str) -> Result<&'a Task> {
    all.iter()
        .find(|t| t.name == name)
        .with_context(|| format!("no task `{name}`; `bas sim tasks` lists them"))
}

fn start(a: &EpisodeArgs) -> Result<(Episode, Expert)> {
    let all = tasks(&a.tasks.tasks)?;
    let t = find(&all, &a.task)?;
    let c: Condition = a.condition.parse().map_err(anyhow::Error::msg)?;
    let (ep, _) = Episode::reset(t, c, a.seed).map_err(anyhow::Error::msg)?;
    let ex = Expert::new(&ep.applied.goal.clone());
    Ok((ep, ex))
}

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Tasks(a) => {
            for t in tasks(&a.tasks)? {
                let fams: Vec<&str> = t.breaks.iter().map(|b| b.family.name()).collect();
                println!(
                    "{:46} {:15} {:4} steps  {:?}  breaks: {}",
                    t.name,
                    t.suite,
                    t.max_steps,
                    t.instructions.clean,
                    fams.join(", ")
                );
            }
        }
        SimCommand::Render(a) => {
            let (mut ep, mut ex) = start(&a.episode)?;
            for _ in 0..a.steps {
                if ep.done {
                    break;
                }
                let act = ex.act(&ep);
                ep.step(&act, Controller::EeDelta).map_err(anyhow::Error::msg)?;
            }
            let mut view = View::new(a.episode.size, a.episode.size)?;
            let cam = match a.camera {
                CameraArg::Agent => CameraName::Agent,
                CameraArg::Wrist => CameraName::Wrist,
            };
            let f = view.render(&ep, cam)?;
            std::fs::create_dir_all(&a.out)
                .with_context(|| format!("creating {}", a.out.display()))?;
            write_png_rgb(a.out.join("rgb.png"), f.width, f.height, &f.rgb)?;
            write_png_rgb(a.out.join("mask.png"), f.width, f.height, &colourise_mask(&f.mask))?;
            write_png_gray(
                a.out.join("depth.png"),
                f.width,
                f.height,
                &depth_to_gray(&f.depth, 0.2, 2.0),
            )?;
            let ids: Vec<_> = ep
                .scene
                .objects
                .iter()
                .map(|o| serde_json::json!({"id": o.id, "name": o.name, "kind": o.spec.kind}))
                .collect();
            let info = serde_json::json!({"task": ep.task.name, "seed": ep.seed, "applied": ep.applied, "placed": ep.placed, "objects": ids, "step": ep.steps, "adapter": view.adapter_info()});
            crate::cmd::write_json(&a.out.join("info.json"), &info)?;
            println!(
                "wrote {}/{{rgb,mask,depth}}.png and info.json ({})",
                a.out.display(),
                view.adapter_info()
            );
        }
        SimCommand::Record(a) => {
            let (mut ep, mut ex) = start(&a.episode)?;
            let mut view = View::new(a.episode.size, a.episode.size)?;
            let mut rec = EpisodeRecorder::create(&a.out)?;
            rec.start(&ep)?;
            rec.frame(&ep, &mut view, None, Default::default()).map_err(anyhow::Error::msg)?;
            while !ep.done {
                let act = ex.act(&ep);
                let s = ep.step(&act, Controller::EeDelta).map_err(anyhow::Error::msg)?;
                rec.frame(&ep, &mut view, Some((&act, Controller::EeDelta)), s.goals)
                    .map_err(anyhow::Error::msg)?;
            }
            let n = rec.finish()?;
            println!(
                "{}: {:?} after {} steps; {n} messages in {}",
                ep.task.name,
                ep.outcome(),
                ep.steps,
                a.out.display()
            );
        }
        SimCommand::Expert(a) => expert(&a)?,
        SimCommand::Sheet(a) => sheet(&a)?,
        SimCommand::TrainCarrier(a) => super::carrier::run(a)?,
        SimCommand::Collect(a) => super::carrier::collect(a)?,
        SimCommand::CarrierReport(a) => super::carrier::report(a)?,
    }
    Ok(())
}

fn expert(a: &ExpertArgs) -> Result<()> {
    let all = tasks(&a.tasks.tasks)?;
    let c: Condition = a.condition.parse().map_err(anyhow::Error::msg)?;
    let chosen: Vec<&Task> = if a.task.is_empty() {
        all.iter().collect()
    } else {
        a.task.iter().map(|n| find(&all, n)).collect::<Result<_>>()?
    };
    let bar = indicatif::ProgressBar::new(chosen.len() as u64 * a.episodes);
    let mut rows = Vec::new();
    let (mut total, mut ok) = (0u64, 0u64);
    for t in chosen {
        let mut success = 0u64;
        let mut failed = Vec::new();
        let mut steps = Vec::new();
        for k in 0..a.episodes {
            let seed = a.first_seed + k;
            let ep = Expert::solve(t, c, seed).map_err(anyhow::Error::msg)?;
            if matches!(ep.outcome(), Outcome::Success | Outcome::New) {
                success += 1;
                steps.push(ep.steps);
            } else {
                failed.push(seed);
            }
            bar.inc(1);
        }
        total += a.episodes;
        ok += success;
        let mean_steps = if steps.is_empty() {
            f64::NAN
        } else {
            steps.iter().sum::<usize>() as f64 / steps.len() as f64
        };
        rows.push(serde_json::json!({"task": t.name, "suite": t.suite, "success": success, "episodes": a.episodes, "rate": success as f64 / a.episodes as f64, "mean_steps": mean_steps, "failed_seeds": failed}));
    }
    bar.finish_and_clear();
    for r in &rows {
        println!(
            "{:46} {:3}/{:3}  {:5.1}%  mean steps {:5.1}",
            r["task"].as_str().unwrap_or(""),
            r["success"],
            r["episodes"],
            100.0 * r["rate"].as_f64().unwrap_or(0.0),
            r["mean_steps"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!("all: {ok}/{total} ({:.1}%)", 100.0 * ok as f64 / total.max(1) as f64);
    if let Some(p) = &a.json {
        crate::cmd::write_json(
            p,
            &serde_json::json!({"condition": a.condition, "first_seed": a.first_seed, "tasks": rows, "success": ok, "episodes": total}),
        )?;
    }
    Ok(())
}

/// Every family on a LIBERO-Object and a LIBERO-Spatial scene: the clean view, each preserving
/// family, and each scene's breaking change (rendered with its instruction in info, not pixels).
fn sheet(a: &SheetArgs) -> Result<()> {
    let all = tasks(&a.tasks.tasks)?;
    let mut view = View::new(a.size, a.size)?;
    let mut tiles: Vec<Vec<u8>> = Vec::new();
    let mut legend = Vec::new();
    for name in
        ["object_milk", "spatial_bowl_next_to_ramekin_on_plate", "family_executability_drawer"]
    {
        let t = find(&all, name)?;
        let mut conditions = vec![Condition::Clean];
        if name != "family_executability_drawer" {
            conditions.extend(
                Preserving::ALL.iter().filter(|p| p.is_visual()).map(|&p| Condition::Preserve(p)),
            );
        }
        conditions.extend(t.breaks.iter().map(|b| Condition::Break(Some(b.family))));
        for c in conditions {
            let (ep, _) = Episode::reset(t, c, a.seed).map_err(anyhow::Error::msg)?;
            let f = view.render(&ep, CameraName::Agent)?;
            legend.push(serde_json::json!({"task": name, "condition": c.to_string(), "instruction": ep.instruction(), "changes": ep.applied.changes}));
            tiles.push(f.rgb);
            if matches!(c, Condition::Break(Some(BreakFamily::Executability))) {
                legend.push(serde_json::json!({"task": name, "condition": "mask", "instruction": "", "changes": ["object-id mask of the tile before"]}));
                tiles.push(colourise_mask(&f.mask));
            }
        }
    }
    let refs: Vec<(&[u8], u32, u32)> =
        tiles.iter().map(|t| (t.as_slice(), a.size, a.size)).collect();
    let (img, w, h) = contact_sheet(&refs, 8, 4);
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    write_png_rgb(&a.out, w, h, &img)?;
    crate::cmd::write_json(&a.out.with_extension("json"), &legend)?;
    println!(
        "wrote {} ({} tiles, legend in {})",
        a.out.display(),
        tiles.len(),
        a.out.with_extension("json").display()
    );
    Ok(())
}
