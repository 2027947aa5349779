//! The campaign summary as Markdown tables shaped like the paper's (`bas report`).

use crate::campaign::{
    ArmSummary, ConditionSummary, OPEN_TAU, Rate, STALL_RADIUS_M, STALL_STEPS, Summary, family,
    is_break, is_plain_break,
};
use std::fmt::Write;

fn pct(r: &Rate) -> String {
    format!(
        "{:.1} [{:.1}, {:.1}] ({}/{})",
        100.0 * r.rate,
        100.0 * r.lo,
        100.0 * r.hi,
        r.count,
        r.n
    )
}

/// A p-value as a table shows it: three significant digits, tiny ones in scientific notation.
fn p_value(p: f64) -> String {
    if p < 1e-4 { format!("{p:.1e}") } else { format!("{p:.4}") }
}

/// A break's Other split into stall / timeout (still moving) / ended otherwise, counts of n.
fn other_split(c: &ConditionSummary) -> String {
    let (Some(other), Some(stall)) = (&c.other, &c.stall) else {
        return "- | - | -".into();
    };
    let n = other.n;
    let moving = c.timeout.count.saturating_sub(stall.count);
    let early = other.count.saturating_sub(c.timeout.count);
    format!("{} | {} | {}", pct(stall), pct(&Rate::new(moving, n)), pct(&Rate::new(early, n)))
}

fn cell(arm: &ArmSummary, prefix: &str, f: impl Fn(&ConditionSummary) -> String) -> String {
    arm.conditions.iter().find(|(c, _)| family(c) == prefix).map_or("-".into(), |(_, s)| f(s))
}

/// A break's cell: `f` of the arm's summary under break `b`, "-" where there is none.
fn break_cell(a: &ArmSummary, b: Option<&str>, f: &dyn Fn(&ConditionSummary) -> String) -> String {
    b.and_then(|b| a.conditions.get(b)).map_or("-".into(), f)
}

const SEMANTIC: [&str; 3] = ["clean", "control", "break"];

/// Clean, control and break conditions, a break under a visual shift included.
fn is_semantic(c: &str) -> bool {
    family(c).split('+').next().is_some_and(|f| SEMANTIC.contains(&f))
}

/// The break conditions a table's rows go over; a `break` column names them when there are several.
struct BreakRows<'a> {
    list: Vec<&'a str>,
}

impl<'a> BreakRows<'a> {
    fn of(conditions: impl Iterator<Item = &'a String>) -> Self {
        Self { list: conditions.map(String::as_str).collect() }
    }
    fn named(&self) -> bool {
        self.list.len() > 1
    }
    fn head(&self) -> &'static str {
        if self.named() { " break |" } else { "" }
    }
    fn rule(&self) -> &'static str {
        if self.named() { "---|" } else { "" }
    }
    fn col(&self, b: Option<&str>) -> String {
        match b {
            Some(b) if self.named() => format!(" {b} |"),
            _ => String::new(),
        }
    }
    /// One row per break, or one row of dashes when the plan has none.
    fn rows(&self) -> Vec<Option<&'a str>> {
        if self.list.is_empty() {
            vec![None]
        } else {
            self.list.iter().copied().map(Some).collect()
        }
    }
}

/// The report: one section per table, every rate as percent [Wilson 95%] (count/n).
pub fn markdown(s: &Summary) -> String {
    let mut o = String::new();
    for table in [
        campaign_header,
        breaking_table,
        changed_task_table,
        process_table,
        action_diagnostics_table,
        preserving_table,
        gate_table,
        paired_table,
        latency_table,
    ] {
        table(&mut o, s);
    }
    o
}

