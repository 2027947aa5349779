use anyhow::{Context, Result};
use bas_core::checkpoint::Checkpoint;
use bas_core::diagnostics::{RecordMetrics, Summary};
use bas_core::records::{RecordSet, TripletRecord};
use bas_core::{ActionChunk, Layout};
use bas_gate::{Calibrator, GateConfig, Instruction, Mode, Request};
use clap::Args;
use serde::Serialize;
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

#[derive(Serialize)]
pub struct CalibratedRecord {
    pub record_id: String,
    pub clean_calibrated_action: Vec<f32>,
    pub control_calibrated_action: Vec<f32>,
    pub break_calibrated_action: Vec<f32>,
}

#[derive(Serialize)]
pub struct CalibrateOutput {
    pub mode: Mode,
    pub records: Vec<CalibratedRecord>,
    pub summary: Summary,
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

/// Calibrates clean, control and break of every record with one mode.
pub fn calibrate_records(
    cal: &Calibrator,
    records: &[TripletRecord],
    mode: Mode,
) -> Result<CalibrateOutput> {
    let core = cal.core().context("a checkpoint is needed")?;
    let c = &core.checkpoint.calibrator;
    let mut out = Vec::with_capacity(records.len());
    let mut metrics = Vec::with_capacity(records.len());
    for (i, r) in records.iter().enumerate() {
        let name = r.name(i);
        let one = |base: &[f64], text: &str| -> Result<Vec<f32>> {
            let flat: Vec<f32> = base.iter().map(|&v| v as f32).collect();
            let chunk = match c.layout() {
                Layout::PerStep if flat.len() % c.action_dim() == 0 => {
                    ActionChunk::new(flat.len() / c.action_dim(), c.action_dim(), flat)?
                }
                _ => ActionChunk::new(1, flat.len(), flat)?,
            };
            let req = Request {
                mode,
                step: 0,
                chunk_index: i as u64,
                base: &chunk,
                instruction: Some(Instruction::Text(text)),
                probe_action: None,
                visual: None,
            };
            Ok(cal.calibrate(&req).with_context(|| format!("record {name}"))?.action.into_vec())
        };
        let rec = CalibratedRecord {
            record_id: name.clone(),
            clean_calibrated_action: one(&r.clean_base_action, &r.clean_instruction)?,
            control_calibrated_action: one(&r.control_base_action, &r.control_instruction)?,
            break_calibrated_action: one(&r.break_base_action, &r.break_instruction)?,
        };
        let expert: Vec<f32> = r.expert_action.iter().map(|&v| v as f32).collect();
        metrics.push(RecordMetrics::new(
            name,
            r.case_id.clone(),
            &rec.clean_calibrated_action,
            &rec.control_calibrated_action,
            &rec.break_calibrated_action,
            &expert,
        ));
        out.push(rec);
    }
    Ok(CalibrateOutput { mode, records: out, summary: Summary::of(&metrics) })
}
