//! The closed-loop section: every `lcdrive sim` result (closed_loop.json) beside the open-loop
//! row of the same run, whether the two protocols rank the model rows alike, and how the
//! reference drivers' order compares with NAVSIM's published one.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Deserialize;

use super::bootstrap::{self, Interval};
use super::input::{ModelInfo, PrivilegedInfo};
use super::{Results, RowKind, Table1Row};
use crate::eval::closed_loop::metrics::Summary;
use crate::eval::closed_loop::{ego_words, ClosedLoopEval, SimPlanner};

/// NAVSIM's published navtest PDMS (v1, ×100) of the reference drivers (NAVSIM paper, arXiv
/// 2406.15349): constant velocity, the ego-status MLP, the human log.
pub const NAVTEST_CONSTANT_VELOCITY: f64 = 20.6;
pub const NAVTEST_EGO_STATUS_MLP: f64 = 65.6;
pub const NAVTEST_HUMAN: f64 = 94.8;

/// The fields of closed_loop.json the report reads.
#[derive(Deserialize)]
struct SimFile {
    #[serde(default)]
    model: Option<ModelInfo>,
    #[serde(default)]
    privileged: Option<PrivilegedInfo>,
    #[serde(default)]
    split: String,
    #[serde(flatten)]
    eval: ClosedLoopEval,
}

/// What a driver is, for the comparison with NAVSIM's reference rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    Expert,
    LogReplay,
    ConstantVelocity,
    /// The privileged planner on the ego history alone: NAVSIM's ego-status MLP.
    EgoStatusMlp,
    /// Another reference driver (the privileged planner that also reads the agents).
    Reference,
    Model,
}

/// One driver's closed-loop evaluation, labelled as in Table 1.
pub struct Driven {
    pub file: PathBuf,
    pub label: String,
    pub role: Role,
    /// Open-loop ADE of the same run, LWM source and seed, where it was evaluated.
    pub open_loop_ade: Option<f64>,
    /// PDMS (v1) and EPDMS (v2): means over clips with their 95 % bootstrap intervals.
    pub pdms: Interval,
    pub epdms: Interval,
    pub split: String,
    pub eval: ClosedLoopEval,
}

impl Driven {
    /// A trained model (the rows whose rankings are compared), not a reference driver.
    pub fn model(&self) -> bool {
        self.role == Role::Model
    }
}

fn reference_label(planner: &str) -> (String, Role) {
    match planner {
        p if p == SimPlanner::Expert.name() => ("expert (reactive)".into(), Role::Expert),
        p if p == SimPlanner::GtReplay.name() => ("gt-replay (log, non-reactive)".into(), Role::LogReplay),
        p if p == SimPlanner::ConstantVelocity.name() => (p.to_string(), Role::ConstantVelocity),
        p => (p.to_string(), Role::Reference),
    }
}

/// Read `files` and label each against the open-loop rows of `res`; references first, then the
/// models in Table 1's order.
pub fn read(files: &[PathBuf], res: &Results) -> Result<Vec<Driven>> {
    let mut out = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        let sf: SimFile = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a closed_loop.json of this version", f.display()))?;
        let interval = |key: fn(&crate::eval::closed_loop::metrics::Scores) -> f64| {
            let v: Vec<f64> = sf.eval.clips.iter().map(|c| key(&c.scores)).collect();
            bootstrap::mean(&v, sf.eval.seed).with_context(|| format!("{}: no clips", f.display()))
        };
        let (pdms, epdms) = (interval(|s| s.pdms)?, interval(|s| s.epdms)?);
        let (label, role, open_loop_ade, order) = match (&sf.model, &sf.privileged) {
            (None, Some(p)) => {
                let kind = RowKind::Privileged { agents: p.inputs.agents(), steps: p.step };
                let ade = res.row(&kind).and_then(|r| {
                    r.members
                        .iter()
                        .find(|m| m.privileged.as_ref().is_some_and(|q| q.run == p.run))
                        .map(|m| m.eval.overall.ade)
                });
                if p.inputs.agents() {
                    (format!("privileged ({})", p.inputs.describe()), Role::Reference, ade, 4)
                } else {
                    (
                        format!("ego-status MLP (privileged, {})", p.inputs.describe()),
                        Role::EgoStatusMlp,
                        ade,
                        3,
                    )
                }
            }
            (None, None) => {
                let ade = res
                    .row(&RowKind::Reference(sf.eval.planner.clone()))
                    .and_then(|r| r.members.first())
                    .map(|m| m.eval.overall.ade);
                let (label, role) = reference_label(&sf.eval.planner);
                let order = role as usize;
                (label, role, ade, order)
            }
            (Some(mi), _) => {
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
                    Some((label, ade, i)) => (label, Role::Model, Some(ade), 10 + i),
                    None => (
                        format!("{} ({})", mi.variant.name(), mi.run.display()),
                        Role::Model,
                        None,
                        usize::MAX,
                    ),
                }
            }
        };
        out.push((
            order,
            Driven {
                file: f.clone(),
                label,
                role,
                open_loop_ade,
                pdms,
                epdms,
                split: sf.split,
                eval: sf.eval,
            },
        ));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.label.cmp(&b.1.label)));
    Ok(out.into_iter().map(|x| x.1).collect())
}

