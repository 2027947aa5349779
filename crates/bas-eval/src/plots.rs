//! PNG figures of a campaign summary (`bas report --plots DIR`): plotters on an RGB buffer, the
//! embedded DejaVu Sans for labels, PNG from bas-render's encoder.
//!
//! - `process.png`: the process side, pooled over the tasks: success per condition and arm with
//!   Wilson 95% whiskers (under break, Break(clean): the old task still done); the changed-task
//!   decomposition New / Old / Other when a break was run; mean steps per condition.
//! - `action-gap.png`: the action side: first-chunk and executed-prefix distances to the clean
//!   chunk, control ‖U−C‖ against break ‖B−C‖, and the clean-reference gap, per arm.

use crate::campaign::{ArmSummary, Summary, family};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::{Path, PathBuf};

const FONT: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");
const PANEL: (u32, u32) = (560, 420);
/// Arm colours (Tableau 10), in plan order.
const COLOURS: [RGBColor; 6] = [
    RGBColor(78, 121, 167),
    RGBColor(242, 142, 43),
    RGBColor(89, 161, 79),
    RGBColor(225, 87, 89),
    RGBColor(176, 122, 161),
    RGBColor(118, 183, 178),
];
const NEW: RGBColor = RGBColor(89, 161, 79);
const OLD: RGBColor = RGBColor(225, 87, 89);
const OTHER: RGBColor = RGBColor(186, 176, 172);

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("the embedded DejaVu Sans font did not load")]
    Font,
    #[error("plotting: {0}")]
    Draw(String),
    #[error("creating {}: {source}", path.display())]
    Dir { path: PathBuf, source: std::io::Error },
    #[error("the summary has {0} (no episodes yet?)")]
    Empty(&'static str),
    #[error(transparent)]
    Png(#[from] bas_render::image::ImageError),
}

type Result<T> = std::result::Result<T, PlotError>;

fn register_font() -> Result<()> {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if *ONCE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    }) {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// plotters' errors carry the backend's error type; only their text is kept.
fn err(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// One bar group per label, one bar per series; `values[s][g]` is (value, optional whisker).
struct Bars<'a> {
    title: &'a str,
    y_label: &'a str,
    groups: Vec<String>,
    series: Vec<String>,
    values: Vec<Vec<(f64, Option<(f64, f64)>)>>,
    y_max: f64,
}

fn bars(area: &DrawingArea<BitMapBackend, Shift>, b: &Bars) -> Result<()> {
    let (ng, ns) = (b.groups.len(), b.series.len().max(1));
    // Below the lowest bar the axis leaves room for the group labels, drawn inside the chart.
    let lowest = b.values.iter().flatten().map(|(v, _)| *v).fold(0.0, f64::min);
    let floor = lowest - 0.12 * b.y_max;
    let mut chart = ChartBuilder::on(area)
        .caption(b.title, ("sans-serif", 18))
        .margin(12)
        .y_label_area_size(52)
        .x_label_area_size(8)
        .build_cartesian_2d(-0.5..ng as f64 - 0.5, floor..b.y_max)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .disable_x_axis()
        .y_desc(b.y_label)
        .y_label_style(("sans-serif", 13))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    let width = 0.8 / ns as f64;
    for (s, vals) in b.values.iter().enumerate() {
        let colour = COLOURS[s % COLOURS.len()];
        for (g, &(v, whisker)) in vals.iter().enumerate() {
            let x0 = g as f64 - 0.4 + s as f64 * width;
            let bar =
                Rectangle::new([(x0 + 0.05 * width, 0.0), (x0 + 0.95 * width, v)], colour.filled());
            chart.draw_series(std::iter::once(bar)).map_err(err)?;
            if let Some((lo, hi)) = whisker {
                let xc = x0 + width / 2.0;
                let w = 0.2 * width;
                let lines = [
                    vec![(xc, lo), (xc, hi)],
                    vec![(xc - w, lo), (xc + w, lo)],
                    vec![(xc - w, hi), (xc + w, hi)],
                ];
                chart
                    .draw_series(
                        lines.into_iter().map(|l| PathElement::new(l, BLACK.stroke_width(1))),
                    )
                    .map_err(err)?;
            }
        }
    }
    let size = if ng > 6 { 11 } else { 13 };
    let label =
        ("sans-serif", size).into_font().color(&BLACK).pos(Pos::new(HPos::Center, VPos::Center));
    chart
        .draw_series(b.groups.iter().enumerate().map(|(g, name)| {
            Text::new(name.clone(), (g as f64, lowest - 0.06 * b.y_max), label.clone())
        }))
        .map_err(err)?;
    // The legend: series names with their colours, top left.
    let key = ("sans-serif", 13).into_font().color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
    for (s, name) in b.series.iter().enumerate() {
        let y = b.y_max * (0.97 - 0.07 * s as f64);
        let colour = COLOURS[s % COLOURS.len()];
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(-0.47, y - 0.025 * b.y_max), (-0.37, y + 0.015 * b.y_max)],
                colour.filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new(
                name.clone(),
                (-0.33, y - 0.005 * b.y_max),
                key.clone(),
            )))
            .map_err(err)?;
    }
    Ok(())
}

