//! `bas sim train-carrier`: scripted-expert demos -> behaviour cloning -> the frozen reference
//! carrier, with its clean success per task measured after training.

use anyhow::{Context, Result, bail};
use bas_carrier::policy::RemotePolicyOptions;
use bas_carrier::training::{CarrierTraining, TrainingProgress};
use bas_carrier::triplets::{CollectOptions, collect_records};
use bas_eval::properties::{Measure, measure, train_and_check};
use bas_sim::task::{self, Task, TaskDir};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct TrainCarrierArgs {
    #[command(flatten)]
    pub tasks: TaskDir,
    /// Train on the tasks of this suite.
    #[arg(long, default_value = "libero_object")]
    pub suite: String,
    #[command(flatten)]
    pub training: CarrierTraining,
    #[arg(long)]
    pub out: PathBuf,
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{elapsed}} eta {{eta}} {{msg}}"
        ))
        .expect("static template"),
    );
    pb
}

pub fn run(a: TrainCarrierArgs) -> Result<()> {
    let (all, tasks) = a.tasks.suite(&a.suite)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let mut pb: Option<ProgressBar> = None;
    let (_, check) = train_and_check(&all, &tasks, &a.training, &a.out, &command, |p| match p {
        TrainingProgress::Stage { name, ticks } => {
            if let Some(old) = pb.replace(bar(ticks as u64, name)) {
                old.finish();
            }
        }
        TrainingProgress::Tick => pb.iter().for_each(|b| b.inc(1)),
        TrainingProgress::Epoch(r) => pb.iter().for_each(|b| {
            b.set_message(format!(
                "epoch {} train {:.4} val {:.4}",
                r.epoch, r.train_mse, r.val_mse
            ))
        }),
    })?;
    if let Some(b) = pb {
        b.finish();
    }
    print!("{}", check.clean_summary());
    println!("wrote {}", a.out.display());
    Ok(())
}

#[derive(Args, Clone, Debug)]
pub struct CarrierReportArgs {
    #[command(flatten)]
    pub tasks: TaskDir,
    #[arg(long, default_value = "libero_object")]
    pub suite: String,
    #[arg(long, default_value = "assets/carrier")]
    pub carrier: PathBuf,
    /// Rows of each chunk executed before the policy is queried again (default: the carrier's
    /// own `execute`; with --policy, 5; at most the chunk length).
    #[arg(long)]
    pub execute: Option<usize>,
    #[command(flatten)]
    pub policy: RemotePolicyOptions,
    /// Episodes per cell (task x clean / control / each break).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Also write the properties as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `bas sim carrier-report`: what the frozen carrier is (clean and control success per task, New
/// / Old / Other under each break), against the LIBERO-regime target.
pub fn report(a: CarrierReportArgs) -> Result<()> {
    let (_, tasks) = a.tasks.suite(&a.suite)?;
    if a.episodes == 0 {
        bail!("--episodes 0: expected at least 1 per cell");
    }
    let cells: usize = tasks.iter().map(|t| 2 + t.breaks.len()).sum();
    let pb = bar((cells * a.episodes) as u64, "episodes");
    let started = std::time::Instant::now();
    let source = a.policy.source(&a.carrier, a.execute)?;
    let (_, described) = source.shape_and_description()?;
    let p = measure(&tasks, &source, a.episodes, Measure::All, a.workers, || pb.inc(1))?;
    pb.finish();
    println!(
        "{described} on {} ({} episodes per cell, seeds from {}, {:.0} s)\n",
        a.suite,
        a.episodes,
        p.seed_start,
        started.elapsed().as_secs_f64()
    );
    println!("{}", p.markdown());
    println!("{}", p.target_summary());
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&p)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[derive(Args, Clone, Debug)]
pub struct CollectArgs {
    #[command(flatten)]
    pub tasks: TaskDir,
    /// Tasks to collect on (repeat or comma-separate).
    #[arg(long = "task", value_delimiter = ',', default_values_t = ["object_milk".to_string(), "object_ketchup".to_string()])]
    pub task: Vec<String>,
    #[arg(long, default_value = "assets/carrier")]
    pub carrier: PathBuf,
    #[command(flatten)]
    pub policy: RemotePolicyOptions,
    #[command(flatten)]
    pub options: CollectOptions,
    /// Records JSON (the reference format).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn collect(a: CollectArgs) -> Result<()> {
    let all = a.tasks.load()?;
    let tasks: Vec<Task> = task::select(&all, &a.task)?.into_iter().cloned().collect();
    let o = &a.options;
    let pb = bar((tasks.len() * o.rollouts) as u64, "collect");
    let source = a.policy.source(&a.carrier, None)?;
    let records = collect_records(&tasks, &source, o, || pb.inc(1))?;
    pb.finish();
    bas_core::records::save(&records, &a.out)?;
    println!(
        "{} records from {} rollouts of {} -> {}",
        records.len(),
        tasks.len() * o.rollouts,
        a.task.join(", "),
        a.out.display()
    );
    Ok(())
}
