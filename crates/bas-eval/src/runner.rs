//! Running a campaign: the episodes of a plan not yet in its store, on worker threads, each with
//! its own carrier, renderer and calibration backends (a `bas_service::Client` per arm's
//! server, or a `Calibrator` in process). Servers are started here, one per checkpoint, and
//! stopped with SIGTERM when the run ends. A stop flag (SIGINT/SIGTERM in `bas eval`) ends the
//! run after the running episodes; the store keeps what finished, so the same plan resumes.

use crate::campaign::{Arm, Key, Plan, Row, SceneSeeds, Store, Summary, digest_dir, summarize};
use crate::can_path::{ArmPath, CanSetup, can_episode};
use crate::rollout::{Backend, MaskSource, RolloutError, carrier_episode};
use bas_carrier::Carrier;
use bas_carrier::parallel::run_parallel;
use bas_carrier::policy::{Policy, PolicySource, RemotePolicyOptions};
use bas_gate::{Calibrate, Calibrator, GateConfig, Mode, ProbeView};
use bas_service::config::{ServeFile, load_checkpoint};
use bas_service::process::Servers;
use bas_service::{Client, ClientOptions};
use bas_sim::intervention::Condition;
use bas_sim::task::Task;
use bas_sim::view::View;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Where the arms' chunks are calibrated.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum BackendKind {
    /// Through `bas serve` processes started from `Campaign::bas_exe`.
    Service,
    InProcess,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Sim(#[from] bas_sim::SimError),
    #[error(transparent)]
    Task(#[from] bas_sim::task::TaskError),
    #[error(transparent)]
    Service(#[from] bas_service::ServiceError),
    #[error(transparent)]
    Campaign(#[from] crate::campaign::CampaignError),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// The run stopped on an episode that could not run; what finished is in the store.
    #[error("campaign stopped: {message} ({done} of {planned} episodes are in {})", dir.display())]
    Stopped { message: String, done: usize, planned: usize, dir: PathBuf },
}

/// Everything a campaign run needs besides its plan: the options as `bas eval` took them (their
/// paths where they are here: a Ray worker's copies), and what the run adds.
pub struct Campaign<'a> {
    pub plan: &'a Plan,
    /// The plan's tasks by name.
    pub tasks: &'a HashMap<String, Task>,
    pub options: &'a EvalOptions,
    pub gate: &'a GateConfig,
    /// Running servers to calibrate through, by checkpoint (a Ray node's); None: start them.
    pub services: Option<&'a HashMap<PathBuf, String>>,
    /// The `bas` executable that `serve`s (service backend).
    pub bas_exe: &'a Path,
    /// Goes into the summary's meta (with `wall_s_this_run`).
    pub meta: serde_json::Value,
    /// The summary is rewritten to `campaign.json` every this many episodes.
    pub summary_every: usize,
}

/// A campaign as `bas eval` asks for it; [`EvalOptions::prepare`] makes its plan and opens (or
/// resumes) its store.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
// The fields' doc comments are the flags' --help text (`control[:K]`, `[gate]`), not rustdoc links.
#[allow(rustdoc::broken_intra_doc_links)]
pub struct EvalOptions {
    #[cfg_attr(feature = "cli", arg(long = "tasks-dir", default_value = "assets/tasks"))]
    pub tasks_dir: PathBuf,
    /// Tasks (repeat or comma-separate).
    #[cfg_attr(feature = "cli", arg(long = "task", value_delimiter = ',', default_values_t = ["object_milk".to_string(), "object_ketchup".to_string()]))]
    pub tasks: Vec<String>,
    /// clean, control[:K], break[:FAMILY], a preserving family (style, illumination, ...), or
    /// break[:FAMILY]+VISUAL (a break under a visual shift: the 2 x 2 gate design's fourth cell).
    #[cfg_attr(feature = "cli", arg(long, value_delimiter = ',', default_values_t = ["clean".to_string(), "control".to_string(), "break".to_string()]))]
    pub conditions: Vec<String>,
    /// Arms: MODE, or NAME=MODE, or NAME=MODE@CHECKPOINT_DIR (an ablation's checkpoint).
    /// Modes: frozen, core, random (the core's residual turned by a random rotation per episode),
    /// random_per_row (the earlier control: a fresh direction per row), pres, full, and oracle (pres whose gate is the expert's
    /// per-chunk judgement, the one false activation and false negative are counted against;
    /// simulation only).
    #[cfg_attr(feature = "cli", arg(long, value_delimiter = ',', default_values_t = ["frozen".to_string(), "core".to_string(), "random".to_string()]))]
    pub arms: Vec<String>,
    #[cfg_attr(feature = "cli", arg(long, value_delimiter = ',', default_values_t = [7u64, 11, 19, 23]))]
    pub seeds: Vec<u64>,
    /// Episodes per seed.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 50))]
    pub episodes: usize,
    /// The frozen carrier.
    #[cfg_attr(feature = "cli", arg(long, default_value = "assets/carrier"))]
    pub carrier: PathBuf,
    /// A policy server instead of the carrier (pres and full need the carrier's features).
    #[cfg_attr(feature = "cli", command(flatten))]
    #[serde(default)]
    pub remote: RemotePolicyOptions,
    /// The core's checkpoint for arms that name none.
    #[cfg_attr(feature = "cli", arg(long, default_value = "assets/sim-checkpoint"))]
    pub checkpoint: PathBuf,
    /// service: through `bas serve` processes started here; in-process: the calibrator here.
    #[cfg_attr(feature = "cli", arg(long, value_enum, default_value = "service"))]
    pub backend: BackendKind,
    /// Probe view: reference (the paper's background attenuation) or canonical (bas's).
    #[cfg_attr(feature = "cli", arg(long, default_value = "reference"))]
    pub probe: ProbeView,
    /// Probe mask: ground-truth (the arm + the instruction's objects), iou:X (a degraded subset),
    /// missed-target, random, or none (mask-free).
    #[cfg_attr(feature = "cli", arg(long, default_value = "ground-truth"))]
    pub mask: MaskSource,
    /// A `bas serve --config` TOML file for the calibration (its [gate] table is used in
    /// process too), e.g. `[gate]` `phase_unit = "chunks"`.
    #[cfg_attr(feature = "cli", arg(long))]
    pub serve_config: Option<PathBuf>,
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 2))]
    pub workers: usize,
    /// direct: the simulator's controller moves the arm; can: IK, chunk executor, driver and a
    /// virtual CAN bus to the physics-backed PiPER emulator, in real time (about 14 s an episode).
    #[cfg_attr(feature = "cli", arg(long, value_enum, default_value = "direct"))]
    pub arm_path: ArmPath,
    /// Rows of each chunk executed before the policy is queried again (default: the carrier's
    /// own `execute`, with --policy 5; at most the chunk length).
    #[cfg_attr(feature = "cli", arg(long))]
    pub execute: Option<usize>,
    /// With --arm-path can: write an MCAP per episode here (camera, measured joints, commands and
    /// their timing, the calibration trace; Foxglove schemas).
    #[cfg_attr(feature = "cli", arg(long))]
    pub record: Option<PathBuf>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        let strings = |s: &[&str]| s.iter().map(|s| s.to_string()).collect();
        Self {
            tasks_dir: "assets/tasks".into(),
            tasks: strings(&["object_milk", "object_ketchup"]),
            conditions: strings(&["clean", "control", "break"]),
            arms: strings(&["frozen", "core", "random"]),
            seeds: vec![7, 11, 19, 23],
            episodes: 50,
            carrier: "assets/carrier".into(),
            remote: RemotePolicyOptions::default(),
            checkpoint: "assets/sim-checkpoint".into(),
            backend: BackendKind::Service,
            probe: ProbeView::Reference,
            mask: MaskSource::GroundTruth,
            serve_config: None,
            workers: 2,
            arm_path: ArmPath::Direct,
            execute: None,
            record: None,
        }
    }
}

