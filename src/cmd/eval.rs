//! `bas eval`: a campaign of the frozen reference carrier in simulation, its chunks calibrated
//! through `bas serve` (started here, one server per checkpoint) or in process. Resumable: run the
//! same command again after a kill and it continues. `--executor ray` hands the episodes to
//! `python -m bas_py.cluster` (Ray tasks of a few episodes each, one `bas serve` per node).

use anyhow::{Context, Result, bail};
use bas_eval::runner::EvalOptions;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Clone, Copy, Debug, PartialEq, ValueEnum)]
pub enum Executor {
    /// Worker threads in this process.
    Local,
    /// Ray tasks (`bas_py.cluster`; a local Ray instance unless --ray-address is given).
    Ray,
}

#[derive(Args, Clone, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub options: EvalOptions,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "local")]
    pub executor: Executor,
    /// With --executor ray: the cluster to join (e.g. ray://head:10001 or auto); none starts a
    /// local Ray instance for the run. --workers is the number of Ray worker processes.
    #[arg(long)]
    pub ray_address: Option<String>,
    /// With --executor ray: episodes per Ray task.
    #[arg(long, default_value_t = 4)]
    pub shard_episodes: usize,
}

pub fn run(a: EvalArgs) -> Result<()> {
    let mut campaign = a.options.prepare(&a.out)?;
    let exe = std::env::current_exe().context("locating the bas executable")?;
    if a.executor == Executor::Ray {
        return run_on_ray(&a, &campaign, &exe);
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    let pb = ProgressBar::new(campaign.store.plan.keys().len() as u64);
    pb.set_style(
        ProgressStyle::with_template("eval {bar:30} {pos}/{len} {elapsed} eta {eta} {msg}")
            .expect("static template"),
    );
    pb.set_position(campaign.store.rows.len() as u64);
    let done = campaign.run(&exe, &stop, || pb.inc(1))?;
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

/// The plan and store are made here; `python -m bas_py.cluster eval DIR` runs the episodes and
/// alone appends to the store; the summary is made here from what it appended.
fn run_on_ray(
    a: &EvalArgs,
    campaign: &bas_eval::runner::Prepared,
    exe: &std::path::Path,
) -> Result<()> {
    if a.shard_episodes == 0 {
        bail!("--shard-episodes 0: expected at least 1 episode per Ray task");
    }
    bas_eval::shard::write_driver_files(&a.options, &campaign.store.plan, &a.out)?;
    let python = std::env::var_os("BAS_PYTHON").unwrap_or_else(|| "python3".into());
    let probe = std::process::Command::new(&python)
        .args(["-c", "import ray, bas_py.cluster"])
        .output()
        .with_context(|| {
            format!(
                "running {} (set $BAS_PYTHON to the Python with ray and bas_py)",
                python.to_string_lossy()
            )
        })?;
    if !probe.status.success() {
        bail!(
            "--executor ray needs `ray` and `bas_py` in {} ($BAS_PYTHON or python3): pip install 'ray==2.*' and the bas_py wheel (README \"Python\"); it said: {}",
            python.to_string_lossy(),
            String::from_utf8_lossy(&probe.stderr).trim()
        );
    }
    let started = std::time::Instant::now();
    let mut cmd = std::process::Command::new(&python);
    cmd.args(["-m", "bas_py.cluster", "eval"])
        .arg(&a.out)
        .arg("--bas")
        .arg(exe)
        .args(["--workers", &a.options.workers.to_string()])
        .args(["--shard-episodes", &a.shard_episodes.to_string()]);
    if let Some(addr) = &a.ray_address {
        cmd.args(["--address", addr]);
    }
    let status = cmd.status().context("starting the Ray driver")?;
    let summary = campaign.summarize_store(started.elapsed().as_secs_f64())?;
    println!(
        "{} of {} episodes in {} ({:.0} s this run, Ray)",
        summary.episodes_done,
        summary.episodes_planned,
        a.out.display(),
        started.elapsed().as_secs_f64()
    );
    print!("{}", bas_eval::report::markdown(&summary));
    if !status.success() {
        bail!(
            "the Ray driver failed ({status}); what finished is in {}: run the same command again to continue",
            a.out.display()
        );
    }
    Ok(())
}
