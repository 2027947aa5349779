//! The summary and its statistics: Wilson intervals, the Other split (stall / timeout), the
//! gate's evidence, the action diagnostics and McNemar's exact test between arms on the same scenes.

use super::*;
use crate::rollout::{EpisodeResult, PREFIX_STEPS};
use bas_sim::episode::Outcome;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// A binary rate with its Wilson 95% score interval.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Rate {
    pub count: usize,
    pub n: usize,
    pub rate: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Rate {
    pub fn new(count: usize, n: usize) -> Rate {
        let (lo, hi) = wilson(count, n);
        Rate { count, n, rate: if n == 0 { 0.0 } else { count as f64 / n as f64 }, lo, hi }
    }
}

/// Wilson score interval at 95% (z = 1.959964).
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ConditionSummary {
    /// The clean task's success (for a break condition: Break(clean), lower is better).
    pub clean_success: Rate,
    /// Break conditions: the changed-task decomposition.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub new: Option<Rate>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub old: Option<Rate>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub other: Option<Rate>,
    pub mean_steps: f64,
    pub median_steps: f64,
    /// Episodes that ran out of steps.
    pub timeout: Rate,
    /// Of those, the ones whose arm ended still (`ended_still`): a stall. None when the rows
    /// carry no TCP track (campaigns recorded before it was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stall: Option<Rate>,
    /// Mean gate value tau over chunks (pres/full) and the share of chunks where it opened
    /// (tau > `OPEN_TAU`).
    pub mean_tau: f64,
    pub gate_open: Rate,
    /// tau's distribution over the cell's chunks: p10, p50, p90 and max (none without chunks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tau_quantiles: Option<[f64; 4]>,
    /// pres/full: chunks where the gate opened although the probe action was not strictly closer
    /// to the reference (the instruction's expert), over all chunks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub false_activation: Option<Rate>,
    /// pres/full: chunks where the probe action was closer but the gate stayed shut, over the
    /// chunks where it was closer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub false_negative: Option<Rate>,
    /// pres/full: whether the gate's evidence tells the chunks where the probe action helps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evidence: Option<GateEvidence>,
    pub mean_residual_norm: f64,
}

/// The gaps of Eq. 7 (visual, semantic, action) on the chunks where the probe action's first row
/// was closer to the reference than a0's ("closer") and on the others: medians of each, and the
/// AUC P(a closer chunk's gap > another chunk's gap), ties counted half. 0.5: the gap says nothing
/// about whether the probe helps; the gate wants visual and action above 0.5, semantic below.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct GateEvidence {
    pub closer_chunks: usize,
    pub other_chunks: usize,
    pub closer_p50: [f64; 3],
    pub other_p50: [f64; 3],
    pub auc: [f64; 3],
}

/// Mann-Whitney AUC of `pos` over `neg` (ties count half); None when either is empty.
pub(crate) fn auc(pos: &[f64], neg: &[f64]) -> Option<f64> {
    if pos.is_empty() || neg.is_empty() {
        return None;
    }
    let mut all: Vec<(f64, bool)> =
        pos.iter().map(|&v| (v, true)).chain(neg.iter().map(|&v| (v, false))).collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Sum of the positives' ranks (1-based), tied values sharing their mean rank.
    let (mut rank_sum, mut i) = (0.0, 0);
    while i < all.len() {
        let j = i + all[i..].iter().take_while(|x| x.0 == all[i].0).count();
        let mean_rank = (i + 1 + j) as f64 / 2.0;
        rank_sum += mean_rank * all[i..j].iter().filter(|x| x.1).count() as f64;
        i = j;
    }
    let (np, nn) = (pos.len() as f64, neg.len() as f64);
    Some((rank_sum - np * (np + 1.0) / 2.0) / (np * nn))
}