/// A campaign ready to run: its tasks, gate and store (on resume, the stored plan).
pub struct Prepared {
    pub options: EvalOptions,
    pub tasks: HashMap<String, Task>,
    pub gate: GateConfig,
    pub store: Store,
    meta: serde_json::Value,
}

impl EvalOptions {
    /// Checks every option, makes the plan (with the sha256 of the carrier's and each
    /// checkpoint's files) and opens the store in `out`, resuming what is there.
    pub fn prepare(&self, out: &Path) -> Result<Prepared, RunError> {
        let (plan, tasks, gate) = self.plan(&|p| p.to_path_buf())?;
        if let Some(d) = &self.record {
            std::fs::create_dir_all(d)
                .map_err(|e| RunError::Setup(format!("--record {}: {e}", d.display())))?;
        }
        let source = self.policy_source()?;
        let (shape, described) = source.shape_and_description().map_err(RolloutError::from)?;
        let store = Store::open(out, &plan)?;
        let mut meta = serde_json::json!({
            "policy": described,
            "checkpoint": self.checkpoint.display().to_string(), "backend": format!("{:?}", self.backend), "probe": format!("{:?}", self.probe),
            "mask": format!("{:?}", self.mask), "gate": &gate, "workers": self.workers,
            "execute": shape.execute,
        });
        if let PolicySource::Carrier { dir, .. } = &source {
            let carrier = Carrier::load(dir).map_err(RolloutError::from)?;
            meta["carrier"] = dir.display().to_string().into();
            meta["carrier_provenance"] =
                carrier.config.provenance.get("clean_success").cloned().into();
        }
        Ok(Prepared { options: self.clone(), tasks, gate, store, meta })
    }

