//! `bas eval`: a campaign of the frozen reference carrier in simulation, its chunks calibrated
//! through `bas serve` (started here, one server per checkpoint) or in process. Resumable: run the
//! same command again after a kill and it continues.

use super::serve::load_checkpoint;
use anyhow::{Context, Result, bail};
use bas_eval::campaign::{Arm, Plan, Row, Store, summarize};
use bas_eval::carrier::Carrier;
use bas_eval::rollout::{Backend, MaskSource, carrier_episode, run_parallel};
use bas_service::process::Servers;
use bas_gate::{Calibrate, Calibrator, GateConfig, Mode, ProbeView};
use bas_service::{Client, ClientOptions};
use bas_sim::intervention::Condition;
use bas_sim::task::{Task, load_dir};
use bas_sim::view::View;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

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
    pub backend: BackendKind,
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

/// The [gate] table of a serve config file (the reference's gate when there is none).
fn gate_of(config: Option<&Path>) -> Result<GateConfig> {
    #[derive(serde::Deserialize)]
    struct File {
        #[serde(default)]
        gate: GateConfig,
    }
    let Some(p) = config else { return Ok(GateConfig::default()) };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let f: File =
        toml::from_str(&text).with_context(|| format!("{}: invalid serve config", p.display()))?;
    f.gate.validate()?;
    Ok(f.gate)
}

#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq)]
pub enum BackendKind {
    Service,
    InProcess,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq)]
pub enum ProbeKind {
    Reference,
    Canonical,
}

