//! `bas eval`: a campaign of the frozen reference carrier in simulation, its chunks calibrated
//! through `bas serve` (started here, one server per checkpoint) or in process. Resumable: run the
//! same command again after a kill and it continues.

use anyhow::{Context, Result, bail};
use bas_eval::campaign::{Plan, SceneSeeds, Store, Treatment, digest_dir};
use bas_eval::carrier::Carrier;
use bas_eval::rollout::MaskSource;
use bas_eval::runner::{BackendKind, Campaign};
use bas_gate::ProbeView;
use bas_service::config::ServeFile;
use bas_sim::intervention::Condition;
use bas_sim::task::{Task, load_dir};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Args, Clone, Debug)]
pub struct EvalArgs {
    #[arg(long = "tasks-dir", default_value = "assets/tasks")]
    pub tasks_dir: PathBuf,
    /// Tasks (repeat or comma-separate).
    #[arg(long = "task", value_delimiter = ',', default_values_t = ["object_milk".to_string(), "object_ketchup".to_string()])]
    pub tasks: Vec<String>,
    /// clean, control[:K], break[:FAMILY], a preserving family (style, illumination, ...), or
    /// break[:FAMILY]+VISUAL (a break under a visual shift: the 2 x 2 gate design's fourth cell).
    #[arg(long, value_delimiter = ',', default_values_t = ["clean".to_string(), "control".to_string(), "break".to_string()])]
    pub conditions: Vec<String>,
    /// Arms: MODE, or NAME=MODE, or NAME=MODE@CHECKPOINT_DIR (an ablation's checkpoint).
    /// Modes: frozen, core, random, pres, full.
    #[arg(long, value_delimiter = ',', default_values_t = ["frozen".to_string(), "core".to_string(), "random".to_string()])]
    pub arms: Vec<String>,
    #[arg(long, value_delimiter = ',', default_values_t = [7u64, 11, 19, 23])]
    pub seeds: Vec<u64>,
    /// Episodes per seed.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// The frozen carrier.
    #[arg(long, default_value = "assets/carrier")]
    pub carrier: PathBuf,
    /// The core's checkpoint for arms that name none.
    #[arg(long, default_value = "assets/sim-checkpoint")]
    pub checkpoint: PathBuf,
    /// service: through `bas serve` processes started here; in-process: the calibrator here.
    #[arg(long, value_enum, default_value = "service")]
    pub backend: BackendArg,
    /// Probe view: reference (the paper's background attenuation) or canonical (bas's).
    #[arg(long, value_enum, default_value = "reference")]
    pub probe: ProbeKind,
    /// Probe mask: ground-truth (the arm + the instruction's objects), iou:X (a degraded subset),
    /// missed-target, random, or none (mask-free).
    #[arg(long, default_value = "ground-truth")]
    pub mask: MaskSource,
    /// A `bas serve --config` TOML file for the calibration (its [gate] table is used in
    /// process too), e.g. `[gate]` `phase_unit = "chunks"`.
    #[arg(long)]
    pub serve_config: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq)]
pub enum BackendArg {
    Service,
    InProcess,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq)]
pub enum ProbeKind {
    Reference,
    Canonical,
}

pub fn run(a: EvalArgs) -> Result<()> {
    let all = load_dir(&a.tasks_dir)?;
    let mut tasks: HashMap<String, Task> = HashMap::new();
    for name in &a.tasks {
        let t = all
            .iter()
            .find(|t| &t.name == name)
            .with_context(|| format!("no task `{name}` in {}", a.tasks_dir.display()))?;
        tasks.insert(name.clone(), t.clone());
    }
    for c in &a.conditions {
        c.parse::<Condition>().map_err(anyhow::Error::msg)?;
    }
    if a.seeds.is_empty() || a.episodes == 0 {
        bail!("--seeds and --episodes must not be empty or 0");
    }
    let arms: Vec<Treatment> = a
        .arms
        .iter()
        .map(|s| Treatment::parse(s, &a.checkpoint))
        .collect::<Result<_, String>>()
        .map_err(anyhow::Error::msg)?;
    let mut names = std::collections::HashSet::new();
    if let Some(dup) = arms.iter().find(|arm| !names.insert(arm.name.clone())) {
        bail!("arm `{}` is named twice", dup.name);
    }
    let gate = ServeFile::gate_of(a.serve_config.as_deref())?;
    let settings = serde_json::json!({"carrier": a.carrier, "probe": format!("{:?}", a.probe), "mask": a.mask, "gate": &gate});
    // The sha256 of the carrier's and every checkpoint's files: a resume against changed files
    // is refused.
    let mut files = std::collections::BTreeMap::new();
    for dir in std::iter::once(&a.carrier).chain(arms.iter().filter_map(|a| a.checkpoint.as_ref()))
    {
        files.insert(dir.display().to_string(), digest_dir(dir)?);
    }
    let plan = Plan {
        tasks: a.tasks.clone(),
        conditions: a.conditions.clone(),
        treatments: arms,
        seeds: a.seeds.clone(),
        episodes: a.episodes,
        settings,
        scene_seeds: SceneSeeds::Wide,
        files,
    };
    plan.validate().map_err(anyhow::Error::msg)?;
    let carrier = Carrier::load(&a.carrier)?;
    let mut store = Store::open(&a.out, &plan)?;
    let backend = match a.backend {
        BackendArg::Service => BackendKind::Service,
        BackendArg::InProcess => BackendKind::InProcess,
    };
    let probe = match a.probe {
        ProbeKind::Reference => ProbeView::Reference,
        ProbeKind::Canonical => ProbeView::Canonical,
    };
    let meta = serde_json::json!({
        "carrier": a.carrier.display().to_string(), "carrier_provenance": carrier.config.provenance.get("clean_success"),
        "checkpoint": a.checkpoint.display().to_string(), "backend": format!("{:?}", backend), "probe": format!("{:?}", a.probe),
        "mask": format!("{:?}", a.mask), "gate": &gate, "workers": a.workers,
    });
    let exe = std::env::current_exe().context("locating the bas executable")?;
    // A resumed campaign runs its stored plan (its own scene seeding).
    let plan = store.plan.clone();
    let campaign = Campaign {
        plan: &plan,
        tasks: &tasks,
        carrier: &a.carrier,
        backend,
        probe,
        mask: a.mask,
        gate: &gate,
        serve_config: a.serve_config.as_deref(),
        bas_exe: &exe,
        workers: a.workers,
        meta,
        summary_every: 100,
    };

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    let pb = ProgressBar::new(plan.keys().len() as u64);
    pb.set_style(
        ProgressStyle::with_template("eval {bar:30} {pos}/{len} {elapsed} eta {eta} {msg}")
            .expect("static template"),
    );
    pb.set_position(store.rows.len() as u64);
    let done = campaign.run(&mut store, &stop, || pb.inc(1))?;
    pb.finish();
    println!(
        "{} of {} episodes in {} ({:.0} s this run)",
        done.summary.episodes_done,
        done.summary.episodes_planned,
        done.dir.display(),
        done.wall_s
    );
    if done.stopped_by_flag {
        println!("stopped by a signal: run the same command again to continue");
    }
    print!("{}", bas_eval::report::markdown(&done.summary));
    Ok(())
}