    /// The carrier, or the policy server --policy names.
    pub fn policy_source(&self) -> Result<PolicySource, RolloutError> {
        Ok(self.remote.source(&self.carrier, self.execute)?)
    }

    /// The plan, its tasks and gate. Every file is read at `at(path)` (where a Ray worker keeps
    /// the driver's files), while the plan names each path as the options do.
    pub fn plan(
        &self,
        at: &dyn Fn(&Path) -> PathBuf,
    ) -> Result<(Plan, HashMap<String, Task>, GateConfig), RunError> {
        let all = bas_sim::task::load_dir(&at(&self.tasks_dir))?;
        let mut tasks = HashMap::new();
        for name in &self.tasks {
            tasks.insert(name.clone(), bas_sim::task::find(&all, name)?.clone());
        }
        for c in &self.conditions {
            c.parse::<Condition>()?;
        }
        if self.record.is_some() && self.arm_path != ArmPath::Can {
            return Err(RunError::Setup(
                "--record writes the CAN path's episodes; add --arm-path can (the direct path records with `bas sim record`)".into(),
            ));
        }
        if self.seeds.is_empty() || self.episodes == 0 {
            return Err(RunError::Setup("--seeds and --episodes must not be empty or 0".into()));
        }
        let arms: Vec<Arm> =
            self.arms.iter().map(|s| Arm::parse(s, &self.checkpoint)).collect::<Result<_, _>>()?;
        let mut names = std::collections::HashSet::new();
        if let Some(dup) = arms.iter().find(|t| !names.insert(t.name.clone())) {
            return Err(RunError::Setup(format!("arm `{}` is named twice", dup.name)));
        }
        let gate = ServeFile::gate_of(self.serve_config.as_deref().map(at).as_deref())?;
        let source = self.policy_source()?;
        if let PolicySource::Remote { url, .. } = &source
            && let Some(t) = arms.iter().find(|t| matches!(t.mode, Mode::Pres | Mode::Full))
        {
            return Err(RunError::Setup(format!(
                "arm `{}` ({}) reads the carrier's visual features, the gate's evidence; the policy server {url} has none (with --policy: frozen, core, random, random_per_row)",
                t.name, t.mode
            )));
        }
        let mut settings = serde_json::json!({"probe": format!("{:?}", self.probe), "mask": self.mask, "gate": &gate});
        // A plan of the carrier keeps its earlier shape ("carrier": its directory).
        match &source {
            PolicySource::Carrier { .. } => settings["carrier"] = source.settings(),
            PolicySource::Remote { .. } => settings["policy"] = source.settings(),
        }
        // Each only when not the default, so plans written before the option resume.
        if self.arm_path == ArmPath::Can {
            settings["arm_path"] = serde_json::json!(self.arm_path);
        }
        if let Some(n) = self.execute {
            // Checked against the carrier's chunk length where it is loaded.
            settings["execute"] = n.into();
        }
        let mut files = std::collections::BTreeMap::new();
        let carrier = matches!(source, PolicySource::Carrier { .. }).then_some(&self.carrier);
        for dir in carrier.into_iter().chain(arms.iter().filter_map(|t| t.checkpoint.as_ref())) {
            files.insert(dir.display().to_string(), digest_dir(&at(dir))?);
        }
        let plan = Plan {
            tasks: self.tasks.clone(),
            conditions: self.conditions.clone(),
            arms,
            seeds: self.seeds.clone(),
            episodes: self.episodes,
            settings,
            scene_seeds: SceneSeeds::Wide,
            files,
        };
        plan.validate()?;
        Ok((plan, tasks, gate))
    }
}

