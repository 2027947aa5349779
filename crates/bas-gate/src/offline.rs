//! Offline calibration of triplet records (`bas calibrate`, the demo): clean, control and break
//! of every record through one mode, with the reference's per-record diagnostics.

use crate::{Calibrator, GateConfig, GateError, Instruction, Mode, Request};
use bas_core::checkpoint::Checkpoint;
use bas_core::diagnostics::{RecordMetrics, Summary};
use bas_core::records::{RecordSet, TripletRecord};
use bas_core::{ActionChunk, Layout};
use serde::Serialize;
use std::path::PathBuf;

/// A checkpoint over a records file, offline (`bas calibrate`, the reference's calibrate step).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct CalibrateOptions {
    #[cfg_attr(feature = "cli", arg(long))]
    pub checkpoint: PathBuf,
    #[cfg_attr(feature = "cli", arg(long))]
    pub records: PathBuf,
    /// frozen | core | random
    #[cfg_attr(feature = "cli", arg(long, default_value = "core"))]
    pub mode: Mode,
    /// lambda: scales the calibrator's change (finite, >= 0).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 1.0))]
    pub residual_scale: f32,
    /// Seed of the random-residual directions.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0))]
    pub seed: u64,
    /// Refuse unless the checkpoint's encoder is this one (bow | hash | minilm).
    #[cfg_attr(feature = "cli", arg(long))]
    pub encoder: Option<String>,
    #[cfg_attr(feature = "cli", arg(long))]
    pub minilm_dir: Option<PathBuf>,
}

impl CalibrateOptions {
    /// Loads the checkpoint and the records, refuses a mismatch (encoder, each record's action
    /// space, naming the record) and calibrates every record.
    pub fn run(&self) -> Result<CalibrateOutput, GateError> {
        if !matches!(self.mode, Mode::Frozen | Mode::Core | Mode::Random | Mode::RandomPerRow) {
            return Err(GateError::OfflineMode(self.mode));
        }
        let ckpt = Checkpoint::load(&self.checkpoint)?;
        let set = RecordSet::load(&self.records)?;
        ckpt.check_request(self.encoder.as_deref(), None)?;
        for (i, r) in set.records.iter().enumerate() {
            ckpt.check_request(None, r.action_space.as_deref())
                .map_err(|e| GateError::Record { record: r.name(i), source: Box::new(e.into()) })?;
        }
        let cal = Calibrator::new(ckpt, self.minilm_dir.as_deref(), GateConfig::default())?
            .with_residual_scale(self.residual_scale)?
            .with_random_seed(self.seed);
        calibrate_records(&cal, &set.records, self.mode)
    }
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

/// Calibrates clean, control and break of every record with one mode.
pub fn calibrate_records(
    cal: &Calibrator,
    records: &[TripletRecord],
    mode: Mode,
) -> Result<CalibrateOutput, GateError> {
    let core = cal
        .core()
        .ok_or(GateError::MissingInput { mode: mode.as_str(), what: "a trained checkpoint" })?;
    let c = &core.checkpoint.calibrator;
    let mut out = Vec::with_capacity(records.len());
    let mut metrics = Vec::with_capacity(records.len());
    for (i, r) in records.iter().enumerate() {
        let name = r.name(i);
        let one = |base: &[f64], text: &str| -> Result<Vec<f32>, GateError> {
            let flat: Vec<f32> = base.iter().map(|&v| v as f32).collect();
            let chunk = match c.layout() {
                Layout::PerStep if flat.len().is_multiple_of(c.action_dim()) => {
                    ActionChunk::new(flat.len() / c.action_dim(), c.action_dim(), flat)?
                }
                _ => ActionChunk::new(1, flat.len(), flat)?,
            };
            let req = Request {
                mode,
                step: 0,
                chunk_index: i as u64,
                episode_seed: 0,
                base: chunk.view(),
                instruction: Some(Instruction::Text(text)),
                probe_action: None,
                visual: None,
            };
            cal.calibrate(&req)
                .map(|r| r.action.into_vec())
                .map_err(|e| GateError::Record { record: name.clone(), source: Box::new(e) })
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

impl CalibrateOutput {
    /// Mean L2 distance of each calibrated break chunk to the changed task's expert chunk (what
    /// the redirect term pulls toward), over the records that carry `break_expert_action`;
    /// None when none does. `records` are the ones this output was calibrated from.
    pub fn break_to_new(&self, records: &[TripletRecord]) -> Option<f64> {
        let d: Vec<f64> = self
            .records
            .iter()
            .zip(records)
            .filter_map(|(c, r)| {
                let e = r.break_expert_action.as_ref()?;
                let sq = c.break_calibrated_action.iter().zip(e);
                Some(sq.map(|(&x, &y)| (f64::from(x) - y).powi(2)).sum::<f64>().sqrt())
            })
            .collect();
        (!d.is_empty()).then(|| d.iter().sum::<f64>() / d.len() as f64)
    }
}

/// The modes side by side on the same records (`bas demo`), as a markdown table: each row a
/// label and the output calibrated from `records`.
pub fn comparison_table(records: &[TripletRecord], rows: &[(&str, &CalibrateOutput)]) -> String {
    let mut t = String::from(
        "| mode | break farther than control | gap ‖B−C‖ − ‖U−C‖ | control drift ‖U−C‖ | clean MSE to expert | ‖B − E_new‖ |\n|---|---|---|---|---|---|\n",
    );
    for (label, out) in rows {
        let s = &out.summary;
        let to_new = out.break_to_new(records).map_or("-".into(), |d| format!("{d:.4}"));
        t += &format!(
            "| {label} | {:.1}% | {:.4} | {:.4} | {:.5} | {to_new} |\n",
            100.0 * s.break_gt_control_rate_clean_ref,
            s.mean_clean_ref_gap,
            s.mean_control_clean_l2,
            s.mean_clean_mse,
        );
    }
    t
}
