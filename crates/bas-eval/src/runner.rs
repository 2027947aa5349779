//! Running a campaign: the episodes of a plan not yet in its store, on worker threads, each with
//! its own carrier, renderer and calibration backends (a `bas_service::Client` per treatment's
//! server, or a `Calibrator` in process). Servers are started here, one per checkpoint, and
//! stopped with SIGTERM when the run ends. A stop flag (SIGINT/SIGTERM in `bas eval`) ends the
//! run after the running episodes; the store keeps what finished, so the same plan resumes.

use crate::campaign::{Plan, Row, Store, Summary, Treatment, summarize};
use crate::carrier::Carrier;
use crate::rollout::{Backend, MaskSource, RolloutError, carrier_episode, run_parallel};
use bas_gate::{Calibrate, Calibrator, GateConfig, ProbeView};
use bas_service::config::load_checkpoint;
use bas_service::process::Servers;
use bas_service::{Client, ClientOptions};
use bas_sim::intervention::Condition;
use bas_sim::task::Task;
use bas_sim::view::View;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Where the treatments' chunks are calibrated.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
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
    Campaign(#[from] crate::campaign::CampaignError),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// The run stopped on an episode that could not run; what finished is in the store.
    #[error("campaign stopped: {message} ({done} of {planned} episodes are in {})", dir.display())]
    Stopped { message: String, done: usize, planned: usize, dir: PathBuf },
}

/// Everything a campaign run needs besides its plan.
pub struct Campaign<'a> {
    pub plan: &'a Plan,
    /// The plan's tasks by name.
    pub tasks: &'a HashMap<String, Task>,
    pub carrier: &'a Path,
    pub backend: BackendKind,
    pub probe: ProbeView,
    pub mask: MaskSource,
    pub gate: &'a GateConfig,
    /// A `bas serve --config` file for the servers.
    pub serve_config: Option<&'a Path>,
    /// The `bas` executable that `serve`s (service backend).
    pub bas_exe: &'a Path,
    pub workers: usize,
    /// Goes into the summary's meta (with `wall_s_this_run`).
    pub meta: serde_json::Value,
    /// The summary is rewritten to `campaign.json` every this many episodes.
    pub summary_every: usize,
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
        let setup = |e: String| RunError::Setup(e);
        let done = store.done();
        let todo: Vec<_> = self.plan.keys().into_iter().filter(|k| !done.contains(k)).collect();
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
        let image = Carrier::load(self.carrier).map_err(RolloutError::from)?.config.image as u32;

        // One server per checkpoint (service backend).
        let mut checkpoints: Vec<&PathBuf> =
            self.plan.treatments.iter().filter_map(|a| a.checkpoint.as_ref()).collect();
        checkpoints.sort();
        checkpoints.dedup();
        let mut servers = Servers::default();
        let mut services: HashMap<PathBuf, String> = HashMap::new();
        if self.backend == BackendKind::Service && !todo.is_empty() {
            for (k, c) in checkpoints.iter().enumerate() {
                load_checkpoint(Some(c))
                    .map_err(|e| setup(format!("checkpoint {}: {e}", c.display())))?;
                let service = format!("bas/eval-{}-{k}", std::process::id());
                let mut extra: Vec<&std::ffi::OsStr> =
                    vec!["--max-clients".as_ref(), "16".as_ref()];
                if let Some(config) = self.serve_config {
                    extra.extend(["--config".as_ref(), config.as_os_str()]);
                }
                servers
                    .spawn(self.bas_exe, &service, Some(c), &extra)
                    .map_err(|e| setup(format!("starting bas serve for {}: {e}", c.display())))?;
                services.insert((*c).clone(), service);
            }
        }

        let started = Instant::now();
        let meta = |wall: f64| {
            let mut m = self.meta.clone();
            m["wall_s_this_run"] = wall.into();
            m
        };
        let init =
            || -> Result<(Carrier, View, HashMap<String, Box<dyn Calibrate>>), RolloutError> {
                let c = Carrier::load(self.carrier)?;
                let v = View::new(image, image)?;
                let mut backends: HashMap<String, Box<dyn Calibrate>> = HashMap::new();
                for arm in &self.plan.treatments {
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
        let mut since_summary = 0;
        run_parallel(
            &todo,
            self.workers,
            init,
            |(c, v, backends), key| {
                let arm: &Treatment = self
                    .plan
                    .treatments
                    .iter()
                    .find(|arm| arm.name == key.treatment)
                    .expect("keys come from the arms");
                let backend = backends
                    .get_mut(&arm.name)
                    .map(|b| Backend { calibrate: b.as_mut(), probe: self.probe });
                carrier_episode(
                    &self.tasks[&key.task],
                    conditions[&key.condition],
                    self.plan.scene_seed(key),
                    c,
                    v,
                    arm.mode,
                    backend,
                    self.mask,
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
                        tick();
                        since_summary += 1;
                        if since_summary >= self.summary_every.max(1) {
                            since_summary = 0;
                            let s = summarize(
                                self.plan,
                                &store.rows,
                                meta(started.elapsed().as_secs_f64()),
                            );
                            if let Err(e) = s.save(store.dir()) {
                                tracing::warn!("{e}");
                            }
                        }
                    }
                    Err(e) => {
                        failure = Some(e.to_string());
                        return false;
                    }
                }
                !stop.load(Ordering::Relaxed)
            },
        )?;
        drop(servers);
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

    fn backend_for(
        &self,
        ckpt: &Path,
        services: &HashMap<PathBuf, String>,
    ) -> Result<Box<dyn Calibrate>, bas_service::ServiceError> {
        Ok(match self.backend {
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
