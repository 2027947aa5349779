//! Offline calibration of triplet records (`bas calibrate`, the demo): clean, control and break
//! of every record through one mode, with the reference's per-record diagnostics.

use crate::{Calibrator, GateError, Instruction, Mode, Request};
use bas_core::diagnostics::{RecordMetrics, Summary};
use bas_core::records::TripletRecord;
use bas_core::{ActionChunk, Layout};
use serde::Serialize;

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
                base: &chunk,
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