/// Stacked New / Old / Other shares of the break episodes, one bar per arm.
fn decomposition(
    area: &DrawingArea<BitMapBackend, Shift>,
    arms: &[(&String, &ArmSummary)],
) -> Result<()> {
    let mut chart = ChartBuilder::on(area)
        .caption("changed task under break", ("sans-serif", 18))
        .margin(12)
        .y_label_area_size(52)
        .x_label_area_size(8)
        .build_cartesian_2d(-0.5..arms.len() as f64 - 0.5, -12.0..100.0)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .disable_x_axis()
        .y_desc("% of break episodes")
        .y_label_style(("sans-serif", 13))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    let label =
        ("sans-serif", 13).into_font().color(&BLACK).pos(Pos::new(HPos::Center, VPos::Center));
    for (i, (name, arm)) in arms.iter().enumerate() {
        let (mut n, mut new, mut old) = (0usize, 0usize, 0usize);
        for (c, s) in &arm.conditions {
            if family(c) == "break" {
                n += s.clean_success.n;
                new += s.new.as_ref().map_or(0, |r| r.count);
                old += s.old.as_ref().map_or(0, |r| r.count);
            }
        }
        if n == 0 {
            continue;
        }
        let pct = |k: usize| 100.0 * k as f64 / n as f64;
        let (a, b) = (pct(new), pct(new) + pct(old));
        let x = i as f64;
        for (lo, hi, colour) in [(0.0, a, NEW), (a, b, OLD), (b, 100.0, OTHER)] {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x - 0.3, lo), (x + 0.3, hi)],
                    colour.filled(),
                )))
                .map_err(err)?;
        }
        chart
            .draw_series(std::iter::once(Text::new(name.to_string(), (x, -6.0), label.clone())))
            .map_err(err)?;
    }
    let key = ("sans-serif", 13).into_font().color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
    for (k, (name, colour)) in
        [("New", NEW), ("Old", OLD), ("Other / timeout", OTHER)].into_iter().enumerate()
    {
        let (x0, y) = (arms.len() as f64 - 0.5 - 0.9, 96.0 - 7.0 * k as f64);
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x0, y - 2.5), (x0 + 0.08, y + 1.5)],
                colour.filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new(name, (x0 + 0.12, y - 0.5), key.clone())))
            .map_err(err)?;
    }
    Ok(())
}