fn parse_arm(s: &str, default_checkpoint: &Path) -> Result<Arm> {
    let (name, rest) = s.split_once('=').unwrap_or((s, s));
    let (mode, ckpt) =
        rest.split_once('@').map_or((rest, None), |(m, c)| (m, Some(PathBuf::from(c))));
    let mode: Mode = mode
        .parse()
        .with_context(|| format!("arm `{s}`: expected MODE, NAME=MODE or NAME=MODE@CHECKPOINT"))?;
    let checkpoint = match mode {
        Mode::Frozen => None,
        _ => Some(ckpt.unwrap_or_else(|| default_checkpoint.to_path_buf())),
    };
    Ok(Arm { name: name.to_string(), mode, checkpoint })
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
    let arms: Vec<Arm> =
        a.arms.iter().map(|s| parse_arm(s, &a.checkpoint)).collect::<Result<_>>()?;
    let mut names = std::collections::HashSet::new();
    if let Some(dup) = arms.iter().find(|arm| !names.insert(arm.name.clone())) {
        bail!("arm `{}` is named twice", dup.name);
    }
    let gate = gate_of(a.serve_config.as_deref())?;
    let settings = serde_json::json!({"carrier": a.carrier, "probe": format!("{:?}", a.probe), "mask": a.mask, "gate": &gate});
    let plan = Plan {
        tasks: a.tasks.clone(),
        conditions: a.conditions.clone(),
        arms: arms.clone(),
        seeds: a.seeds.clone(),
        episodes: a.episodes,
        settings,
    };
    let carrier = Carrier::load(&a.carrier)?;
    let size = carrier.config.image as u32;
    let mut store = Store::open(&a.out, &plan)?;
    let done = store.done();
    let todo: Vec<_> = plan.keys().into_iter().filter(|k| !done.contains(k)).collect();
    let conditions: HashMap<String, Condition> =
        a.conditions.iter().map(|c| (c.clone(), c.parse().expect("checked above"))).collect();

    // One calibrator (in process) or one server per checkpoint.
    let checkpoints: Vec<PathBuf> = {
        let mut v: Vec<PathBuf> = arms.iter().filter_map(|arm| arm.checkpoint.clone()).collect();
        v.sort();
        v.dedup();
        v
    };
    let mut servers = Servers::default();
    let mut services: HashMap<PathBuf, String> = HashMap::new();
    if a.backend == BackendKind::Service && !todo.is_empty() {
        let exe = std::env::current_exe().context("locating the bas executable")?;
        for (k, c) in checkpoints.iter().enumerate() {
            load_checkpoint(Some(c)).with_context(|| format!("checkpoint {}", c.display()))?;
            let service = format!("bas/eval-{}-{k}", std::process::id());
            let mut extra: Vec<&std::ffi::OsStr> = vec!["--max-clients".as_ref(), "16".as_ref()];
            if let Some(config) = &a.serve_config {
                extra.extend(["--config".as_ref(), config.as_os_str()]);
            }
            servers
                .spawn(&exe, &service, Some(c), &extra)
                .with_context(|| format!("starting bas serve for {}", c.display()))?;
            services.insert(c.clone(), service);
        }
    }
    let probe = match a.probe {
        ProbeKind::Reference => ProbeView::Reference,
        ProbeKind::Canonical => ProbeView::Canonical,
    };
    let mask = a.mask;

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    let pb = ProgressBar::new(plan.keys().len() as u64);
    pb.set_style(
        ProgressStyle::with_template("eval {bar:30} {pos}/{len} {elapsed} eta {eta} {msg}")
            .expect("static template"),
    );
    pb.set_position(done.len() as u64);
    let started = Instant::now();
    let init = || -> Result<(Carrier, View, HashMap<String, Box<dyn Calibrate>>), String> {
        let c = Carrier::load(&a.carrier).map_err(|e| e.to_string())?;
        let v = View::new(size, size).map_err(|e| e.to_string())?;
        let mut backends: HashMap<String, Box<dyn Calibrate>> = HashMap::new();
        for arm in &arms {
            let Some(ckpt) = &arm.checkpoint else { continue };
            let b: Box<dyn Calibrate> = match a.backend {
                BackendKind::Service => {
                    let opts =
                        ClientOptions { timeout: Duration::from_secs(20), ..Default::default() };
                    Box::new(Client::connect(&services[ckpt], opts).map_err(|e| e.to_string())?)
                }
                BackendKind::InProcess => {
                    let (cp, _) = load_checkpoint(Some(ckpt)).map_err(|e| e.to_string())?;
                    Box::new(Calibrator::new(cp, None, gate.clone()).map_err(|e| e.to_string())?)
                }
            };
            backends.insert(arm.name.clone(), b);
        }
        Ok((c, v, backends))
    };
    let mut failure = None;
    let mut since_summary = 0;
    let meta = |wall: f64| {
        serde_json::json!({
            "carrier": a.carrier.display().to_string(), "carrier_provenance": carrier.config.provenance.get("clean_success"),
            "checkpoint": a.checkpoint.display().to_string(), "backend": format!("{:?}", a.backend), "probe": format!("{:?}", a.probe),
            "mask": format!("{:?}", a.mask), "gate": &gate, "workers": a.workers, "wall_s_this_run": wall,
        })
    };
    run_parallel(
        &todo,
        a.workers,
        init,
        |(c, v, backends), key| {
            let arm = arms.iter().find(|arm| arm.name == key.arm).expect("keys come from the arms");
            let backend =
                backends.get_mut(&arm.name).map(|b| Backend { calibrate: b.as_mut(), probe });
            carrier_episode(
                &tasks[&key.task],
                conditions[&key.condition],
                key.scene_seed(),
                c,
                v,
                arm.mode,
                backend,
                mask,
            )
            .map(|result| Row { key: key.clone(), result })
        },
        |_, r| {
            match r {
                Ok(row) => {
                    if let Err(e) = store.append(row) {
                        failure = Some(e.to_string());
                        return false;
                    }
                    pb.inc(1);
                    since_summary += 1;
                    if since_summary >= 100 {
                        since_summary = 0;
                        let s =
                            summarize(&plan, &store.rows, meta(started.elapsed().as_secs_f64()));
                        let _ = super::write_json(&store.dir().join("campaign.json"), &s);
                    }
                }
                Err(e) => {
                    failure = Some(e);
                    return false;
                }
            }
            !stop.load(Ordering::Relaxed)
        },
    )
    .map_err(anyhow::Error::msg)?;
    pb.finish();
    drop(servers);
    let summary = summarize(&plan, &store.rows, meta(started.elapsed().as_secs_f64()));
    super::write_json(&store.dir().join("campaign.json"), &summary)?;
    if let Some(e) = failure {
        bail!(
            "campaign stopped: {e} ({} of {} episodes are in {})",
            summary.episodes_done,
            summary.episodes_planned,
            store.dir().display()
        );
    }
    println!(
        "{} of {} episodes in {} ({:.0} s this run)",
        summary.episodes_done,
        summary.episodes_planned,
        store.dir().display(),
        started.elapsed().as_secs_f64()
    );
    if stop.load(Ordering::Relaxed) {
        println!("stopped by a signal: run the same command again to continue");
    }
    print!("{}", bas_eval::report::markdown(&summary));
    Ok(())
}
