//! A shard of a campaign: some keys of a plan made elsewhere (a Ray driver's), run on this
//! machine with the local executor, each finished episode handed on as it comes. The driver's
//! files (carrier, checkpoints, task files, serve config) may sit at other paths here; every one
//! is checked against the sha256 the plan recorded before an episode runs, so a worker never
//! runs on a file the plan did not name.

use crate::campaign::{CampaignError, Key, Plan, Row};
use crate::runner::{BackendKind, Campaign, EvalOptions, RunError};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

/// What a worker needs besides the keys.
pub struct Shard {
    /// The driver's plan (`plan.json`).
    pub plan: Plan,
    /// The `bas eval` options the plan was made from, with their paths as the driver wrote them.
    pub options: EvalOptions,
    /// Where each of those paths' files are on this machine (a path missing here is used as is).
    pub files: HashMap<PathBuf, PathBuf>,
    /// Running `bas serve` processes by checkpoint path as the options name it (the node's);
    /// None: the shard starts its own.
    pub services: Option<HashMap<PathBuf, String>>,
    pub workers: usize,
}

impl Shard {
    fn local(&self, p: &Path) -> PathBuf {
        self.files.get(p).cloned().unwrap_or_else(|| p.to_path_buf())
    }

    /// Runs `keys` (each must be one of the plan's), handing each finished row to `sink`.
    /// Returns why it ended early, if it did.
    pub fn run(
        &self,
        keys: &[Key],
        bas_exe: &Path,
        stop: &AtomicBool,
        sink: impl FnMut(Row) -> Result<(), String>,
    ) -> Result<Option<String>, RunError> {
        let here = std::env::current_dir().unwrap_or_default();
        let (made, tasks, gate) = self.options.plan(&|p| self.local(p))?;
        self.plan.check_same(&made, &here).map_err(|e| match e {
            CampaignError::Changed { file, was, now, .. } => RunError::Setup(format!(
                "this worker's copy of {file} ({}) has sha256 {now}, the plan's is {was}: refused",
                self.local(Path::new(&file)).display()
            )),
            other => {
                RunError::Setup(format!("the options given do not make the driver's plan: {other}"))
            }
        })?;
        let all: std::collections::HashSet<Key> = self.plan.keys().into_iter().collect();
        if let Some(k) = keys.iter().find(|k| !all.contains(k)) {
            return Err(RunError::Setup(format!("key {k:?} is not one of the plan's episodes")));
        }
        // The plan with its checkpoints where they are here (backends and servers use them).
        let mut plan = self.plan.clone();
        for t in &mut plan.arms {
            if let Some(c) = &mut t.checkpoint {
                *c = self.local(c);
            }
        }
        let services: Option<HashMap<PathBuf, String>> = self
            .services
            .as_ref()
            .map(|s| s.iter().map(|(c, name)| (self.local(c), name.clone())).collect());
        // The options with their files where they are here, and this worker's thread count.
        let o = &self.options;
        let here = EvalOptions {
            carrier: self.local(&o.carrier),
            serve_config: o.serve_config.as_deref().map(|p| self.local(p)),
            record: o.record.as_deref().map(|p| self.local(p)),
            workers: self.workers,
            ..o.clone()
        };
        let campaign = Campaign {
            plan: &plan,
            tasks: &tasks,
            options: &here,
            gate: &gate,
            services: services.as_ref().filter(|_| o.backend == BackendKind::Service),
            bas_exe,
            meta: serde_json::Value::Null,
            summary_every: usize::MAX,
        };
        campaign.run_keys(keys, stop, sink)
    }
}

/// What `bas_py.cluster` reads from a prepared campaign directory, in `DIR/ray/`: the options
/// (`options.json`), every key of the plan (`keys.json`) and the paths whose files travel to
/// the workers (`paths.json`: each as the options name it and where it is here).
pub fn write_driver_files(options: &EvalOptions, plan: &Plan, dir: &Path) -> Result<(), RunError> {
    let ray = dir.join("ray");
    let io = |e: std::io::Error| RunError::Setup(format!("{}: {e}", ray.display()));
    std::fs::create_dir_all(&ray).map_err(io)?;
    let mut paths: Vec<&Path> = vec![&options.carrier, &options.tasks_dir];
    paths.extend(plan.arms.iter().filter_map(|t| t.checkpoint.as_deref()));
    paths.extend(options.serve_config.as_deref());
    paths.sort();
    paths.dedup();
    let paths: Vec<serde_json::Value> = paths
        .into_iter()
        .map(|p| {
            let here = std::path::absolute(p).map_err(io)?;
            Ok(serde_json::json!({"path": p, "local": here}))
        })
        .collect::<Result<_, RunError>>()?;
    let write = |name: &str, v: serde_json::Value| {
        std::fs::write(ray.join(name), serde_json::to_string_pretty(&v).expect("JSON")).map_err(io)
    };
    write("options.json", serde_json::to_value(options).expect("options serialise"))?;
    write("keys.json", serde_json::to_value(plan.keys()).expect("keys serialise"))?;
    write("paths.json", serde_json::Value::Array(paths))
}