impl Prepared {
    /// Runs the episodes the store lacks (servers from `bas_exe`); `tick` per finished episode.
    pub fn run(
        &mut self,
        bas_exe: &Path,
        stop: &AtomicBool,
        tick: impl FnMut(),
    ) -> Result<Finished, RunError> {
        let o = &self.options;
        let plan = self.store.plan.clone();
        let campaign = Campaign {
            plan: &plan,
            tasks: &self.tasks,
            options: o,
            gate: &self.gate,
            services: None,
            bas_exe,
            meta: self.meta.clone(),
            summary_every: 100,
        };
        campaign.run(&mut self.store, stop, tick)
    }
}

impl Prepared {
    /// The summary of what the store holds now, saved to `campaign.json` (after another
    /// process, a Ray driver, appended to the store).
    pub fn summarize_store(&self, wall_s: f64) -> Result<Summary, RunError> {
        let store = Store::open(self.store.dir(), &self.store.plan)?;
        let mut meta = self.meta.clone();
        meta["wall_s_this_run"] = wall_s.into();
        let summary = summarize(&store.plan, &store.rows, meta);
        summary.save(store.dir())?;
        Ok(summary)
    }
}

/// How a run ended (the error is `RunError::Stopped` when an episode failed).
pub struct Finished {
    pub summary: Summary,
    pub dir: PathBuf,
    pub wall_s: f64,
    pub stopped_by_flag: bool,
}