/// Which closed-loop score a comparison ranks by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    V1,
    V2,
}

impl Version {
    pub fn name(self) -> &'static str {
        match self {
            Version::V1 => "PDMS (v1)",
            Version::V2 => "EPDMS (v2)",
        }
    }

    fn of(self, d: &Driven) -> &Interval {
        match self {
            Version::V1 => &d.pdms,
            Version::V2 => &d.epdms,
        }
    }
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

fn overlap(a: &Interval, b: &Interval) -> bool {
    a.lo <= b.hi && b.lo <= a.hi
}

pub fn agreement(rows: &[Driven], version: Version) -> Option<Agreement> {
    let m: Vec<(&Driven, f64)> =
        rows.iter().filter(|r| r.model()).filter_map(|r| Some((r, r.open_loop_ade?))).collect();
    if m.len() < 2 {
        return None;
    }
    let score = |d: &Driven| version.of(d).estimate;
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
            let closed = score(b.0).total_cmp(&score(a.0));
            if open.is_eq() || closed.is_eq() {
                continue;
            }
            pairs += 1;
            if open == closed {
                concordant += 1;
            } else {
                let o = overlap(version.of(a.0), version.of(b.0));
                discordant.push((a.0.label.clone(), b.0.label.clone(), o));
            }
        }
    }
    let tau = if pairs == 0 { 0.0 } else { (concordant as f64 - discordant.len() as f64) / pairs as f64 };
    Some(Agreement {
        open_order: order(&|x| x.1),
        closed_order: order(&|x| -score(x.0)),
        pairs,
        discordant,
        tau,
    })
}

fn row_cells(m: &Summary) -> String {
    format!(
        "{:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2}",
        m.nc,
        m.dac,
        m.ddc,
        m.tlc,
        m.ep,
        m.ttc,
        m.lk,
        m.comfort,
        m.hc,
        m.ec,
        m.at_fault_collision,
        m.offroad,
        m.red_light,
        m.filtered,
        m.ade_to_expert
    )
}