/// The campaign's heading and what it planned.
fn campaign_header(o: &mut String, s: &Summary) {
    let p = &s.plan;
    let _ = writeln!(o, "## Campaign: {} of {} episodes\n", s.episodes_done, s.episodes_planned);
    let _ = writeln!(
        o,
        "Tasks {}; conditions {}; arms {}; seeds {:?} x {} episodes. Rates are % [Wilson 95%] (count/n).\n",
        p.tasks.join(", "),
        p.conditions.join(", "),
        p.arms.iter().map(|a| a.name.as_str()).collect::<Vec<_>>().join(", "),
        p.seeds,
        p.episodes
    );
}

/// Clean, control and Break(clean) per task and arm, and the control - break gap.
fn breaking_table(o: &mut String, s: &Summary) {
    let p = &s.plan;
    // Over the plain breaks (`break`, `break:FAMILY`).
    let plain = BreakRows::of(p.conditions.iter().filter(|c| is_plain_break(c)));
    let has_clean = p.conditions.iter().any(|x| family(x) == "clean");
    if !has_clean && plain.list.is_empty() {
        return;
    }
    let scopes: Vec<&String> = s.tasks.keys().collect();
    let _ = writeln!(
        o,
        "### Breaking results (Break = the clean task's success under the break instruction; lower is better)\n"
    );
    let _ = writeln!(
        o,
        "| task | arm |{} clean | control | break (clean) | control - break |\n|---|---|{}---|---|---|---|",
        plain.head(),
        plain.rule()
    );
    for t in &scopes {
        for (arm, a) in &s.tasks[*t] {
            let control = a
                .conditions
                .iter()
                .find(|(c, _)| family(c) == "control")
                .map(|(_, c)| c.clean_success.rate);
            for b in plain.rows() {
                let gap = control
                    .zip(b.and_then(|b| a.conditions.get(b)))
                    .map(|(u, k)| 100.0 * (u - k.clean_success.rate));
                let _ = writeln!(
                    o,
                    "| {t} | {arm} |{} {} | {} | {} | {} |",
                    plain.col(b),
                    cell(a, "clean", |c| pct(&c.clean_success)),
                    cell(a, "control", |c| pct(&c.clean_success)),
                    break_cell(a, b, &|c| pct(&c.clean_success)),
                    gap.map_or("-".into(), |g| format!("{g:.1}"))
                );
            }
        }
    }
    o.push('\n');
}

/// New / Old / Other under every break, Other split into stall / timeout / ended otherwise.
fn changed_task_table(o: &mut String, s: &Summary) {
    // Over every break, those under a visual shift included.
    let every = BreakRows::of(s.plan.conditions.iter().filter(|c| is_break(c)));
    if every.list.is_empty() {
        return;
    }
    let scopes: Vec<&String> = s.tasks.keys().collect();
    let _ = writeln!(o, "### Changed task under break: New / Old / Other\n");
    let _ = writeln!(
        o,
        "Other = stall + timeout + ended otherwise. Stall: ran out of steps with the arm's TCP within {:.0} cm of where it ended for the last {STALL_STEPS} steps; timeout: ran out of steps still moving; ended otherwise: no goal reached before the end (- : rows recorded without the arm's track).\n",
        100.0 * STALL_RADIUS_M
    );
    let _ = writeln!(
        o,
        "| task | arm |{} New | Old | Other | stall | timeout | ended otherwise |\n|---|---|{}---|---|---|---|---|---|",
        every.head(),
        every.rule()
    );
    for t in &scopes {
        for (arm, a) in &s.tasks[*t] {
            for b in every.rows() {
                let f = |g: fn(&ConditionSummary) -> &Option<Rate>| {
                    break_cell(a, b, &|c| g(c).as_ref().map_or("-".into(), pct))
                };
                let split =
                    b.and_then(|b| a.conditions.get(b)).map_or("- | - | -".into(), other_split);
                let _ = writeln!(
                    o,
                    "| {t} | {arm} |{} {} | {} | {} | {split} |",
                    every.col(b),
                    f(|c| &c.new),
                    f(|c| &c.old),
                    f(|c| &c.other)
                );
            }
        }
    }
    o.push('\n');
}

