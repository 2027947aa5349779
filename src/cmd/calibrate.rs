//! `bas calibrate`: a checkpoint over a records file, offline (the reference's calibrate step).

use anyhow::Result;
use bas_gate::offline::CalibrateOptions;
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub options: CalibrateOptions,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: CalibrateArgs) -> Result<()> {
    let out = args.options.run()?;
    super::write_json(&args.out, &out)?;
    eprintln!(
        "{} records, mode {}: break farther than control on {:.1}% (clean reference), mean gap {:.4}; wrote {}",
        out.records.len(),
        out.mode,
        100.0 * out.summary.break_gt_control_rate_clean_ref,
        out.summary.mean_clean_ref_gap,
        args.out.display()
    );
    Ok(())
}
