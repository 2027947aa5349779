//! Offline action-space diagnostics of calibrated triplets (the reference's metric rows and
//! summaries): does break land farther from clean than control does?

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Distances for one record; C, U, B = calibrated clean, control, break; E = expert.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecordMetrics {
    pub record_id: String,
    pub case_id: String,
    /// mean((C - E)^2)
    pub clean_mse: f64,
    /// mean((U - E)^2)
    pub control_mse: f64,
    /// ||B - C||
    pub break_clean_l2: f64,
    /// ||U - C||
    pub control_clean_l2: f64,
    /// ||B - E||
    pub break_expert_l2: f64,
    /// ||U - E||
    pub control_expert_l2: f64,
}

impl RecordMetrics {
    pub fn new(
        record_id: String,
        case_id: String,
        c: &[f32],
        u: &[f32],
        b: &[f32],
        e: &[f32],
    ) -> Self {
        Self {
            record_id,
            case_id,
            clean_mse: mse(c, e),
            control_mse: mse(u, e),
            break_clean_l2: l2(b, c),
            control_clean_l2: l2(u, c),
            break_expert_l2: l2(b, e),
            control_expert_l2: l2(u, e),
        }
    }
}

fn mse(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2)).sum::<f64>()
        / a.len() as f64
}

pub(crate) fn l2(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2)).sum::<f64>().sqrt()
}

/// Means and rates over a set of records, overall and per case (reference key names).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub num_records: usize,
    pub mean_clean_mse: f64,
    pub mean_control_mse: f64,
    pub mean_break_clean_l2: f64,
    pub mean_control_clean_l2: f64,
    pub mean_break_expert_l2: f64,
    pub mean_control_expert_l2: f64,
    /// Fraction of records with ||B - C|| > ||U - C|| (strict).
    pub break_gt_control_rate_clean_ref: f64,
    /// Fraction of records with ||B - E|| > ||U - E|| (strict).
    pub break_gt_control_rate_expert_ref: f64,
    /// mean(||B - C|| - ||U - C||): the clean-reference gap.
    pub mean_clean_ref_gap: f64,
    pub mean_expert_ref_gap: f64,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub by_case: BTreeMap<String, Summary>,
}

impl Summary {
    pub fn of(rows: &[RecordMetrics]) -> Self {
        let mut s = Self::flat(rows);
        let mut cases: BTreeMap<&str, Vec<RecordMetrics>> = BTreeMap::new();
        for r in rows {
            cases.entry(&r.case_id).or_default().push(r.clone());
        }
        s.by_case = cases.into_iter().map(|(k, v)| (k.to_string(), Self::flat(&v))).collect();
        s
    }

    fn flat(rows: &[RecordMetrics]) -> Self {
        let n = rows.len().max(1) as f64;
        let mean = |f: &dyn Fn(&RecordMetrics) -> f64| rows.iter().map(f).sum::<f64>() / n;
        let rate =
            |f: &dyn Fn(&RecordMetrics) -> bool| rows.iter().filter(|r| f(r)).count() as f64 / n;
        Self {
            num_records: rows.len(),
            mean_clean_mse: mean(&|r| r.clean_mse),
            mean_control_mse: mean(&|r| r.control_mse),
            mean_break_clean_l2: mean(&|r| r.break_clean_l2),
            mean_control_clean_l2: mean(&|r| r.control_clean_l2),
            mean_break_expert_l2: mean(&|r| r.break_expert_l2),
            mean_control_expert_l2: mean(&|r| r.control_expert_l2),
            break_gt_control_rate_clean_ref: rate(&|r| r.break_clean_l2 > r.control_clean_l2),
            break_gt_control_rate_expert_ref: rate(&|r| r.break_expert_l2 > r.control_expert_l2),
            mean_clean_ref_gap: mean(&|r| r.break_clean_l2 - r.control_clean_l2),
            mean_expert_ref_gap: mean(&|r| r.break_expert_l2 - r.control_expert_l2),
            by_case: BTreeMap::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_and_gaps() {
        let a = RecordMetrics::new(
            "a".into(),
            "x".into(),
            &[0.0, 0.0],
            &[0.0, 1.0],
            &[3.0, 4.0],
            &[0.0, 0.0],
        );
        assert_eq!(
            (a.break_clean_l2, a.control_clean_l2, a.clean_mse, a.control_mse),
            (5.0, 1.0, 0.0, 0.5)
        );
        let b = RecordMetrics::new("b".into(), "y".into(), &[0.0], &[2.0], &[1.0], &[0.0]);
        let s = Summary::of(&[a, b]);
        assert_eq!(s.break_gt_control_rate_clean_ref, 0.5);
        assert_eq!(s.mean_clean_ref_gap, (4.0 + -1.0) / 2.0);
        assert_eq!(s.by_case["x"].break_gt_control_rate_clean_ref, 1.0);
        assert_eq!(s.by_case["y"].num_records, 1);
    }
}