fn gate_evidence(rows: &[&Row]) -> Option<GateEvidence> {
    let (mut closer, mut other): (Vec<[f32; 3]>, Vec<[f32; 3]>) = (Vec::new(), Vec::new());
    for r in rows {
        let r = &r.result;
        if r.gaps.len() != r.probe_closer.len() {
            return None;
        }
        for (g, &c) in r.gaps.iter().zip(&r.probe_closer) {
            if c { closer.push(*g) } else { other.push(*g) }
        }
    }
    let column = |v: &[[f32; 3]], k: usize| -> Vec<f64> {
        let mut c: Vec<f64> = v.iter().map(|g| f64::from(g[k])).collect();
        c.sort_by(f64::total_cmp);
        c
    };
    let mut e = GateEvidence {
        closer_chunks: closer.len(),
        other_chunks: other.len(),
        closer_p50: [0.0; 3],
        other_p50: [0.0; 3],
        auc: [0.0; 3],
    };
    for k in 0..3 {
        let (c, o) = (column(&closer, k), column(&other, k));
        e.closer_p50[k] = percentile(&c, 0.5);
        e.other_p50[k] = percentile(&o, 0.5);
        e.auc[k] = auc(&c, &o)?;
    }
    Some(e)
}

/// Action-space diagnostics of an arm on a task: the first calibrated chunk and the executed
/// prefix under break vs control, each against clean, at the same scene seed.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ActionDiagnostics {
    pub pairs: usize,
    /// ||B - C|| > ||U - C|| on the first chunk.
    pub break_farther: Rate,
    /// mean (||B - C|| - ||U - C||), first chunk.
    pub clean_reference_gap: f64,
    pub first_chunk_break: f64,
    pub first_chunk_control: f64,
    /// mean ||B - C|| and ||U - C|| over the first executed steps.
    pub prefix_break: f64,
    pub prefix_control: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ArmSummary {
    pub conditions: BTreeMap<String, ConditionSummary>,
    /// control success - Break(clean) of the first plain break condition by name, in points,
    /// when both were run (the report gives each break condition its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_break_gap: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actions: Option<ActionDiagnostics>,
    /// Calibration round trip per chunk, microseconds (none for frozen).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_us: Option<Latency>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Latency {
    pub chunks: usize,
    pub p50: f64,
    pub p95: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    pub plan: Plan,
    pub episodes_done: usize,
    pub episodes_planned: usize,
    /// task -> arm -> summary; "all" pools the tasks.
    pub tasks: BTreeMap<String, BTreeMap<String, ArmSummary>>,
    /// Every pair of arms on the same scenes, pooled over the tasks: McNemar's exact test per
    /// condition and outcome.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub paired: Vec<Paired>,
    /// Free-form facts of the run (carrier, checkpoint, backend, machine, wall time).
    #[serde(default)]
    pub meta: serde_json::Value,
}

/// Two arms on the same scenes: the episodes of arm `a` and arm `b` under one condition paired by
/// (task, seed, episode), each pair scored on one outcome (`success`; under a break `new`, `old`
/// and `stall`), with McNemar's exact two-sided p-value on the discordant pairs.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Paired {
    pub condition: String,
    pub outcome: String,
    pub a: String,
    pub b: String,
    pub pairs: usize,
    pub both: usize,
    pub a_only: usize,
    pub b_only: usize,
    pub p: f64,
}

