//! Learning curves: the greedy validation ADE every Stage 0/1 run logs (`val_ade`, on the first
//! `train.val_ade_clips` val clips) against optimiser steps along each row's chain of runs
//! (Stage 0, then the Stage-1 run initialised from it), and whether the row has plateaued.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Result;

use super::plot::{xy_plot, Point, Series};
use super::{Results, Table1Row};
use crate::viz::canvas::Canvas;

/// A plateau: the last this fraction of a chain's steps ...
pub const PLATEAU_TAIL: f64 = 0.2;
/// ... improved its validation ADE by less than this (relative).
pub const PLATEAU_GAIN: f64 = 0.02;

/// One row's curve: `(cumulative step, val ADE)` in step order and the chain's total steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    pub row: &'static str,
    pub points: Vec<(f64, f64)>,
    pub steps: f64,
}

impl Curve {
    /// `(ADE at the last point at or before (1 − PLATEAU_TAIL)·steps, final ADE, relative gain)`;
    /// `None` without a point that early.
    pub fn tail_gain(&self) -> Option<(f64, f64, f64)> {
        let cut = (1.0 - PLATEAU_TAIL) * self.steps;
        let early = self.points.iter().rev().find(|p| p.0 <= cut + 1e-9)?.1;
        let last = self.points.last()?.1;
        Some((early, last, (early - last) / early))
    }
}

/// The val ADE points of one run, `(step, ADE)`, and its last step.
fn run_points(run: &Path) -> Option<(Vec<(f64, f64)>, f64)> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).ok()?;
    let (mut pts, mut last) = (Vec::new(), 0.0f64);
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        let step = v.get("step").and_then(|s| s.as_f64()).unwrap_or(0.0);
        last = last.max(step);
        if let Some(a) = v.get("val_ade").and_then(|a| a.as_f64()) {
            pts.push((step, a));
        }
    }
    Some((pts, last))
}

/// A run and the Stage 0/1 runs it was initialised from, oldest first.
fn chain(run: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    let mut cur = Some(run.to_path_buf());
    while let Some(r) = cur {
        let Ok(info) = crate::run::RunInfo::read(&r) else { break };
        if info.stage == "0" || info.stage == "1" {
            v.push(r.clone());
        }
        cur = info.init.filter(|_| v.len() < 8);
    }
    v.reverse();
    v
}

/// The SFT rows' curves (first seed of each; rows whose runs are gone or logged no `val_ade`
/// are left out).
pub fn curves(res: &Results) -> Vec<Curve> {
    let rows = [
        Table1Row::None,
        Table1Row::NoneMatched,
        Table1Row::NoneTokensMatched,
        Table1Row::Lwm0Star,
        Table1Row::Lwm0StarMatched,
        Table1Row::TextCot,
        Table1Row::TextCotMatched,
        Table1Row::TextCotObservable,
        Table1Row::Latent,
    ];
    let mut out = Vec::new();
    for r in rows {
        let Some(run) = res.table1(r).and_then(|row| row.members.first()).and_then(|m| m.model.as_ref())
        else {
            continue;
        };
        let (mut points, mut offset) = (Vec::new(), 0.0);
        for link in chain(&run.run) {
            let Some((pts, last)) = run_points(&link) else { continue };
            points.extend(pts.into_iter().map(|(s, a)| (offset + s, a)));
            offset += last;
        }
        if !points.is_empty() {
            out.push(Curve { row: r.short(), points, steps: offset });
        }
    }
    out
}

/// The curves as one figure.
pub fn figure(curves: &[Curve]) -> Option<Canvas> {
    if curves.is_empty() {
        return None;
    }
    // One colour per row (the rows are at most nine). Latent CoT's chain starts with LWM0-only*'s
    // Stage-0 run, so the two curves coincide up to its last step.
    let colors = [
        [90, 90, 90],
        [40, 110, 200],
        [20, 180, 190],
        [40, 150, 70],
        [200, 60, 40],
        [150, 80, 180],
        [220, 140, 20],
        [120, 60, 20],
        [230, 90, 160],
    ];
    let series: Vec<Series> = curves
        .iter()
        .enumerate()
        .map(|(i, c)| Series {
            name: c.row.to_string(),
            color: colors[i % colors.len()],
            points: c.points.iter().map(|&(x, y)| Point { x, y, err: None, label: String::new() }).collect(),
            line: true,
        })
        .collect();
    let (canvas, _) =
        xy_plot("Learning curves: greedy val ADE", "optimiser steps", "val ADE (m)", &series, 720, 480);
    Some(canvas)
}

/// The plateau table.
pub fn table(curves: &[Curve]) -> String {
    let mut s = format!(
        "| Row | steps | val ADE at {:.0} % of the steps | final | gain over the last {:.0} % | plateaued (< {:.0} %) |\n|---|---|---|---|---|---|\n",
        100.0 * (1.0 - PLATEAU_TAIL),
        100.0 * PLATEAU_TAIL,
        100.0 * PLATEAU_GAIN
    );
    for c in curves {
        match c.tail_gain() {
            Some((early, last, gain)) => {
                let _ = writeln!(
                    s,
                    "| {} | {:.0} | {early:.3} | {last:.3} | {:+.1} % | {} |",
                    c.row,
                    c.steps,
                    100.0 * gain,
                    if gain < 0.0 {
                        "yes (val ADE rose)"
                    } else if gain < PLATEAU_GAIN {
                        "yes"
                    } else {
                        "no"
                    }
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "| {} | {:.0} | – | {:.3} | – | too few points |",
                    c.row,
                    c.steps,
                    c.points.last().map_or(f64::NAN, |p| p.1)
                );
            }
        }
    }
    s
}

/// Write the figure to `figures/learning_curves.png` and return it with the table.
pub fn write(res: &Results, figures: &Path) -> Result<Option<(PathBuf, String)>> {
    let cs = curves(res);
    let Some(fig) = figure(&cs) else { return Ok(None) };
    let p = figures.join("learning_curves.png");
    fig.write_png(&p)?;
    Ok(Some((p, table(&cs))))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plateau_is_the_gain_over_the_last_fifth() {
        let c = Curve { row: "x", points: vec![(100.0, 5.0), (400.0, 4.0), (500.0, 3.96)], steps: 500.0 };
        let (early, last, gain) = c.tail_gain().unwrap();
        assert_eq!((early, last), (4.0, 3.96));
        assert!((gain - 0.01).abs() < 1e-12);
        assert!(table(&[c]).contains("| x | 500 | 4.000 | 3.960 | +1.0 % | yes |"));
        let c = Curve { row: "y", points: vec![(100.0, 5.0), (390.0, 4.5), (500.0, 4.0)], steps: 500.0 };
        assert!(table(&[c]).contains("+11.1 % | no |"));
        let c = Curve { row: "w", points: vec![(400.0, 4.0), (500.0, 4.4)], steps: 500.0 };
        assert!(table(&[c]).contains("-10.0 % | yes (val ADE rose) |"));
        let c = Curve { row: "z", points: vec![(500.0, 4.0)], steps: 500.0 };
        assert!(c.tail_gain().is_none() && table(&[c]).contains("too few points"));
    }
}
