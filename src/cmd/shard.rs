//! `bas eval-shard`: what a Ray worker runs (`bas_py.cluster`): some episodes of a campaign
//! planned by `bas eval --executor ray`, their rows printed as JSON lines as they finish.

use anyhow::{Context, Result, bail};
use bas_eval::campaign::{Key, Plan};
use bas_eval::runner::EvalOptions;
use bas_eval::shard::Shard;
use clap::Args;
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(Args, Clone, Debug)]
pub struct ShardArgs {
    /// The campaign's plan.json.
    #[arg(long)]
    pub plan: PathBuf,
    /// The `bas eval` options the plan was made from, as JSON (ray/options.json).
    #[arg(long)]
    pub options: PathBuf,
    /// The episodes to run: a JSON list of keys.
    #[arg(long)]
    pub keys: PathBuf,
    /// PATH=LOCAL: the files of PATH (as the options name it) are in LOCAL here. Repeatable.
    #[arg(long = "file", value_parser = pair::<PathBuf>)]
    pub files: Vec<(PathBuf, PathBuf)>,
    /// CHECKPOINT=SERVICE: calibrate CHECKPOINT's arms through this running `bas serve`
    /// (the node's). Without any, the shard starts its own servers.
    #[arg(long = "service", value_parser = pair::<String>)]
    pub services: Vec<(PathBuf, String)>,
    /// Episodes at once in this process.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
}

fn pair<T: for<'a> From<&'a str>>(s: &str) -> Result<(PathBuf, T), String> {
    s.split_once('=')
        .map(|(a, b)| (a.into(), b.into()))
        .ok_or_else(|| format!("`{s}`: expected PATH=VALUE"))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &PathBuf, what: &str) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not {what}", path.display()))
}

pub fn run(a: ShardArgs) -> Result<()> {
    let plan: Plan = read_json(&a.plan, "a campaign plan")?;
    let options: EvalOptions = read_json(&a.options, "bas eval options")?;
    let keys: Vec<Key> = read_json(&a.keys, "a JSON list of episode keys")?;
    let services: HashMap<PathBuf, String> = a.services.into_iter().collect();
    let shard = Shard {
        plan,
        options,
        files: a.files.into_iter().collect(),
        services: (!services.is_empty()).then_some(services),
        workers: a.workers,
    };
    let exe = std::env::current_exe().context("locating the bas executable")?;
    let stop = AtomicBool::new(false);
    let mut out = std::io::stdout().lock();
    let failure = shard.run(&keys, &exe, &stop, |row| {
        let line = serde_json::to_string(&row).map_err(|e| e.to_string())?;
        writeln!(out, "{line}").and_then(|_| out.flush()).map_err(|e| format!("stdout: {e}"))
    })?;
    if let Some(message) = failure {
        bail!("shard stopped: {message}");
    }
    Ok(())
}