/// McNemar's exact test: the two-sided binomial p-value of `b` against `c` discordant pairs,
/// min(1, 2 P(X <= min(b, c))) with X ~ Binomial(b + c, 1/2); 1 without discordant pairs.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    // ln C(n, k) term by term, so that large n neither overflows nor underflows the sum.
    let (mut ln_choose, mut tail) = (0.0f64, 0.0f64);
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    for k in 0..=b.min(c) {
        if k > 0 {
            ln_choose += ((n - k + 1) as f64).ln() - (k as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// The outcomes a condition's pairs are scored on: `success` (the condition's own task), and
/// under a break the changed-task outcomes and the stall.
fn scored(condition: &str) -> &'static [&'static str] {
    if is_break(condition) { &["new", "old", "stall"] } else { &["success"] }
}

fn score(r: &EpisodeResult, outcome: &str) -> Option<bool> {
    Some(match outcome {
        "success" => r.outcome == Outcome::Success,
        "new" => r.outcome == Outcome::New,
        "old" => r.outcome == Outcome::Old,
        _ => r.timed_out && ended_still(r)?,
    })
}

fn paired_tests(plan: &Plan, rows: &[Row]) -> Vec<Paired> {
    let mut by: HashMap<(&str, &str, &str, u64, usize), &EpisodeResult> = HashMap::new();
    for r in rows {
        let k = &r.key;
        by.insert((&k.arm, &k.condition, &k.task, k.seed, k.episode), &r.result);
    }
    let arms = &plan.arms;
    let mut out = Vec::new();
    for condition in &plan.conditions {
        for outcome in scored(condition) {
            for (i, a) in arms.iter().enumerate() {
                for b in &arms[i + 1..] {
                    let (mut t, mut both, mut a_only, mut b_only, mut complete) =
                        (0, 0, 0, 0, true);
                    for ((arm, c, task, seed, ep), ra) in &by {
                        if *arm != a.name || c != condition {
                            continue;
                        }
                        let Some(rb) = by.get(&(b.name.as_str(), c, task, *seed, *ep)) else {
                            continue;
                        };
                        let (Some(x), Some(y)) = (score(ra, outcome), score(rb, outcome)) else {
                            complete = false;
                            break;
                        };
                        t += 1;
                        match (x, y) {
                            (true, true) => both += 1,
                            (true, false) => a_only += 1,
                            (false, true) => b_only += 1,
                            _ => {}
                        }
                    }
                    if complete && t > 0 {
                        out.push(Paired {
                            condition: condition.clone(),
                            outcome: outcome.to_string(),
                            a: a.name.clone(),
                            b: b.name.clone(),
                            pairs: t,
                            both,
                            a_only,
                            b_only,
                            p: mcnemar_exact(a_only, b_only),
                        });
                    }
                }
            }
        }
    }
    out
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { 0.0 } else { s / n as f64 }
}

fn l2(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>().sqrt()
}

/// A timed-out episode stalled when its TCP stayed within `STALL_RADIUS_M` of where it ended over
/// its last `STALL_STEPS` steps (2 s at 20 Hz): the arm stood still rather than searched.
pub const STALL_STEPS: usize = 40;
pub const STALL_RADIUS_M: f32 = 0.02;

/// Whether the arm ended still: every TCP position recorded in the last `STALL_STEPS` steps of
/// the episode (at its queries, every `execute` steps, and at its end) lies within
/// `STALL_RADIUS_M` of the last one, and the track reaches back to the window's start. None for
/// rows recorded without a track.
pub fn ended_still(r: &EpisodeResult) -> Option<bool> {
    let &(end, last) = r.tcp_track.last()?;
    let from = end.saturating_sub(STALL_STEPS);
    let dist =
        |p: &[f32; 3]| p.iter().zip(&last).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
    let covered = r.tcp_track.iter().any(|(s, _)| *s <= from);
    Some(
        covered
            && r.tcp_track
                .iter()
                .filter(|(s, _)| *s >= from)
                .all(|(_, p)| dist(p) <= STALL_RADIUS_M),
    )
}

/// The gate counts as open on a chunk when tau exceeds this: below it the probe action's weight
/// alpha * tau is under a tenth of alpha, too little to change what the arm does.
pub const OPEN_TAU: f32 = 0.1;

pub(crate) fn condition_summary(rows: &[&Row], is_break: bool) -> ConditionSummary {
    let n = rows.len();
    let count = |o: Outcome| rows.iter().filter(|r| r.result.outcome == o).count();
    let clean = if is_break { count(Outcome::Old) } else { count(Outcome::Success) };
    let mut steps: Vec<f64> = rows.iter().map(|r| r.result.steps as f64).collect();
    steps.sort_by(f64::total_cmp);
    let taus: Vec<f32> = rows.iter().flat_map(|r| r.result.tau.iter().copied()).collect();
    let gated: Vec<(f32, bool)> = rows
        .iter()
        .flat_map(|r| r.result.tau.iter().copied().zip(r.result.probe_closer.iter().copied()))
        .collect();
    let closer = gated.iter().filter(|(_, c)| *c).count();
    ConditionSummary {
        clean_success: Rate::new(clean, n),
        new: is_break.then(|| Rate::new(count(Outcome::New), n)),
        old: is_break.then(|| Rate::new(count(Outcome::Old), n)),
        other: is_break.then(|| Rate::new(count(Outcome::OtherOrTimeout), n)),
        mean_steps: mean(steps.iter().copied()),
        median_steps: percentile(&steps, 0.5),
        timeout: Rate::new(rows.iter().filter(|r| r.result.timed_out).count(), n),
        stall: rows
            .iter()
            .filter(|r| r.result.timed_out)
            .map(|r| ended_still(&r.result))
            .collect::<Option<Vec<bool>>>()
            .map(|s| Rate::new(s.iter().filter(|&&b| b).count(), n)),
        mean_tau: mean(taus.iter().map(|&t| f64::from(t))),
        gate_open: Rate::new(taus.iter().filter(|&&t| t > OPEN_TAU).count(), taus.len()),
        tau_quantiles: (!taus.is_empty()).then(|| {
            let mut t: Vec<f64> = taus.iter().map(|&v| f64::from(v)).collect();
            t.sort_by(f64::total_cmp);
            [percentile(&t, 0.1), percentile(&t, 0.5), percentile(&t, 0.9), t[t.len() - 1]]
        }),
        false_activation: (!gated.is_empty()).then(|| {
            Rate::new(gated.iter().filter(|(t, c)| *t > OPEN_TAU && !c).count(), gated.len())
        }),
        false_negative: (!gated.is_empty())
            .then(|| Rate::new(gated.iter().filter(|(t, c)| *t <= OPEN_TAU && *c).count(), closer)),
        evidence: gate_evidence(rows),
        mean_residual_norm: mean(
            rows.iter().flat_map(|r| r.result.residual_norm.iter().map(|&x| f64::from(x))),
        ),
    }
}

fn action_diagnostics(rows: &[&Row]) -> Option<ActionDiagnostics> {
    // The first row of each (condition family, task, seed, episode), conditions in name order:
    // control:K and break:FAMILY pair with clean like control and break (with several break
    // families, the first by name); breaks under a visual shift do not pair.
    let mut by_name: Vec<&Row> =
        rows.iter().copied().filter(|r| !r.key.condition.contains('+')).collect();
    by_name.sort_by(|a, b| a.key.condition.cmp(&b.key.condition));
    let mut index: HashMap<(&str, &str, u64, usize), &Row> = HashMap::new();
    for r in by_name {
        index
            .entry((family(&r.key.condition), r.key.task.as_str(), r.key.seed, r.key.episode))
            .or_insert(r);
    }
    let find = |fam: &str, k: &Key| index.get(&(fam, k.task.as_str(), k.seed, k.episode)).copied();
    let mut fc = Vec::new();
    let mut pf = Vec::new();
    for c in rows.iter().filter(|r| r.key.condition == "clean") {
        let (Some(u), Some(b)) = (find("control", &c.key), find("break", &c.key)) else { continue };
        fc.push((
            l2(&b.result.first_chunk, &c.result.first_chunk),
            l2(&u.result.first_chunk, &c.result.first_chunk),
        ));
        let k = PREFIX_STEPS * 7;
        let m = k.min(b.result.prefix.len()).min(c.result.prefix.len()).min(u.result.prefix.len());
        pf.push((
            l2(&b.result.prefix[..m], &c.result.prefix[..m]),
            l2(&u.result.prefix[..m], &c.result.prefix[..m]),
        ));
    }
    if fc.is_empty() {
        return None;
    }
    Some(ActionDiagnostics {
        pairs: fc.len(),
        break_farther: Rate::new(fc.iter().filter(|(b, u)| b > u).count(), fc.len()),
        clean_reference_gap: mean(fc.iter().map(|(b, u)| b - u)),
        first_chunk_break: mean(fc.iter().map(|p| p.0)),
        first_chunk_control: mean(fc.iter().map(|p| p.1)),
        prefix_break: mean(pf.iter().map(|p| p.0)),
        prefix_control: mean(pf.iter().map(|p| p.1)),
    })
}

/// A condition's family: `control:2` -> `control`, `break:target_object` -> `break`.
pub fn family(condition: &str) -> &str {
    condition.split(':').next().unwrap_or(condition)
}

/// `break` or `break:FAMILY`: a break on the unshifted view (the report's break rows, the
/// control-break gap and the action pairs use these).
pub fn is_plain_break(condition: &str) -> bool {
    family(condition) == "break" && !condition.contains('+')
}

/// `break`, `break:FAMILY` and a break under a visual shift (`break+style`, `break:FAMILY+style`).
pub fn is_break(condition: &str) -> bool {
    family(condition).split('+').next() == Some("break")
}

fn arm_summary(rows: &[&Row]) -> ArmSummary {
    let mut conditions = BTreeMap::new();
    let names: std::collections::BTreeSet<&str> =
        rows.iter().map(|r| r.key.condition.as_str()).collect();
    for c in names {
        let sel: Vec<&Row> = rows.iter().copied().filter(|r| r.key.condition == c).collect();
        conditions.insert(c.to_string(), condition_summary(&sel, is_break(c)));
    }
    let control =
        conditions.iter().find(|(c, _)| family(c) == "control").map(|(_, s)| s.clean_success.rate);
    // The first plain break (`break`, `break:FAMILY`), never a break under a visual shift.
    let brk = conditions.iter().find(|(c, _)| is_plain_break(c)).map(|(_, s)| s.clean_success.rate);
    let mut lat: Vec<f64> = rows.iter().flat_map(|r| r.result.latency_us.iter().copied()).collect();
    lat.sort_by(f64::total_cmp);
    ArmSummary {
        conditions,
        control_break_gap: control.zip(brk).map(|(u, b)| 100.0 * (u - b)),
        actions: action_diagnostics(rows),
        latency_us: (!lat.is_empty()).then(|| Latency {
            chunks: lat.len(),
            p50: percentile(&lat, 0.5),
            p95: percentile(&lat, 0.95),
        }),
    }
}

/// The campaign's summary from its rows (any subset: a partial campaign summarises what it has).
impl Summary {
    /// Writes `campaign.json` in the campaign directory.
    pub fn save(&self, dir: &Path) -> Result<(), CampaignError> {
        let path = dir.join("campaign.json");
        let text = serde_json::to_string_pretty(self).expect("a summary serialises");
        std::fs::write(&path, text).map_err(|e| file_err(&path, e))
    }
}

pub fn summarize(plan: &Plan, rows: &[Row], meta: serde_json::Value) -> Summary {
    let mut tasks = BTreeMap::new();
    let scopes: Vec<Option<&String>> =
        plan.tasks.iter().map(Some).chain((plan.tasks.len() > 1).then_some(None)).collect();
    for scope in scopes {
        let mut arms = BTreeMap::new();
        for arm in &plan.arms {
            let sel: Vec<&Row> = rows
                .iter()
                .filter(|r| r.key.arm == arm.name && scope.is_none_or(|t| &r.key.task == t))
                .collect();
            if !sel.is_empty() {
                arms.insert(arm.name.clone(), arm_summary(&sel));
            }
        }
        tasks.insert(scope.cloned().unwrap_or_else(|| "all".into()), arms);
    }
    Summary {
        plan: plan.clone(),
        episodes_done: rows.len(),
        episodes_planned: plan.keys().len(),
        tasks,
        paired: paired_tests(plan, rows),
        meta,
    }
}
