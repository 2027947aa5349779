//! `bas report`: Markdown tables shaped like the paper's from a campaign's JSON, and with
//! `--plots` its PNG figures (`plots`).

use anyhow::{Context, Result};
use bas_eval::campaign::load_summary;
use bas_eval::report::markdown;
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct ReportArgs {
    /// A campaign directory (`bas eval --out`); its summary is recomputed from `episodes.jsonl`.
    #[arg(long)]
    pub campaign: PathBuf,
    /// Markdown output (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write PNG figures here: process.png (success, changed-task decomposition, steps) and
    /// action-gap.png (action-space separation).
    #[arg(long)]
    pub plots: Option<PathBuf>,
}

pub fn run(a: ReportArgs) -> Result<()> {
    let summary = load_summary(&a.campaign)?;
    let text = markdown(&summary);
    if let Some(dir) = &a.plots {
        for p in bas_eval::plots::write(&summary, dir)? {
            eprintln!("wrote {}", p.display());
        }
    }
    match a.out {
        Some(p) => std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?,
        None => print!("{text}"),
    }
    Ok(())
}