/// Steps per episode and the timeouts (of which stalled), per task, arm and condition.
fn process_table(o: &mut String, s: &Summary) {
    let scopes: Vec<&String> = s.tasks.keys().collect();
    let _ = writeln!(o, "### Process statistics (steps per episode; timeout = ran out of steps)\n");
    let _ = writeln!(
        o,
        "| task | arm | condition | mean steps | median steps | timeout | of which stalled |\n|---|---|---|---|---|---|---|"
    );
    for t in &scopes {
        for (arm, a) in &s.tasks[*t] {
            for (c, cs) in &a.conditions {
                let _ = writeln!(
                    o,
                    "| {t} | {arm} | {c} | {:.1} | {:.0} | {} | {} |",
                    cs.mean_steps,
                    cs.median_steps,
                    pct(&cs.timeout),
                    cs.stall.as_ref().map_or("-".into(), pct)
                );
            }
        }
    }
    o.push('\n');
}

/// The action-space diagnostics on the same scene seeds.
fn action_diagnostics_table(o: &mut String, s: &Summary) {
    let scopes: Vec<&String> = s.tasks.keys().collect();
    let diag: Vec<_> = scopes
        .iter()
        .flat_map(|t| {
            s.tasks[*t].iter().filter_map(move |(arm, a)| a.actions.as_ref().map(|d| (t, arm, d)))
        })
        .collect();
    if !diag.is_empty() {
        let _ = writeln!(
            o,
            "### Action-space diagnostics (same scene seed; B, U, C = break, control, clean)\n"
        );
        let _ = writeln!(
            o,
            "| task | arm | pairs | break farther than control | clean-reference gap | first chunk ||B-C|| / ||U-C|| | executed prefix ||B-C|| / ||U-C|| |\n|---|---|---|---|---|---|---|"
        );
        for (t, arm, d) in diag {
            let _ = writeln!(
                o,
                "| {t} | {arm} | {} | {} | {:.3} | {:.3} / {:.3} | {:.3} / {:.3} |",
                d.pairs,
                pct(&d.break_farther),
                d.clean_reference_gap,
                d.first_chunk_break,
                d.first_chunk_control,
                d.prefix_break,
                d.prefix_control
            );
        }
        o.push('\n');
    }
}

/// Success under each same-meaning shift.
fn preserving_table(o: &mut String, s: &Summary) {
    let scopes: Vec<&String> = s.tasks.keys().collect();
    let preserving: Vec<&String> = s.plan.conditions.iter().filter(|c| !is_semantic(c)).collect();
    if !preserving.is_empty() {
        let _ = writeln!(o, "### Preserving results (success under a same-meaning shift)\n");
        let _ = writeln!(
            o,
            "| task | arm | {} |\n|---|---|{}",
            preserving.iter().map(|c| c.as_str()).collect::<Vec<_>>().join(" | "),
            "---|".repeat(preserving.len())
        );
        for t in &scopes {
            for (arm, a) in &s.tasks[*t] {
                let cells: Vec<String> = preserving
                    .iter()
                    .map(|c| a.conditions.get(*c).map_or("-".into(), |cs| pct(&cs.clean_success)))
                    .collect();
                let _ = writeln!(o, "| {t} | {arm} | {} |", cells.join(" | "));
            }
        }
        o.push('\n');
    }
}

