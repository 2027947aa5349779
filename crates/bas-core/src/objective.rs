//! The reference training objective (every term, four presets, two squared-error reductions) and
//! its analytic gradient w.r.t. the calibrated actions.
//!
//! With C, U, B = calibrated clean, control, break and E = expert:
//!   imitation   = SE(C, E) + SE(U, E)                                       (Eq. 2)
//!   consistency = SE(U, C)                                                  (Eq. 3)
//!   separation  = mean_r relu(m - ||B - C|| + ||U - C||)                    (Eq. 4)
//!   total = l_imit imitation + l_cons consistency + l_margin separation    (Eq. 5)
//!           + l_margin l_expert_margin expert_margin + l_anchor anchor
//!           + l_redirect redirect   (beyond the reference; 0 by default)

use crate::error::{CoreError, Result};
use crate::mlp::Real;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    /// Element mean over the batch.
    Mean,
    /// Squared L2 per record, averaged over records.
    SumLastMean,
}

impl FromStr for Reduction {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "mean" => Ok(Reduction::Mean),
            "sum_last_mean" => Ok(Reduction::SumLastMean),
            _ => Err(CoreError::Unknown {
                kind: "squared-error reduction",
                got: s.into(),
                expected: "mean, sum_last_mean".into(),
            }),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    Legacy,
    PaperThreeComponent,
    PaperWithoutConsistency,
    PaperWithoutSeparation,
}

pub const PRESETS: &str =
    "legacy, paper_three_component, paper_without_consistency, paper_without_separation";

impl Preset {
    pub fn as_str(self) -> &'static str {
        match self {
            Preset::Legacy => "legacy",
            Preset::PaperThreeComponent => "paper_three_component",
            Preset::PaperWithoutConsistency => "paper_without_consistency",
            Preset::PaperWithoutSeparation => "paper_without_separation",
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Preset {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "legacy" => Ok(Preset::Legacy),
            "paper_three_component" => Ok(Preset::PaperThreeComponent),
            "paper_without_consistency" => Ok(Preset::PaperWithoutConsistency),
            "paper_without_separation" => Ok(Preset::PaperWithoutSeparation),
            _ => Err(CoreError::Unknown {
                kind: "objective preset",
                got: s.into(),
                expected: PRESETS.into(),
            }),
        }
    }
}

/// Weights of every term. Field names follow the reference's `objective_config`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectiveConfig {
    pub objective_preset: Preset,
    pub squared_error_reduction: Reduction,
    pub lambda_imitation: f64,
    pub lambda_consistency: f64,
    pub lambda_margin: f64,
    pub lambda_expert_margin: f64,
    pub lambda_anchor: f64,
    /// Beyond the reference: imitation of the break condition toward `break_expert_action`.
    #[serde(default)]
    pub lambda_redirect: f64,
    pub margin: f64,
}

impl ObjectiveConfig {
    pub fn preset(p: Preset) -> Self {
        let paper = |l_cons: f64, l_margin: f64| ObjectiveConfig {
            objective_preset: p,
            squared_error_reduction: Reduction::SumLastMean,
            lambda_imitation: 1.0,
            lambda_consistency: l_cons,
            lambda_margin: l_margin,
            lambda_expert_margin: 0.0,
            lambda_anchor: 0.0,
            lambda_redirect: 0.0,
            margin: 0.15,
        };
        match p {
            Preset::Legacy => ObjectiveConfig {
                squared_error_reduction: Reduction::Mean,
                lambda_expert_margin: 1.0,
                lambda_anchor: 0.2,
                ..paper(0.5, 1.0)
            },
            Preset::PaperThreeComponent => paper(0.5, 1.0),
            Preset::PaperWithoutConsistency => paper(0.0, 1.0),
            Preset::PaperWithoutSeparation => paper(0.5, 0.0),
        }
    }

    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("lambda_imitation", self.lambda_imitation),
            ("lambda_consistency", self.lambda_consistency),
            ("lambda_margin", self.lambda_margin),
            ("lambda_expert_margin", self.lambda_expert_margin),
            ("lambda_anchor", self.lambda_anchor),
            ("lambda_redirect", self.lambda_redirect),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(CoreError::Config(format!(
                    "{name} = {v}: expected a finite number >= 0"
                )));
            }
        }
        if !(self.margin.is_finite() && self.margin > 0.0) {
            return Err(CoreError::Config(format!(
                "margin = {}: expected a finite number > 0",
                self.margin
            )));
        }
        Ok(())
    }
}

