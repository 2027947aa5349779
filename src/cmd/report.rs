//! `bas report`: Markdown tables shaped like the paper's from a campaign's JSON, and with
//! `--plots` its PNG figures (`plots`).

use anyhow::{Context, Result};
use bas_eval::campaign::{Plan, Row, Summary, summarize};
use bas_eval::report::markdown;
use clap::Args;
use std::io::BufRead;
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
    let plan_path = a.campaign.join("plan.json");
    let plan: Plan = serde_json::from_str(
        &std::fs::read_to_string(&plan_path)
            .with_context(|| format!("reading {}", plan_path.display()))?,
    )
    .with_context(|| format!("{}: not a campaign plan", plan_path.display()))?;
    let rows_path = a.campaign.join("episodes.jsonl");
    let f = std::fs::File::open(&rows_path)
        .with_context(|| format!("reading {}", rows_path.display()))?;
    let mut rows = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line?;
        match serde_json::from_str::<Row>(&line) {
            Ok(r) => rows.push(r),
            Err(e) => tracing::warn!("{} line {}: {e} (skipped)", rows_path.display(), i + 1),
        }
    }
    let meta = std::fs::read_to_string(a.campaign.join("campaign.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Summary>(&t).ok())
        .map(|s| s.meta)
        .unwrap_or_default();
    let summary = summarize(&plan, &rows, meta);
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