/// Writes the figures into `dir`; returns their paths.
pub fn write(s: &Summary, dir: &Path) -> Result<Vec<PathBuf>> {
    register_font()?;
    std::fs::create_dir_all(dir)
        .map_err(|source| PlotError::Dir { path: dir.to_path_buf(), source })?;
    // Pooled over tasks ("all" when there are several), else the one task's.
    let pooled = s
        .tasks
        .get("all")
        .or_else(|| s.tasks.values().next())
        .ok_or(PlotError::Empty("no results"))?;
    let arms: Vec<(&String, &ArmSummary)> =
        s.plan.arms.iter().filter_map(|a| pooled.get_key_value(&a.name)).collect();
    if arms.is_empty() {
        return Err(PlotError::Empty("no arm with episodes"));
    }
    let conditions: Vec<String> = s.plan.conditions.clone();
    let series: Vec<String> = arms.iter().map(|(n, _)| n.to_string()).collect();
    let value =
        |arm: &ArmSummary,
         c: &str,
         f: &dyn Fn(&crate::campaign::ConditionSummary) -> (f64, Option<(f64, f64)>)| {
            arm.conditions.get(c).map_or((0.0, None), f)
        };
    let mut out = Vec::new();

    // Wider panels for many conditions; the decomposition only when a break was run.
    let wide = PANEL.0.max(64 * conditions.len() as u32);
    let with_break = arms.iter().any(|(_, a)| a.conditions.values().any(|c| c.new.is_some()));
    let mid = if with_break { PANEL.0.max(130 * arms.len() as u32) } else { 0 };
    let (w, h) = (2 * wide + mid, PANEL.1);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let (first, rest) = root.split_horizontally(wide);
        let (middle, last) = rest.split_horizontally(mid);
        let success = Bars {
            title: "success (break: old task done)",
            y_label: "% of episodes",
            groups: conditions.clone(),
            series: series.clone(),
            values: arms
                .iter()
                .map(|(_, a)| {
                    conditions
                        .iter()
                        .map(|c| {
                            value(a, c, &|s| {
                                (
                                    100.0 * s.clean_success.rate,
                                    Some((100.0 * s.clean_success.lo, 100.0 * s.clean_success.hi)),
                                )
                            })
                        })
                        .collect()
                })
                .collect(),
            y_max: 100.0,
        };
        bars(&first, &success)?;
        if with_break {
            decomposition(&middle, &arms)?;
        }
        let max_steps = arms
            .iter()
            .flat_map(|(_, a)| a.conditions.values().map(|c| c.mean_steps))
            .fold(1.0, f64::max);
        let steps = Bars {
            title: "mean steps per episode",
            y_label: "steps",
            groups: conditions.clone(),
            series: series.clone(),
            values: arms
                .iter()
                .map(|(_, a)| {
                    conditions.iter().map(|c| value(a, c, &|s| (s.mean_steps, None))).collect()
                })
                .collect(),
            y_max: 1.15 * max_steps,
        };
        bars(&last, &steps)?;
        root.present().map_err(err)?;
    }
    let p = dir.join("process.png");
    bas_render::image::write_png_rgb(&p, w, h, &buf)?;
    out.push(p);

    let with_actions: Vec<(&String, &ArmSummary)> =
        arms.iter().copied().filter(|(_, a)| a.actions.is_some()).collect();
    if !with_actions.is_empty() {
        let (w, h) = (2 * PANEL.0, PANEL.1);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            let panels = root.split_evenly((1, 2));
            let d = |a: &ArmSummary| a.actions.clone().expect("filtered");
            let metrics: [(&str, fn(&crate::campaign::ActionDiagnostics) -> f64); 4] = [
                ("first U-C", |d| d.first_chunk_control),
                ("first B-C", |d| d.first_chunk_break),
                ("prefix U-C", |d| d.prefix_control),
                ("prefix B-C", |d| d.prefix_break),
            ];
            let max = with_actions
                .iter()
                .flat_map(|(_, a)| metrics.iter().map(move |(_, f)| f(&d(a))))
                .fold(0.1, f64::max);
            let distances = Bars {
                title: "distance to the clean chunk",
                y_label: "L2, action units",
                groups: metrics.iter().map(|(n, _)| n.to_string()).collect(),
                series: with_actions.iter().map(|(n, _)| n.to_string()).collect(),
                values: with_actions
                    .iter()
                    .map(|(_, a)| metrics.iter().map(|(_, f)| (f(&d(a)), None)).collect())
                    .collect(),
                y_max: 1.2 * max,
            };
            bars(&panels[0], &distances)?;
            let gap_max =
                with_actions.iter().map(|(_, a)| d(a).clean_reference_gap).fold(0.1, f64::max);
            let gap = Bars {
                title: "clean-reference gap (B-C minus U-C)",
                y_label: "L2, first chunk",
                groups: vec!["gap".into()],
                series: with_actions.iter().map(|(n, _)| n.to_string()).collect(),
                values: with_actions
                    .iter()
                    .map(|(_, a)| vec![(d(a).clean_reference_gap, None)])
                    .collect(),
                y_max: 1.3 * gap_max,
            };
            bars(&panels[1], &gap)?;
            root.present().map_err(err)?;
        }
        let p = dir.join("action-gap.png");
        bas_render::image::write_png_rgb(&p, w, h, &buf)?;
        out.push(p);
    }
    Ok(out)
}
