//! "Does the action use the reasoning?": a latent row evaluated again under each usage ablation
//! (`eval --ablate`, [`Ablation`]) — the same seeds, clips and draws, only what the final action
//! reads rewritten — against the row with its own reasoning. A row that reads a part of its
//! reasoning loses ADE when that part is taken away: the paired interval of ADE(ablated) −
//! ADE(own) lies above 0. Beside it, the row's final action against its own proposals (App. B's
//! Final-Action Quality − Reasoning Quality over the first H steps): reasoning the action can
//! exploit lets the action beat what it proposed.
use std::fmt::Write as _;

use super::bootstrap::{self, Interval};
use super::{Results, Row, RowKind, Table1Row};
use crate::eval::model::Ablation;

/// What a paired interval says about a difference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reads {
    /// The ablation costs ADE (interval above 0): the action reads what it took away.
    Yes,
    /// The ablation helps (interval below 0).
    Better,
    /// The interval contains 0.
    Unclear,
}

impl Reads {
    fn of(d: &Interval) -> Self {
        if d.lo > 0.0 {
            Reads::Yes
        } else if d.hi < 0.0 {
            Reads::Better
        } else {
            Reads::Unclear
        }
    }

    pub fn word(self) -> &'static str {
        match self {
            Reads::Yes => "costs ADE: the action reads it",
            Reads::Better => "helps",
            Reads::Unclear => "no clear difference",
        }
    }
}

/// One ablation of a row.
#[derive(Debug, Clone)]
pub struct Ablated<'a> {
    pub ablation: Ablation,
    pub row: &'a Row,
    /// ADE(ablated) − ADE(own reasoning), paired over seeds and clips.
    pub diff: Option<Interval>,
}

/// A latent row with its ablations.
#[derive(Debug, Clone)]
pub struct Usage<'a> {
    pub name: String,
    pub own: &'a Row,
    pub ablated: Vec<Ablated<'a>>,
    /// Final-Action Quality − Reasoning Quality (m), over the row's clips: below 0 when the final
    /// action beats its own proposals.
    pub over_proposals: Option<Interval>,
    /// The row is one of Table 1's.
    pub t1: bool,
}

fn over_proposals(row: &Row) -> Option<Interval> {
    if row.members.iter().any(|m| m.eval.clips.iter().any(|c| c.reasoning.is_none())) {
        return None;
    }
    let gap = |c: &crate::eval::ClipMetrics| c.reasoning.map_or(f64::NAN, |r| r.final_action - r.quality);
    bootstrap::contrast(&[(row, 1.0)], gap, 0)
}

/// Every unablated row with at least one ablated evaluation, Table 1's rows first.
pub fn check(res: &Results) -> Vec<Usage<'_>> {
    let mut out = Vec::new();
    for own in &res.rows {
        let RowKind::Model { variant, rl, gt_lwm, k, b, steps, ablation: None } = own.kind else { continue };
        let ablated: Vec<Ablated> = Ablation::ALL
            .iter()
            .filter_map(|&a| {
                let row = res.row(&RowKind::Model { variant, rl, gt_lwm, k, b, steps, ablation: Some(a) })?;
                Some(Ablated { ablation: a, row, diff: bootstrap::ade_difference(row, own) })
            })
            .collect();
        if ablated.is_empty() {
            continue;
        }
        let t1 = Table1Row::ALL.iter().find(|t| res.table1(**t).is_some_and(|r| r.kind == own.kind));
        let name = t1.map_or_else(|| own.kind.label(), |t| t.short().to_string());
        out.push(Usage { name, own, ablated, over_proposals: over_proposals(own), t1: t1.is_some() });
    }
    out.sort_by_key(|u| !u.t1);
    out
}

fn fmt(i: Option<&Interval>, signed: bool) -> String {
    match i {
        Some(i) if signed => i.fmt_signed(3),
        Some(i) => i.fmt(3),
        None => "n/a".into(),
    }
}

fn seeds(r: &Row) -> String {
    r.members.iter().map(|m| m.run_seed().to_string()).collect::<Vec<_>>().join(", ")
}

impl Usage<'_> {
    /// One line per ablation for the command's output.
    pub fn summary(&self) -> Vec<String> {
        self.ablated
            .iter()
            .map(|a| {
                let verdict = a.diff.as_ref().map_or("not evaluated", |d| Reads::of(d).word());
                format!("{} {}: {} m — {verdict}", self.name, a.ablation.name(), fmt(a.diff.as_ref(), true))
            })
            .collect()
    }
}

/// The RESULTS.md section.
pub fn markdown(res: &Results) -> String {
    let us = check(res);
    if us.is_empty() {
        return "Not evaluated: no latent row was evaluated under a usage ablation (`lcdrive eval --ablate \
                other-clip-lwm|lwm0|swap-proposals|teacher-proposals`, `reproduce.usage_ablations`).\n"
            .into();
    }
    let mut s = String::from(
        "Each ablation evaluates the row again on the same clips with the same draws: the reasoning is \
         sampled as usual, then the final action reads it rewritten (docs/reasoning.md). ΔADE = ADE(ablated) \
         − ADE(own reasoning), 95 % paired bootstrap over seeds and clips; a row that reads what an ablation \
         takes away loses ADE under it (interval above 0).\n",
    );
    for u in &us {
        let own = bootstrap::ade(u.own);
        let _ = write!(
            s,
            "\n**{}** (seeds {}, {} clips per seed):\n\n| The final action reads | ADE [95 %] | ΔADE [95 %] | \
             verdict |\n|---|---|---|---|\n| its own reasoning | {} | – | – |\n",
            u.name,
            seeds(u.own),
            u.own.members.first().map_or(0, |m| m.eval.clips.len()),
            fmt(own.as_ref(), false)
        );
        for a in &u.ablated {
            let verdict = a.diff.as_ref().map_or("n/a", |d| Reads::of(d).word());
            let _ = writeln!(
                s,
                "| {} (`{}`) | {} | {} | {verdict} |",
                a.ablation.describe(),
                a.ablation.name(),
                fmt(bootstrap::ade(a.row).as_ref(), false),
                fmt(a.diff.as_ref(), true)
            );
        }
        if let Some(g) = &u.over_proposals {
            let verdict = if g.hi < 0.0 {
                "the final action beats its proposals"
            } else if g.lo > 0.0 {
                "the final action is worse than its proposals"
            } else {
                "no clear difference between the final action and its proposals"
            };
            let _ = writeln!(
                s,
                "\nFinal-Action Quality − Reasoning Quality (App. B, ADE over the first H steps): {} m — {verdict}.",
                g.fmt_signed(3)
            );
        }
    }
    s
}
