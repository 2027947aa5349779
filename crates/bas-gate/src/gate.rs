//! The evidence gate tau = tau_phase * g_vis * g_sem * g_act (Eq. 6-7) and weak fusion
//! a_pres = (1 - alpha tau) a0 + alpha tau a_sty, a_full = (1 - alpha tau) a_br + alpha tau a_sty
//! (Eq. 8-9). The gate opens only on evidence of "nuisance, same meaning, early enough":
//! the probe view moved the mid-level visual features (g_vis), the late semantic features
//! stayed (g_sem), the probe action differs (g_act), and the episode is early (tau_phase).

use crate::error::{GateError, Result, check_finite};
use serde::{Deserialize, Serialize};

/// What the phase factor counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseUnit {
    /// Environment steps, as the reference: with H-step chunks the gate can only open for the
    /// first one or two chunks.
    Steps,
    /// Control chunks: the horizon counts replanning points.
    Chunks,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GateConfig {
    pub horizon: f32,
    pub start: u64,
    pub phase_unit: PhaseUnit,
    pub kappa_vis: f32,
    pub kappa_sem: f32,
    pub kappa_act: f32,
    /// Fusion weight alpha.
    pub alpha: f32,
    /// L2-normalise each feature vector before taking gaps.
    pub normalize_features: bool,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            horizon: 8.0,
            start: 0,
            phase_unit: PhaseUnit::Steps,
            kappa_vis: 0.35,
            kappa_sem: 0.20,
            kappa_act: 0.10,
            alpha: 0.25,
            normalize_features: false,
        }
    }
}

impl GateConfig {
    pub fn validate(&self) -> Result<()> {
        if !(self.alpha.is_finite() && (0.0..=1.0).contains(&self.alpha)) {
            return Err(GateError::Config(format!(
                "alpha {}: expected a number in [0, 1]",
                self.alpha
            )));
        }
        for (name, k) in [
            ("horizon", self.horizon),
            ("kappa_vis", self.kappa_vis),
            ("kappa_sem", self.kappa_sem),
            ("kappa_act", self.kappa_act),
        ] {
            if !(k.is_finite() && k > 0.0) {
                return Err(GateError::Config(format!("{name} {k}: expected a finite number > 0")));
            }
        }
        Ok(())
    }
}

/// The four factors, each in [0, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GateFactors {
    pub phase: f32,
    pub visual: f32,
    pub semantic: f32,
    pub action: f32,
}

impl GateFactors {
    /// tau = clamp01(phase * visual * semantic * action)   (Eq. 6)
    pub fn gate(&self) -> f32 {
        clamp01(self.phase * self.visual * self.semantic * self.action)
    }
}

/// Distances between the original and probe views and actions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Gaps {
    pub visual: f32,
    pub semantic: f32,
    pub action: f32,
}

fn clamp01(x: f32) -> f32 {
    if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) }
}

/// The factors of Eq. 7 (reference defaults): tau_phase = clamp01(1 - max(0, t - start)/H),
/// g_vis = clamp01(vis/kappa_vis), g_sem = exp(-(sem/kappa_sem)^2), g_act = clamp01(act/kappa_act).
/// `t` is the step or the chunk index, as `phase_unit` says.
pub fn factors(cfg: &GateConfig, step: u64, chunk_index: u64, gaps: &Gaps) -> GateFactors {
    let t = match cfg.phase_unit {
        PhaseUnit::Steps => step,
        PhaseUnit::Chunks => chunk_index,
    };
    let elapsed = t.saturating_sub(cfg.start) as f32;
    GateFactors {
        phase: clamp01(1.0 - elapsed / cfg.horizon),
        visual: clamp01(gaps.visual / cfg.kappa_vis),
        semantic: (-(gaps.semantic / cfg.kappa_sem).powi(2)).exp(),
        action: clamp01(gaps.action / cfg.kappa_act),
    }
}

/// L2 distance of two feature vectors, optionally after L2-normalising each.
pub fn feature_gap(what: &str, a: &[f32], b: &[f32], normalize: bool) -> Result<f32> {
    if a.len() != b.len() || a.is_empty() {
        return Err(GateError::Shape {
            what: what.into(),
            expected: format!("two non-empty vectors of one length ({})", a.len()),
            got: b.len().to_string(),
        });
    }
    check_finite(what, a)?;
    check_finite(what, b)?;
    let (ia, ib) = if normalize {
        let (na, nb) = (sum_sq(a, 1.0, &[], 0.0).sqrt(), sum_sq(b, 1.0, &[], 0.0).sqrt());
        if na == 0.0 || nb == 0.0 {
            return Err(GateError::Config(format!(
                "{what}: a zero feature vector cannot be L2-normalised"
            )));
        }
        ((1.0 / na) as f32, (1.0 / nb) as f32)
    } else {
        (1.0, 1.0)
    };
    Ok(sum_sq(a, ia, b, ib).sqrt() as f32)
}