/// Every term of one evaluation (unweighted), and the weighted total.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Terms {
    pub total: f64,
    /// SE(C, E)
    pub clean_mse: f64,
    /// SE(U, E)
    pub control_mse: f64,
    pub consistency: f64,
    pub margin_clean: f64,
    pub margin_expert: f64,
    pub anchor: f64,
    pub redirect: f64,
}

impl Terms {
    pub const NAMES: [&'static str; 8] = [
        "total",
        "clean_mse",
        "control_mse",
        "consistency",
        "margin_clean",
        "margin_expert",
        "anchor",
        "redirect",
    ];

    pub fn values(&self) -> [f64; 8] {
        [
            self.total,
            self.clean_mse,
            self.control_mse,
            self.consistency,
            self.margin_clean,
            self.margin_expert,
            self.anchor,
            self.redirect,
        ]
    }

    pub(crate) fn add_scaled(&mut self, o: &Terms, w: f64) {
        self.total += w * o.total;
        self.clean_mse += w * o.clean_mse;
        self.control_mse += w * o.control_mse;
        self.consistency += w * o.consistency;
        self.margin_clean += w * o.margin_clean;
        self.margin_expert += w * o.margin_expert;
        self.anchor += w * o.anchor;
        self.redirect += w * o.redirect;
    }
}

/// One batch of N records of L values each, all [N x L] row-major.
pub struct Batch<'a, T> {
    pub n: usize,
    pub len: usize,
    pub clean: &'a [T],
    pub control: &'a [T],
    pub brk: &'a [T],
    pub clean_base: &'a [T],
    pub control_base: &'a [T],
    pub break_base: &'a [T],
    pub expert: &'a [T],
    /// The changed task's expert action per record, where a record has one.
    pub break_expert: &'a [Option<&'a [T]>],
}

/// Gradients of the total w.r.t. C, U, B.
pub struct Grads<T> {
    pub clean: Vec<T>,
    pub control: Vec<T>,
    pub brk: Vec<T>,
}

fn norm<T: Real>(a: &[T], b: &[T]) -> T {
    num_traits::Float::sqrt(
        a.iter().zip(b).map(|(&x, &y)| (x - y) * (x - y)).fold(T::zero(), |s, v| s + v),
    )
}

