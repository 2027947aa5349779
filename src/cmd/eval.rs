//! `bas eval`: a campaign of the frozen reference carrier in simulation, its chunks calibrated
//! through `bas serve` (started here, one server per checkpoint) or in process. Resumable: run the
//! same command again after a kill and it continues.

use anyhow::{Context, Result};
use bas_eval::runner::EvalOptions;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Args, Clone, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub options: EvalOptions,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: EvalArgs) -> Result<()> {
    let mut campaign = a.options.prepare(&a.out)?;
    let exe = std::env::current_exe().context("locating the bas executable")?;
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
