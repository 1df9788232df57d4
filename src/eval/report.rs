//! Markdown tables in the paper's layouts: Table 1 (main metrics, one row per planner, with the
//! interactive subset's ADE, Coll@5.0 and clip count beside them) and Table 2 (ADE per scenario
//! category, one column per planner, with Overall and Interactive rows).
use std::fmt::Write as _;

use super::evaluate::{Evaluation, InteractiveSummary, Summary};
use crate::data::clip::Scenario;

fn pct(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "n/a".into())
}

/// The Interactive cells of a Table-1 row: ADE, Coll@5.0, clips (`–` without such clips).
fn interactive_cells(i: Option<&InteractiveSummary>) -> String {
    match i.and_then(InteractiveSummary::nonempty) {
        Some(m) => format!("{:.3} | {:.3} | {}", m.ade, m.coll_5_0, m.clips),
        None => "– | – | 0".into(),
    }
}

/// Table 1: ADE, OffRoad@2.5/5.0 (%), Coll@2.5/5.0 (%), Corner Dist, plus minADE and FDE over
/// all clips, then ADE, Coll@5.0 and the clip count over the interactive ones.
pub fn table1(rows: &[(&str, &Summary, Option<&InteractiveSummary>)]) -> String {
    let mut s = String::new();
    s.push_str("| Planner | ADE ↓ | OffRoad@2.5 ↓ | OffRoad@5.0 ↓ | Coll@2.5 ↓ | Coll@5.0 ↓ | Corner Dist ↓ | minADE ↓ | FDE ↓ | Interactive ADE ↓ | Interactive Coll@5.0 ↓ | Interactive clips |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for (name, m, i) in rows {
        let _ = writeln!(
            s,
            "| {name} | {:.3} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} |",
            m.ade,
            pct(m.offroad_2_5),
            pct(m.offroad_5_0),
            m.coll_2_5,
            m.coll_5_0,
            m.corner_dist,
            m.min_ade,
            m.fde,
            interactive_cells(*i)
        );
    }
    s
}

/// Table 2: ADE @ 6.4 s per scenario category (paper row order), with an Overall row.
pub fn table2(cols: &[&Evaluation]) -> String {
    let mut s = String::from("| Scenario Category |");
    for e in cols {
        let _ = write!(s, " {} |", e.planner);
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(cols.len()));
    s.push('\n');
    for sc in Scenario::ALL {
        let cells: Vec<Option<(f64, usize)>> = cols
            .iter()
            .map(|e| {
                e.per_scenario
                    .iter()
                    .find(|r| r.scenario == sc.name())
                    .map(|r| (r.summary.ade, r.summary.clips))
            })
            .collect();
        if cells.iter().all(Option::is_none) {
            continue;
        }
        let n = cells.iter().flatten().map(|c| c.1).max().unwrap_or(0);
        let _ = write!(s, "| {} ({n}) |", sc.name());
        for c in cells {
            match c {
                Some((ade, _)) => {
                    let _ = write!(s, " {ade:.3} |");
                }
                None => s.push_str(" – |"),
            }
        }
        s.push('\n');
    }
    s.push_str("| **Overall** |");
    for e in cols {
        let _ = write!(s, " {:.3} |", e.overall.ade);
    }
    s.push('\n');
    let n = cols.iter().filter_map(|e| e.interactive.as_ref()).map(|i| i.summary.clips).max().unwrap_or(0);
    let _ = write!(s, "| **Interactive** ({n}) |");
    for e in cols {
        match e.interactive.as_ref().and_then(InteractiveSummary::nonempty) {
            Some(m) => {
                let _ = write!(s, " {:.3} |", m.ade);
            }
            None => s.push_str(" – |"),
        }
    }
    s.push('\n');
    s
}

/// Both tables with their notes, as `lcdrive eval` prints them.
pub fn tables(evals: &[&Evaluation]) -> String {
    let rows: Vec<(&str, &Summary, Option<&InteractiveSummary>)> =
        evals.iter().map(|e| (e.planner.as_str(), &e.overall, e.interactive.as_ref())).collect();
    let mut s = String::new();
    let first = evals.first().map(|e| (e.samples, e.overall.clips, e.ego_box));
    if let Some((samples, clips, ego)) = first {
        let _ = writeln!(
            s,
            "Table 1 — {clips} clips × {samples} samples; rates in % (mean over clips of the fraction of samples); \
             {}; Corner Dist: LCDrive's mean over 64 steps × 4 corners.\n",
            ego.describe(clips)
        );
    }
    s.push_str(&table1(&rows));
    for e in evals {
        if e.overall.no_map_clips > 0 {
            let _ = writeln!(
                s,
                "\n{}: OffRoad over {} clips with a map; {} clips have none and are excluded.",
                e.planner, e.overall.offroad_clips, e.overall.no_map_clips
            );
        }
        if let Some(i) = &e.interactive {
            let _ = write!(
                s,
                "\n{}: Interactive: the {} clips whose agent dependence (the expert's ADE with the other road users hidden) exceeds {} m",
                e.planner, i.summary.clips, i.threshold_m
            );
            if i.unknown_clips > 0 {
                let _ = write!(s, "; {} clips of unknown dependence are excluded", i.unknown_clips);
            }
            s.push_str(".\n");
        }
    }
    s.push_str("\nTable 2 — ADE @ 6.4 s (m) by scenario category (clips in parentheses).\n\n");
    s.push_str(&table2(evals));
    s
}