/// Evaluates every term and, if `want_grad`, the gradient.
pub fn evaluate<T: Real>(
    cfg: &ObjectiveConfig,
    b: &Batch<'_, T>,
    want_grad: bool,
) -> (Terms, Option<Grads<T>>) {
    let (n, l) = (b.n, b.len);
    let of = T::of;
    let f = |v: T| num_traits::ToPrimitive::to_f64(&v).unwrap_or(f64::NAN);
    let se_den = match cfg.squared_error_reduction {
        Reduction::Mean => (n * l) as f64,
        Reduction::SumLastMean => n as f64,
    };
    let mse_den = (n * l) as f64;
    let mut g = want_grad.then(|| Grads {
        clean: vec![T::zero(); n * l],
        control: vec![T::zero(); n * l],
        brk: vec![T::zero(); n * l],
    });
    let mut t = Terms::default();

    // Split the optional gradient borrows so each term can add into them.
    let (mut gc, mut gu, mut gb): (Option<&mut [T]>, Option<&mut [T]>, Option<&mut [T]>) =
        match g.as_mut() {
            Some(g) => (Some(&mut g.clean), Some(&mut g.control), Some(&mut g.brk)),
            None => (None, None, None),
        };
    let sq = sq_sum::<T>;
    t.clean_mse = sq(b.clean, b.expert, cfg.lambda_imitation, se_den, gc.as_deref_mut(), None);
    t.control_mse = sq(b.control, b.expert, cfg.lambda_imitation, se_den, gu.as_deref_mut(), None);
    t.consistency = sq(
        b.control,
        b.clean,
        cfg.lambda_consistency,
        se_den,
        gu.as_deref_mut(),
        gc.as_deref_mut(),
    );
    t.anchor = sq(b.clean, b.clean_base, cfg.lambda_anchor, mse_den, gc.as_deref_mut(), None)
        + sq(b.control, b.control_base, cfg.lambda_anchor, mse_den, gu.as_deref_mut(), None)
        + 0.25
            * sq(b.brk, b.break_base, 0.25 * cfg.lambda_anchor, mse_den, gb.as_deref_mut(), None);

    // Redirect: SE(B, E_break) over the records that carry a break expert action.
    let with_redirect: Vec<usize> = (0..n).filter(|&r| b.break_expert[r].is_some()).collect();
    if !with_redirect.is_empty() {
        let den = match cfg.squared_error_reduction {
            Reduction::Mean => (with_redirect.len() * l) as f64,
            Reduction::SumLastMean => with_redirect.len() as f64,
        };
        for &r in &with_redirect {
            let rows = r * l..(r + 1) * l;
            let target = b.break_expert[r].unwrap_or(&[]);
            let gbr = gb.as_deref_mut().map(|v| &mut v[rows.clone()]);
            t.redirect += sq(&b.brk[rows], target, cfg.lambda_redirect, den, gbr, None);
        }
    }

    // Hinge terms: relu(m - ||B - R|| + ||U - R||), R = C (separation) or E (expert margin).
    let m = of(cfg.margin);
    let w_sep = cfg.lambda_margin;
    let w_exp = cfg.lambda_margin * cfg.lambda_expert_margin;
    for r in 0..n {
        let s = r * l..(r + 1) * l;
        let (c, u, bb, e) =
            (&b.clean[s.clone()], &b.control[s.clone()], &b.brk[s.clone()], &b.expert[s.clone()]);
        for (reference, w, is_clean) in [(c, w_sep, true), (e, w_exp, false)] {
            let nb = norm(bb, reference);
            let nu = norm(u, reference);
            let hinge = m - nb + nu;
            if hinge <= T::zero() {
                continue;
            }
            if is_clean {
                t.margin_clean += f(hinge) / n as f64;
            } else {
                t.margin_expert += f(hinge) / n as f64;
            }
            if w == 0.0 {
                continue;
            }
            let k = of(w / n as f64);
            // d||x - y||/dx = (x - y)/||x - y||, taken as 0 at x = y.
            let (gc, gu, gb) = (gc.as_deref_mut(), gu.as_deref_mut(), gb.as_deref_mut());
            if let (Some(gc), Some(gu), Some(gb)) = (gc, gu, gb) {
                for j in 0..l {
                    let db = if nb > T::zero() { (bb[j] - reference[j]) / nb } else { T::zero() };
                    let du = if nu > T::zero() { (u[j] - reference[j]) / nu } else { T::zero() };
                    gb[s.start + j] -= k * db;
                    gu[s.start + j] += k * du;
                    if is_clean {
                        gc[s.start + j] += k * (db - du);
                    }
                }
            }
        }
    }

    t.total = cfg.lambda_imitation * (t.clean_mse + t.control_mse)
        + cfg.lambda_consistency * t.consistency
        + cfg.lambda_margin * t.margin_clean
        + w_exp * t.margin_expert
        + cfg.lambda_anchor * t.anchor
        + cfg.lambda_redirect * t.redirect;
    (t, g)
}

