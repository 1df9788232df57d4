//! The closed-loop section: every `lcdrive sim` result (closed_loop.json) beside the open-loop
//! row of the same run, and whether the two protocols rank the model rows alike.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Deserialize;

use super::bootstrap::{self, Interval};
use super::input::ModelInfo;
use super::{Results, RowKind, Table1Row};
use crate::eval::closed_loop::metrics::Summary;
use crate::eval::closed_loop::{ClosedLoopEval, SimPlanner};

/// The fields of closed_loop.json the report reads.
#[derive(Deserialize)]
struct SimFile {
    #[serde(default)]
    model: Option<ModelInfo>,
    #[serde(default)]
    split: String,
    #[serde(flatten)]
    eval: ClosedLoopEval,
}

/// One driver's closed-loop evaluation, labelled as in Table 1.
pub struct Driven {
    pub file: PathBuf,
    pub label: String,
    /// A trained model (the rows whose rankings are compared), not a reference driver.
    pub model: bool,
    /// Open-loop ADE of the same run, LWM source and seed, where it was evaluated.
    pub open_loop_ade: Option<f64>,
    /// The combined score's mean over clips with its 95 % bootstrap interval.
    pub score: Interval,
    pub split: String,
    pub eval: ClosedLoopEval,
}

fn reference_label(planner: &str) -> String {
    match planner {
        p if p == SimPlanner::Expert.name() => "expert (reactive)".into(),
        p if p == SimPlanner::GtReplay.name() => "gt-replay (log, non-reactive)".into(),
        p => p.to_string(),
    }
}

/// Read `files` and label each against the open-loop rows of `res`; references first, then the
/// models in Table 1's order.
pub fn read(files: &[PathBuf], res: &Results) -> Result<Vec<Driven>> {
    let mut out = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        let sf: SimFile = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a closed_loop.json", f.display()))?;
        let scores: Vec<f64> = sf.eval.clips.iter().map(|c| c.scores.score).collect();
        let score =
            bootstrap::mean(&scores, sf.eval.seed).with_context(|| format!("{}: no clips", f.display()))?;
        let (label, open_loop_ade, order) = match &sf.model {
            None => {
                let ade = res
                    .row(&RowKind::Reference(sf.eval.planner.clone()))
                    .and_then(|r| r.members.first())
                    .map(|m| m.eval.overall.ade);
                (reference_label(&sf.eval.planner), ade, 0)
            }
            Some(mi) => {
                let same = |m: &super::Member| {
                    m.model.as_ref().is_some_and(|o| Path::new(&o.run) == mi.run && o.lwm == mi.lwm)
                };
                let hit = Table1Row::ALL.iter().enumerate().find_map(|(i, &r)| {
                    let row = res.table1(r)?;
                    row.members
                        .iter()
                        .find(|m| same(m))
                        .map(|m| (r.short().to_string(), m.eval.overall.ade, i))
                });
                match hit {
                    Some((label, ade, i)) => (label, Some(ade), 1 + i),
                    None => (format!("{} ({})", mi.variant.name(), mi.run.display()), None, usize::MAX),
                }
            }
        };
        out.push((
            order,
            Driven {
                file: f.clone(),
                label,
                model: sf.model.is_some(),
                open_loop_ade,
                score,
                split: sf.split,
                eval: sf.eval,
            },
        ));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.label.cmp(&b.1.label)));
    Ok(out.into_iter().map(|x| x.1).collect())
}

/// How the model rows' open-loop (ADE, lower is better) and closed-loop (score, higher is better)
/// orders compare: Kendall's τ over the pairs, and which pairs disagree.
pub struct Agreement {
    pub open_order: Vec<String>,
    pub closed_order: Vec<String>,
    pub pairs: usize,
    /// Pairs ordered oppositely, and among them those whose closed-loop score intervals overlap.
    pub discordant: Vec<(String, String, bool)>,
    pub tau: f64,
}

pub fn agreement(rows: &[Driven]) -> Option<Agreement> {
    let m: Vec<(&Driven, f64)> =
        rows.iter().filter(|r| r.model).filter_map(|r| Some((r, r.open_loop_ade?))).collect();
    if m.len() < 2 {
        return None;
    }
    let order = |key: &dyn Fn(&(&Driven, f64)) -> f64| {
        let mut v: Vec<&(&Driven, f64)> = m.iter().collect();
        v.sort_by(|a, b| key(a).total_cmp(&key(b)));
        v.iter().map(|x| x.0.label.clone()).collect::<Vec<_>>()
    };
    let (mut concordant, mut discordant) = (0usize, Vec::new());
    let mut pairs = 0;
    for i in 0..m.len() {
        for j in i + 1..m.len() {
            let (a, b) = (&m[i], &m[j]);
            let open = a.1.total_cmp(&b.1);
            let closed = b.0.score.estimate.total_cmp(&a.0.score.estimate);
            if open.is_eq() || closed.is_eq() {
                continue;
            }
            pairs += 1;
            if open == closed {
                concordant += 1;
            } else {
                let overlap = a.0.score.lo <= b.0.score.hi && b.0.score.lo <= a.0.score.hi;
                discordant.push((a.0.label.clone(), b.0.label.clone(), overlap));
            }
        }
    }
    let tau = if pairs == 0 { 0.0 } else { (concordant as f64 - discordant.len() as f64) / pairs as f64 };
    Some(Agreement {
        open_order: order(&|x| x.1),
        closed_order: order(&|x| -x.0.score.estimate),
        pairs,
        discordant,
        tau,
    })
}

