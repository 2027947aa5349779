//! `bas calibrate`: a checkpoint over a records file, offline (the reference's calibrate step).

use anyhow::{Context, Result};
use bas_core::checkpoint::Checkpoint;
use bas_core::records::RecordSet;
use bas_gate::records::calibrate_records;
use bas_gate::{Calibrator, GateConfig, Mode};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct CalibrateArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long)]
    pub records: PathBuf,
    /// frozen | core | random
    #[arg(long, default_value = "core")]
    pub mode: String,
    /// lambda: scales the calibrator's change (finite, >= 0).
    #[arg(long, default_value_t = 1.0)]
    pub residual_scale: f32,
    /// Seed of the random-residual directions.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refuse unless the checkpoint's encoder is this one (bow | hash | minilm).
    #[arg(long)]
    pub encoder: Option<String>,
    #[arg(long)]
    pub minilm_dir: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: CalibrateArgs) -> Result<()> {
    let mode: Mode = args.mode.parse()?;
    anyhow::ensure!(
        matches!(mode, Mode::Frozen | Mode::Core | Mode::Random),
        "bas calibrate takes --mode frozen, core or random (pres and full need images and a carrier)"
    );
    let ckpt = Checkpoint::load(&args.checkpoint)?;
    let records = RecordSet::load(&args.records)?;
    ckpt.check_request(args.encoder.as_deref(), None)?;
    for (i, r) in records.records.iter().enumerate() {
        ckpt.check_request(None, r.action_space.as_deref())
            .with_context(|| format!("record {}", r.name(i)))?;
    }
    let cal = Calibrator::new(ckpt, args.minilm_dir.as_deref(), GateConfig::default())?
        .with_residual_scale(args.residual_scale)?
        .with_random_seed(args.seed);
    let out = calibrate_records(&cal, &records.records, mode)?;
    super::write_json(&args.out, &out)?;
    eprintln!(
        "{} records, mode {mode}: break farther than control on {:.1}% (clean reference), mean gap {:.4}; wrote {}",
        out.records.len(),
        100.0 * out.summary.break_gt_control_rate_clean_ref,
        out.summary.mean_clean_ref_gap,
        args.out.display()
    );
    Ok(())
}