impl Campaign<'_> {
    /// Runs what `store` lacks; `tick` is called per finished episode.
    pub fn run(
        &self,
        store: &mut Store,
        stop: &AtomicBool,
        mut tick: impl FnMut(),
    ) -> Result<Finished, RunError> {
        let done = store.done();
        let todo: Vec<_> = self.plan.keys().into_iter().filter(|k| !done.contains(k)).collect();
        let started = Instant::now();
        let meta = |wall: f64| {
            let mut m = self.meta.clone();
            m["wall_s_this_run"] = wall.into();
            m
        };
        let mut since_summary = 0;
        let failure = self.run_keys(&todo, stop, |row| {
            store.append(row).map_err(|e| e.to_string())?;
            tick();
            since_summary += 1;
            if since_summary >= self.summary_every.max(1) {
                since_summary = 0;
                let s = summarize(self.plan, &store.rows, meta(started.elapsed().as_secs_f64()));
                if let Err(e) = s.save(store.dir()) {
                    tracing::warn!("{e}");
                }
            }
            Ok(())
        })?;
        let wall_s = started.elapsed().as_secs_f64();
        let summary = summarize(self.plan, &store.rows, meta(wall_s));
        summary.save(store.dir())?;
        if let Some(message) = failure {
            return Err(RunError::Stopped {
                message,
                done: summary.episodes_done,
                planned: summary.episodes_planned,
                dir: store.dir().to_path_buf(),
            });
        }
        Ok(Finished {
            summary,
            dir: store.dir().to_path_buf(),
            wall_s,
            stopped_by_flag: stop.load(Ordering::Relaxed),
        })
    }

    /// Runs the episodes of `todo`, handing each finished one to `sink` (which may refuse it and
    /// so end the run); servers are started here unless `services` names running ones. Returns
    /// why the run ended early, if it did (an episode that could not run or a refused row).
    pub fn run_keys(
        &self,
        todo: &[Key],
        stop: &AtomicBool,
        mut sink: impl FnMut(Row) -> Result<(), String>,
    ) -> Result<Option<String>, RunError> {
        let setup = |e: String| RunError::Setup(e);
        let conditions: HashMap<String, Condition> = self
            .plan
            .conditions
            .iter()
            .map(|c| c.parse().map(|p| (c.clone(), p)))
            .collect::<Result<_, bas_sim::SimError>>()
            .map_err(RolloutError::from)?;
        for t in &self.plan.tasks {
            if !self.tasks.contains_key(t) {
                return Err(setup(format!("the plan's task `{t}` was not given")));
            }
        }
        let o = self.options;
        let policy = o.policy_source()?;
        let image = policy.shape_and_description().map_err(RolloutError::from)?.0.image as u32;

        // One server per checkpoint (service backend), unless running ones were given.
        let mut servers = Servers::default();
        let mut services: HashMap<PathBuf, String> = self.services.cloned().unwrap_or_default();
        if o.backend == BackendKind::Service && !todo.is_empty() && self.services.is_none() {
            let mut checkpoints: Vec<&PathBuf> =
                self.plan.arms.iter().filter_map(|a| a.checkpoint.as_ref()).collect();
            checkpoints.sort();
            checkpoints.dedup();
            for (k, c) in checkpoints.iter().enumerate() {
                load_checkpoint(Some(c))
                    .map_err(|e| setup(format!("checkpoint {}: {e}", c.display())))?;
                let service = format!("bas/eval-{}-{k}", std::process::id());
                let mut extra: Vec<&std::ffi::OsStr> =
                    vec!["--max-clients".as_ref(), "16".as_ref()];
                if let Some(config) = &o.serve_config {
                    extra.extend(["--config".as_ref(), config.as_os_str()]);
                }
                servers
                    .spawn(self.bas_exe, &service, Some(c), &extra)
                    .map_err(|e| setup(format!("starting bas serve for {}: {e}", c.display())))?;
                services.insert((*c).clone(), service);
            }
        }

        let init =
            || -> Result<(Box<dyn Policy>, View, HashMap<String, Box<dyn Calibrate>>), RolloutError> {
                let c = policy.open()?;
                let v = View::new(image, image)?;
                let mut backends: HashMap<String, Box<dyn Calibrate>> = HashMap::new();
                for arm in &self.plan.arms {
                    let Some(ckpt) = &arm.checkpoint else { continue };
                    backends.insert(
                        arm.name.clone(),
                        self.backend_for(ckpt, &services)
                            .map_err(|e| RolloutError::Setup(Box::new(e)))?,
                    );
                }
                Ok((c, v, backends))
            };
        let mut failure = None;
        run_parallel(
            todo,
            o.workers,
            init,
            |(c, v, backends), key| {
                let arm: &Arm = self
                    .plan
                    .arms
                    .iter()
                    .find(|arm| arm.name == key.arm)
                    .expect("keys come from the arms");
                let backend = backends.get_mut(&arm.name).map(|b| Backend {
                    calibrate: b.as_mut(),
                    probe: o.probe,
                    oracle_gate: arm.oracle_gate,
                });
                let (task, condition) = (&self.tasks[&key.task], conditions[&key.condition]);
                let seed = self.plan.scene_seed(key);
                match o.arm_path {
                    ArmPath::Direct => {
                        carrier_episode(task, condition, seed, &**c, v, arm.mode, backend, o.mask)
                    }
                    ArmPath::Can => {
                        // Each episode has a bus of its own.
                        static EPISODES: AtomicUsize = AtomicUsize::new(0);
                        let n = EPISODES.fetch_add(1, Ordering::Relaxed);
                        let bus = format!("bas-eval-{}-{n}", std::process::id());
                        let file = o.record.as_ref().map(|d| {
                            d.join(format!(
                                "{}-{}-{}-{}-{}.mcap",
                                key.task,
                                key.condition.replace([':', '+'], "_"),
                                key.arm,
                                key.seed,
                                key.episode
                            ))
                        });
                        let setup = CanSetup { bus: &bus, record: file.as_deref() };
                        can_episode(
                            task, condition, seed, &**c, v, arm.mode, backend, o.mask, setup,
                        )
                    }
                }
                .map(|result| Row { key: key.clone(), result })
            },
            |_, r| {
                let refused = match r {
                    Ok(row) => sink(row).err(),
                    Err(e) => Some(e.to_string()),
                };
                if refused.is_some() {
                    failure = refused;
                    return false;
                }
                !stop.load(Ordering::Relaxed)
            },
        )?;
        drop(servers);
        Ok(failure)
    }

    fn backend_for(
        &self,
        ckpt: &Path,
        services: &HashMap<PathBuf, String>,
    ) -> Result<Box<dyn Calibrate>, bas_service::ServiceError> {
        Ok(match self.options.backend {
            BackendKind::Service => {
                let opts = ClientOptions { timeout: Duration::from_secs(20), ..Default::default() };
                Box::new(Client::connect(&services[ckpt], opts)?)
            }
            BackendKind::InProcess => {
                let (cp, _) = load_checkpoint(Some(ckpt))?;
                Box::new(Calibrator::new(cp, None, self.gate.clone())?)
            }
        })
    }
}

#[cfg(all(test, feature = "cli"))]
mod tests {
    /// The flags' defaults are `Default` (the library and `bas eval` cannot drift apart).
    #[test]
    fn flag_defaults_are_the_library_defaults() {
        use clap::Parser;
        #[derive(Parser)]
        struct Flags {
            #[command(flatten)]
            o: super::EvalOptions,
        }
        assert_eq!(Flags::parse_from(["eval"]).o, super::EvalOptions::default());
    }
}