fn row_cells(m: &Summary) -> String {
    format!(
        "{:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} | {:.1} | {:.1} | {:.2}",
        m.nc,
        m.dac,
        m.tlc,
        m.ep,
        m.ttc,
        m.comfort,
        m.at_fault_collision,
        m.offroad,
        m.red_light,
        m.ade_to_expert
    )
}

/// The section's Markdown (empty input: a line saying no closed-loop run was given).
pub fn markdown(rows: &[Driven], root: &Path) -> String {
    let Some(first) = rows.first() else {
        return "No closed-loop evaluation was given (`lcdrive sim`; `reproduce.closed_loop`).\n".into();
    };
    let e = &first.eval;
    let mut s = format!(
        "Every driver starts from each `{}` clip's rebuilt t0 state and drives {:.1} s, replanning at {} Hz \
         on what it sees (cameras and ego history; LWM_0 from the observed past for LWM0-only*); the ego \
         follows each plan's Δ-poses at 10 Hz and the agents react to it as to each other (first training \
         seed). Score = NC · DAC · TLC · (5·EP + 5·TTC + 2·C) / 12, after NAVSIM's PDM score (README \
         \"Closed-loop evaluation\"), with a 95 % bootstrap interval over clips; rates in % of clips; \
         the last column is the mean distance to the expert's closed-loop positions.\n\n",
        first.split, e.horizon_s, e.replan_hz
    );
    s.push_str(
        "| Driver | Score ↑ | Interactive score ↑ | NC ↑ | DAC ↑ | TLC ↑ | EP ↑ | TTC ↑ | C ↑ | At-fault coll ↓ | Off-road ↓ | Red light ↓ | Dist. to expert (m) | Open-loop ADE |\n",
    );
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let i = &r.eval.interactive.summary;
        let inter = if i.clips == 0 { "–".to_string() } else { format!("{:.3} ({})", i.score, i.clips) };
        let _ = writeln!(
            s,
            "| {} | {} | {inter} | {} | {} |",
            r.label,
            r.score.fmt(3),
            row_cells(&r.eval.overall),
            r.open_loop_ade.map(|a| format!("{a:.3}")).unwrap_or_else(|| "–".into())
        );
    }
    let _ = writeln!(
        s,
        "\n{} clips each (interactive: agent dependence > {} m). Files: {}.\n",
        first.eval.overall.clips,
        first.eval.interactive.threshold_m,
        rows.iter()
            .map(|r| format!("`{}`", super::markdown::relative_to(&r.file, root)))
            .collect::<Vec<_>>()
            .join(", ")
    );
    // Per scenario: the combined score of each driver.
    let _ = write!(s, "Score by scenario:\n\n| Scenario (clips) |");
    for r in rows {
        let _ = write!(s, " {} |", r.label);
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(rows.len()));
    s.push('\n');
    for sc in &first.eval.per_scenario {
        let _ = write!(s, "| {} ({}) |", sc.scenario, sc.summary.clips);
        for r in rows {
            let v = r.eval.per_scenario.iter().find(|p| p.scenario == sc.scenario);
            let _ = write!(
                s,
                " {} |",
                v.map(|p| format!("{:.3}", p.summary.score)).unwrap_or_else(|| "–".into())
            );
        }
        s.push('\n');
    }
    match agreement(rows) {
        None => s.push_str("\nFewer than two model rows were driven: no ranking to compare.\n"),
        Some(a) => {
            let _ = write!(
                s,
                "\n**Open loop vs closed loop.** Model rows by open-loop ADE (best first): {}; by closed-loop \
                 score: {}. Kendall's τ = {:+.2} over {} pairs",
                a.open_order.join(", "),
                a.closed_order.join(", "),
                a.tau,
                a.pairs
            );
            if a.discordant.is_empty() {
                s.push_str(": the two protocols rank the rows alike.\n");
            } else {
                let open = a.discordant.iter().filter(|d| d.2).count();
                let _ = writeln!(
                    s,
                    "; {} pair(s) are ranked oppositely ({}), {} of them with overlapping closed-loop score \
                     intervals (not resolved by this many clips).",
                    a.discordant.len(),
                    a.discordant.iter().map(|d| format!("{} / {}", d.0, d.1)).collect::<Vec<_>>().join("; "),
                    open
                );
            }
        }
    }
    s
}