/// sum((x - y)^2) / den, adding its gradient (weight `w`) into `gx` (+) and `gy` (-).
fn sq_sum<T: Real>(
    x: &[T],
    y: &[T],
    w: f64,
    den: f64,
    gx: Option<&mut [T]>,
    gy: Option<&mut [T]>,
) -> f64 {
    let mut s = T::zero();
    for (&a, &c) in x.iter().zip(y) {
        s += (a - c) * (a - c);
    }
    if w != 0.0 {
        let k = T::of(2.0 * w / den);
        if let Some(gx) = gx {
            gx.iter_mut().zip(x.iter().zip(y)).for_each(|(gv, (&a, &c))| *gv += k * (a - c));
        }
        if let Some(gy) = gy {
            gy.iter_mut().zip(x.iter().zip(y)).for_each(|(gv, (&a, &c))| *gv -= k * (a - c));
        }
    }
    num_traits::ToPrimitive::to_f64(&s).unwrap_or(f64::NAN) / den
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch<'a>(
        c: &'a [f64],
        u: &'a [f64],
        b: &'a [f64],
        e: &'a [f64],
        none: &'a [Option<&'a [f64]>],
    ) -> Batch<'a, f64> {
        Batch {
            n: 1,
            len: c.len(),
            clean: c,
            control: u,
            brk: b,
            clean_base: c,
            control_base: u,
            break_base: b,
            expert: e,
            break_expert: none,
        }
    }

    #[test]
    fn reference_worked_value() {
        // Identity calibrator, C = [1,2], U = [2,3], B = [1,2], E = [0,0], paper_three_component:
        // total = 18 + 0.5 * 2 + (0.15 + sqrt 2).
        let cfg = ObjectiveConfig::preset(Preset::PaperThreeComponent);
        let (t, _) = evaluate(
            &cfg,
            &batch(&[1.0, 2.0], &[2.0, 3.0], &[1.0, 2.0], &[0.0, 0.0], &[None]),
            false,
        );
        let expected = 18.0 + 0.5 * 2.0 + (0.15 + 2f64.sqrt());
        assert!((t.total - expected).abs() < 1e-12, "{} vs {expected}", t.total);
        assert_eq!((t.clean_mse, t.control_mse, t.consistency), (5.0, 13.0, 2.0));
    }

    #[test]
    fn mean_reduction_divides_by_elements() {
        let cfg = ObjectiveConfig {
            lambda_expert_margin: 0.0,
            lambda_anchor: 0.0,
            ..ObjectiveConfig::preset(Preset::Legacy)
        };
        let (t, _) = evaluate(
            &cfg,
            &batch(&[1.0, 2.0], &[2.0, 3.0], &[1.0, 2.0], &[0.0, 0.0], &[None]),
            false,
        );
        assert!((t.total - (9.0 + 0.5 * 1.0 + 0.15 + 2f64.sqrt())).abs() < 1e-12);
    }

    #[test]
    fn presets_have_reference_weights() {
        let p = |s: &str| ObjectiveConfig::preset(s.parse().unwrap());
        let l = p("legacy");
        assert_eq!(
            (l.lambda_expert_margin, l.lambda_anchor, l.squared_error_reduction),
            (1.0, 0.2, Reduction::Mean)
        );
        assert_eq!(p("paper_without_consistency").lambda_consistency, 0.0);
        assert_eq!(p("paper_without_separation").lambda_margin, 0.0);
        assert_eq!(p("paper_three_component").squared_error_reduction, Reduction::SumLastMean);
        let e = "paper".parse::<Preset>().unwrap_err().to_string();
        assert!(e.contains("unknown objective preset `paper`") && e.contains("legacy"), "{e}");
        assert!(ObjectiveConfig { margin: -1.0, ..p("legacy") }.validate().is_err());
    }
}