/// The gate's diagnostics per chunk for the preserving arms.
fn gate_table(o: &mut String, s: &Summary) {
    let scopes: Vec<&String> = s.tasks.keys().collect();
    let gated: Vec<_> = s
        .plan
        .arms
        .iter()
        .filter(|a| matches!(a.mode, bas_gate::Mode::Pres | bas_gate::Mode::Full))
        .collect();
    if !gated.is_empty() {
        let _ = writeln!(
            o,
            "### Gate diagnostics (per chunk; reference = the instruction's expert at that state)\n"
        );
        let _ = writeln!(
            o,
            "The gate is open on a chunk when tau > {OPEN_TAU}. False activation: the gate opened although the probe action was not strictly closer to the reference, over all chunks. False negative: the probe action was closer but the gate stayed shut, over the chunks where it was closer. tau p10 / p50 / p90 / max over the cell's chunks. Evidence AUC: for the visual, semantic and action gaps of Eq. 7, P(a chunk where the probe was closer has the larger gap); 0.5 means the gap does not tell those chunks (the gate wants visual and action above 0.5, semantic below).\n"
        );
        let _ = writeln!(
            o,
            "| task | arm | condition | mean tau | tau p10 / p50 / p90 / max | gate open | false activation | false negative | evidence AUC vis / sem / act |\n|---|---|---|---|---|---|---|---|---|"
        );
        for t in &scopes {
            for arm in &gated {
                if let Some(a) = s.tasks[*t].get(&arm.name) {
                    for (c, cs) in &a.conditions {
                        let opt = |r: &Option<Rate>| r.as_ref().map_or("-".into(), pct);
                        let q = cs.tau_quantiles.map_or("-".into(), |q| {
                            format!("{:.3} / {:.3} / {:.3} / {:.3}", q[0], q[1], q[2], q[3])
                        });
                        let auc = cs.evidence.as_ref().map_or("-".into(), |e| {
                            format!("{:.2} / {:.2} / {:.2}", e.auc[0], e.auc[1], e.auc[2])
                        });
                        let _ = writeln!(
                            o,
                            "| {t} | {} | {c} | {:.4} | {q} | {} | {} | {} | {auc} |",
                            arm.name,
                            cs.mean_tau,
                            pct(&cs.gate_open),
                            opt(&cs.false_activation),
                            opt(&cs.false_negative)
                        );
                    }
                }
            }
        }
        o.push('\n');
    }
}

/// McNemar's exact test between arms on the same scenes.
fn paired_table(o: &mut String, s: &Summary) {
    if s.paired.is_empty() {
        return;
    }
    let _ = writeln!(
        o,
        "### Paired comparisons (same scenes: task, seed, episode; McNemar's exact test, pooled over tasks)\n"
    );
    let _ = writeln!(
        o,
        "Each pair of episodes is scored on one outcome; `A only` / `B only` are the discordant pairs, p is two-sided.\n"
    );
    let _ = writeln!(
        o,
        "| condition | outcome | A | B | pairs | both | A only | B only | A - B (points) | p |\n|---|---|---|---|---|---|---|---|---|---|"
    );
    for t in &s.paired {
        let diff = 100.0 * (t.a_only as f64 - t.b_only as f64) / t.pairs as f64;
        let _ = writeln!(
            o,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {diff:+.1} | {} |",
            t.condition,
            t.outcome,
            t.a,
            t.b,
            t.pairs,
            t.both,
            t.a_only,
            t.b_only,
            p_value(t.p)
        );
    }
    o.push('\n');
}

/// The calibration round trip per chunk, per arm.
fn latency_table(o: &mut String, s: &Summary) {
    if let Some(all) = s.tasks.get("all").or_else(|| s.tasks.values().next()) {
        let lat: Vec<_> =
            all.iter().filter_map(|(arm, a)| a.latency_us.as_ref().map(|l| (arm, l))).collect();
        if !lat.is_empty() {
            let _ = writeln!(
                o,
                "### Calibration latency per chunk (round trip seen by the campaign, microseconds)\n"
            );
            let _ = writeln!(o, "| arm | chunks | p50 | p95 |\n|---|---|---|---|");
            for (arm, l) in lat {
                let _ = writeln!(o, "| {arm} | {} | {:.1} | {:.1} |", l.chunks, l.p50, l.p95);
            }
            o.push('\n');
        }
    }
}