/// Mean of `key` over the clips of `d` whose ids are in `ids`.
fn mean_over(d: &Driven, ids: &[&str], key: fn(&crate::eval::closed_loop::metrics::Scores) -> f64) -> f64 {
    let v: Vec<f64> =
        d.eval.clips.iter().filter(|c| ids.contains(&c.id.as_str())).map(|c| key(&c.scores)).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The paragraph on how the reference drivers (and where the model rows fall) order against
/// NAVSIM's navtest figures, from this run's numbers.
fn navsim_ordering(rows: &[Driven]) -> String {
    let find = |r: Role| rows.iter().find(|d| d.role == r);
    let mut s = format!(
        "\n**Against NAVSIM's published ordering.** On navtest (NAVSIM paper, arXiv 2406.15349, PDMS v1 × 100) \
         constant velocity scores {NAVTEST_CONSTANT_VELOCITY}, the ego-status MLP {NAVTEST_EGO_STATUS_MLP} and the \
         human log {NAVTEST_HUMAN}: human > ego-status MLP > constant velocity."
    );
    let (Some(cv), Some(mlp)) = (find(Role::ConstantVelocity), find(Role::EgoStatusMlp)) else {
        let missing: Vec<&str> =
            [(Role::ConstantVelocity, "constant velocity"), (Role::EgoStatusMlp, "the ego-status MLP")]
                .iter()
                .filter(|(r, _)| find(*r).is_none())
                .map(|x| x.1)
                .collect();
        let _ = writeln!(s, " Not compared here: {} was not driven closed loop.", missing.join(" and "));
        return s;
    };
    let pct = |i: &Interval| format!("{:.1} [{:.1}, {:.1}]", 100.0 * i.estimate, 100.0 * i.lo, 100.0 * i.hi);
    s.push_str(" Here (PDMS v1 × 100, 95 % intervals) ");
    if let Some(e) = find(Role::Expert) {
        let _ = write!(s, "the expert, who recorded the clips, scores {}, ", pct(&e.pdms));
    }
    let _ = write!(s, "the ego-status MLP {} and constant velocity {}", pct(&mlp.pdms), pct(&cv.pdms));
    for v in [Version::V1, Version::V2] {
        let (a, b) = (v.of(mlp), v.of(cv));
        let verdict = match (a.estimate > b.estimate, overlap(a, b)) {
            (true, false) => "the ego-status MLP ranks above constant velocity, as on navtest, with intervals apart",
            (true, true) => "the ego-status MLP ranks above constant velocity, as on navtest, but their intervals overlap",
            (false, false) => "constant velocity ranks above the ego-status MLP, against navtest, with intervals apart",
            (false, true) => "constant velocity ranks above the ego-status MLP, against navtest, their intervals overlapping",
        };
        let _ = write!(
            s,
            "; by {}: {verdict} (MLP {:.3}, constant velocity {:.3})",
            v.name(),
            a.estimate,
            b.estimate
        );
    }
    s.push('.');
    // Why they differ: the sub-scores, and the clips navtest would not hold.
    let sub = |m: &Summary| [("NC", m.nc), ("DAC", m.dac), ("EP", m.ep), ("TTC", m.ttc), ("C", m.comfort)];
    let (sm, sc) = (sub(&mlp.eval.overall), sub(&cv.eval.overall));
    let ahead: Vec<String> = sm
        .iter()
        .zip(&sc)
        .filter(|(a, b)| b.1 > a.1 + 1e-9)
        .map(|(a, b)| format!("{} {:.3} vs {:.3}", a.0, b.1, a.1))
        .collect();
    let behind: Vec<String> = sm
        .iter()
        .zip(&sc)
        .filter(|(a, b)| a.1 > b.1 + 1e-9)
        .map(|(a, b)| format!("{} {:.3} vs {:.3}", a.0, a.1, b.1))
        .collect();
    let _ = write!(
        s,
        " Constant velocity is ahead on {}; the ego-status MLP on {}.",
        if ahead.is_empty() { "no v1 sub-score".to_string() } else { ahead.join(", ") },
        if behind.is_empty() { "none".to_string() } else { behind.join(", ") }
    );
    let easy: Vec<&str> =
        cv.eval.clips.iter().filter(|c| c.scores.pdms >= 0.9).map(|c| c.id.as_str()).collect();
    let hard: Vec<&str> =
        cv.eval.clips.iter().filter(|c| c.scores.pdms < 0.9).map(|c| c.id.as_str()).collect();
    let n = cv.eval.clips.len();
    let _ = write!(
        s,
        " navtest leaves out scenes that constant velocity already drives well (NAVSIM paper); this split keeps \
         them: constant velocity scores PDMS ≥ 0.9 on {} of {n} clips ({:.0} %)",
        easy.len(),
        100.0 * easy.len() as f64 / n.max(1) as f64
    );
    if hard.is_empty() {
        s.push_str(".\n");
    } else {
        let (m1, c1) = (mean_over(mlp, &hard, |x| x.pdms), mean_over(cv, &hard, |x| x.pdms));
        let _ = writeln!(
            s,
            "; on the other {} clips the ego-status MLP scores {:.3} and constant velocity {:.3} (PDMS v1).",
            hard.len(),
            m1,
            c1
        );
    }
    // The model rows against the two anchors.
    let models: Vec<&Driven> = rows.iter().filter(|d| d.model()).collect();
    if !models.is_empty() {
        let (hi, lo) = if mlp.pdms.estimate >= cv.pdms.estimate { (mlp, cv) } else { (cv, mlp) };
        let place = |pred: &dyn Fn(f64) -> bool| {
            let v: Vec<&str> =
                models.iter().filter(|d| pred(d.pdms.estimate)).map(|d| d.label.as_str()).collect();
            if v.is_empty() {
                "none".to_string()
            } else {
                v.join(", ")
            }
        };
        let _ = writeln!(
            s,
            "\nModel rows by PDMS (v1) against the two: above {}: {}; between: {}; below {}: {}.",
            hi.label,
            place(&|x| x > hi.pdms.estimate),
            place(&|x| x <= hi.pdms.estimate && x >= lo.pdms.estimate),
            lo.label,
            place(&|x| x < lo.pdms.estimate)
        );
    }
    s
}

/// The section's Markdown (empty input: a line saying no closed-loop run was given).
pub fn markdown(rows: &[Driven], root: &Path) -> String {
    let Some(first) = rows.first() else {
        return "No closed-loop evaluation was given (`lcdrive sim`; `reproduce.closed_loop`).\n".into();
    };
    let e = &first.eval;
    let mut s = format!(
        "Every driver starts from each `{}` clip's rebuilt t0 state and drives {:.1} s, replanning at {} Hz \
         on what it sees (cameras and ego history; LWM_0 from the observed past for LWM0-only*; the privileged \
         planners read the ground-truth history and no camera), the ego {}, and the agents react to it as to each \
         other (first training seed). Two scores, both with a 95 % bootstrap interval over clips: **PDMS (NAVSIM \
         v1)** = NC · DAC · (5·EP + 5·TTC + 2·C) / 12 and **EPDMS (NAVSIM v2)** = NC · DAC · DDC · TLC · (5·EP + \
         5·TTC + 2·LK + 2·HC + 2·EC) / 16 with the human filter (a penalty the expert incurs on the same clip is \
         not counted; \"Filtered\": % of clips where that happened); the sub-scores are unfiltered means, rates \
         in % of clips, EP against the better of the driver and the expert (docs/closed-loop.md); the last \
         columns are the mean distance to the expert's closed-loop positions and the open-loop ADE.\n\n",
        first.split,
        e.horizon_s,
        e.replan_hz,
        ego_words(e.ego)
    );
    let other: Vec<&str> = rows.iter().filter(|r| r.eval.ego != e.ego).map(|r| r.label.as_str()).collect();
    if !other.is_empty() {
        let _ = writeln!(
            s,
            "**Not comparable:** {} moved the ego otherwise ({}).\n",
            other.join(", "),
            ego_words(rows.iter().find(|r| r.eval.ego != e.ego).expect("one differs").eval.ego)
        );
    }
    s.push_str(
        "| Driver | PDMS (v1) ↑ | EPDMS (v2) ↑ | Interactive PDMS / EPDMS ↑ | NC ↑ | DAC ↑ | DDC ↑ | TLC ↑ | EP ↑ | TTC ↑ | LK ↑ | C ↑ | HC ↑ | EC ↑ | At-fault coll ↓ | Off-road ↓ | Red light ↓ | Filtered | Dist. to expert (m) | Open-loop ADE |\n",
    );
    s.push_str(&format!("|{}\n", "---|".repeat(20)));
    for r in rows {
        let i = &r.eval.interactive.summary;
        let inter = if i.clips == 0 {
            "–".to_string()
        } else {
            format!("{:.3} / {:.3} ({})", i.pdms, i.epdms, i.clips)
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {inter} | {} | {} |",
            r.label,
            r.pdms.fmt(3),
            r.epdms.fmt(3),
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
    // Per scenario: both scores of each driver.
    let _ = write!(s, "PDMS (v1) / EPDMS (v2) by scenario:\n\n| Scenario (clips) |");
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
                v.map(|p| format!("{:.3} / {:.3}", p.summary.pdms, p.summary.epdms))
                    .unwrap_or_else(|| "–".into())
            );
        }
        s.push('\n');
    }
    for v in [Version::V1, Version::V2] {
        match agreement(rows, v) {
            None => {
                s.push_str("\nFewer than two model rows were driven: no ranking to compare.\n");
                break;
            }
            Some(a) => {
                let _ = write!(
                    s,
                    "\n**Open loop vs closed loop, {}.** Model rows by open-loop ADE (best first): {}; by {}: {}. \
                     Kendall's τ = {:+.2} over {} pairs",
                    v.name(),
                    a.open_order.join(", "),
                    v.name(),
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
                        "; {} pair(s) are ranked oppositely ({}), {} of them with overlapping closed-loop \
                         intervals (not resolved by this many clips).",
                        a.discordant.len(),
                        a.discordant
                            .iter()
                            .map(|d| format!("{} / {}", d.0, d.1))
                            .collect::<Vec<_>>()
                            .join("; "),
                        open
                    );
                }
            }
        }
    }
    s.push_str(&navsim_ordering(rows));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ClosedLoopConfig;
    use crate::eval::closed_loop::metrics::Scores;
    use crate::eval::closed_loop::ClipRun;

    fn run(id: usize, pdms: f64, ep: f64) -> ClipRun {
        let scores = Scores {
            nc: 1.0,
            dac: 1.0,
            ddc: 1.0,
            tlc: 1.0,
            ep,
            ttc: 1.0,
            lk: 1.0,
            comfort: 1.0,
            hc: 1.0,
            ec: 1.0,
            pdms,
            epdms: pdms,
            filtered: vec![],
            collisions: vec![],
            offroad_steps: 0,
            red_light_step: None,
            ttc_step: None,
            oncoming_m: 0.0,
            off_centre_s: 0.0,
            comfort_peaks: Default::default(),
            history_comfort_peaks: Default::default(),
            progress_m: 0.0,
            expert_progress_m: 0.0,
            ade_to_expert: 0.0,
        };
        ClipRun {
            index: id,
            id: format!("test-{id:06}"),
            scenario: "General Driving".into(),
            agent_dependence: None,
            scores,
            track_error_m: 0.0,
            track_residual_m: 0.0,
            ego: serde_json::json!([]),
            replans: vec![],
            snapshots: vec![],
            agents: vec![],
        }
    }

    fn driven(label: &str, role: Role, pdms: &[f64], ep: f64) -> Driven {
        let rows = pdms.iter().enumerate().map(|(i, &p)| run(i, p, ep)).collect();
        let eval = ClosedLoopEval::from_rows(label.into(), 0, &ClosedLoopConfig::default(), 1.0, rows);
        let mean = |k: fn(&Scores) -> f64| {
            bootstrap::mean(&eval.clips.iter().map(|c| k(&c.scores)).collect::<Vec<_>>(), 0).unwrap()
        };
        Driven {
            file: PathBuf::from(format!("{label}.json")),
            label: label.into(),
            role,
            open_loop_ade: None,
            pdms: mean(|s| s.pdms),
            epdms: mean(|s| s.epdms),
            split: "test".into(),
            eval,
        }
    }

    /// The NAVSIM paragraph is written from the rows' numbers: the verdict, the sub-scores that
    /// separate the two anchors, the clips constant velocity already drives well, and where the
    /// model rows fall all follow the data.
    #[test]
    fn the_navsim_ordering_paragraph_follows_the_numbers() {
        let cv_wins = [
            driven("constant-velocity", Role::ConstantVelocity, &[1.0, 1.0, 0.95, 0.9, 0.3, 0.4], 1.0),
            driven(
                "ego-status MLP (privileged, ego)",
                Role::EgoStatusMlp,
                &[0.5, 0.6, 0.5, 0.6, 0.2, 0.1],
                0.8,
            ),
            driven("LCDrive", Role::Model, &[0.7, 0.7, 0.7, 0.7, 0.7, 0.7], 0.9),
        ];
        let md = navsim_ordering(&cv_wins);
        assert!(
            md.contains("by PDMS (v1): constant velocity ranks above the ego-status MLP, against navtest"),
            "{md}"
        );
        assert!(md.contains("Constant velocity is ahead on EP 1.000 vs 0.800"), "{md}");
        assert!(md.contains("PDMS ≥ 0.9 on 4 of 6 clips (67 %)"), "{md}");
        assert!(
            md.contains("on the other 2 clips the ego-status MLP scores 0.150 and constant velocity 0.350"),
            "{md}"
        );
        assert!(md.contains("between: LCDrive"), "{md}");
        let mlp_wins = [
            driven("constant-velocity", Role::ConstantVelocity, &[0.2, 0.3, 0.2, 0.1], 0.5),
            driven("ego-status MLP (privileged, ego)", Role::EgoStatusMlp, &[0.9, 0.95, 0.9, 0.8], 1.0),
            driven("LCDrive", Role::Model, &[0.99, 0.99, 0.99, 0.99], 1.0),
        ];
        let md = navsim_ordering(&mlp_wins);
        assert!(
            md.contains(
                "the ego-status MLP ranks above constant velocity, as on navtest, with intervals apart"
            ),
            "{md}"
        );
        assert!(md.contains("Constant velocity is ahead on no v1 sub-score"), "{md}");
        assert!(md.contains("above ego-status MLP (privileged, ego): LCDrive"), "{md}");
        // Without the anchors there is no comparison, and it says which is missing.
        let md = navsim_ordering(&mlp_wins[..1]);
        assert!(md.contains("Not compared here: the ego-status MLP was not driven closed loop."), "{md}");
    }
}