/// sum((ia a - ib b)^2) (b may be empty: sum((ia a)^2)), in four independent f64 lanes so the
/// loop vectorises: visual features are thousands of dims.
fn sum_sq(a: &[f32], ia: f32, b: &[f32], ib: f32) -> f64 {
    let mut lanes = [0f64; 4];
    let term = |k: usize| {
        let d = ia * a[k] - if b.is_empty() { 0.0 } else { ib * b[k] };
        f64::from(d * d)
    };
    let n4 = a.len() / 4 * 4;
    for k in (0..n4).step_by(4) {
        for (l, lane) in lanes.iter_mut().enumerate() {
            *lane += term(k + l);
        }
    }
    (n4..a.len()).map(term).sum::<f64>() + lanes.iter().sum::<f64>()
}

/// Action gap: mean over steps of the per-step L2 distance (base vs probe action, always).
pub fn action_gap(base: &[f32], probe: &[f32], dim: usize) -> f32 {
    let rows = base.len() / dim.max(1);
    let total: f64 = base
        .chunks_exact(dim)
        .zip(probe.chunks_exact(dim))
        .map(|(a, b)| a.iter().zip(b).map(|(&x, &y)| f64::from(x - y).powi(2)).sum::<f64>().sqrt())
        .sum();
    (total / rows.max(1) as f64) as f32
}

/// Weak fusion in place: anchor <- (1 - alpha tau) anchor + alpha tau probe   (Eq. 8 with anchor
/// a0, Eq. 9 with a_br)
pub fn fuse_into(anchor: &mut [f32], probe: &[f32], alpha: f32, tau: f32) {
    let w = alpha * tau;
    anchor.iter_mut().zip(probe).for_each(|(a, &p)| *a = (1.0 - w) * *a + w * p);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_default_factors() {
        let cfg = GateConfig::default();
        let f = factors(&cfg, 2, 0, &Gaps { visual: 0.175, semantic: 0.2, action: 0.2 });
        assert!((f.phase - 0.75).abs() < 1e-6);
        assert!((f.visual - 0.5).abs() < 1e-6);
        assert!((f.semantic - (-1f32).exp()).abs() < 1e-6);
        assert_eq!(f.action, 1.0);
        assert!((f.gate() - 0.75 * 0.5 * (-1f32).exp()).abs() < 1e-6);
    }

    #[test]
    fn fusion_worked_value() {
        // anchor 2, probe 4, tau 1, alpha 0.25 -> 2.5
        let mut anchor = [2.0, 0.0];
        fuse_into(&mut anchor, &[4.0, 1.0], 0.25, 1.0);
        assert_eq!(anchor, [2.5, 0.25]);
    }

    #[test]
    fn step_counting_closes_after_the_first_chunk_chunk_counting_does_not() {
        // 8-step chunks (OpenVLA-OFT): chunk k starts at env step 8k.
        let gaps = Gaps { visual: 1.0, semantic: 0.0, action: 1.0 };
        let steps = GateConfig::default();
        let chunks = GateConfig { phase_unit: PhaseUnit::Chunks, ..GateConfig::default() };
        let open = |cfg: &GateConfig| {
            (0..10u64).filter(|&k| factors(cfg, 8 * k, k, &gaps).gate() > 0.0).count()
        };
        assert_eq!(open(&steps), 1, "the reference's step counting opens only for chunk 0");
        assert_eq!(open(&chunks), 8, "chunk counting keeps the gate available for 8 chunks");
    }

    #[test]
    fn gaps_and_config_errors() {
        assert!((feature_gap("mid", &[3.0, 4.0], &[0.0, 0.0], false).unwrap() - 5.0).abs() < 1e-6);
        assert!(
            (feature_gap("mid", &[2.0, 0.0], &[0.0, 5.0], true).unwrap() - 2f32.sqrt()).abs()
                < 1e-6
        );
        assert!(
            feature_gap("mid", &[1.0], &[1.0, 2.0], false).unwrap_err().to_string().contains("mid")
        );
        assert!(feature_gap("late", &[0.0], &[1.0], true).is_err());
        assert!((action_gap(&[0.0, 0.0, 3.0, 4.0], &[0.0; 4], 2) - 2.5).abs() < 1e-6);
        assert!(GateConfig { alpha: 1.5, ..Default::default() }.validate().is_err());
        assert!(GateConfig { kappa_sem: 0.0, ..Default::default() }.validate().is_err());
    }
}
