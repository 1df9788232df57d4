//! "What the world knowledge is worth here": the two privileged reference planners — one network
//! told the ground-truth ego history, once alone and once with every other road user's observed
//! history, trained for None's Stage-0 budget, no camera — side by side, with None and
//! LWM0-only* for scale. Their gap on the interactive clips is the headroom a world model has on
//! this benchmark: the agent-aware planner must be at least [`TARGET`] better there, or knowing
//! the agents does not pay here, whatever a world model does.
//!
//! "≥ 20 % better" is ADE(agents) ≤ 0.8 · ADE(ego), i.e. the contrast ADE(agents) − 0.8 · ADE(ego)
//! ≤ 0: its paired bootstrap interval decides, with the report's rule (met when the interval lies
//! below 0, not met when above, inconclusive otherwise).
use std::fmt::Write as _;

use super::bootstrap::{self, Interval};
use super::{Results, Row, RowKind, Table1Row};

/// The relative interactive-ADE gain the agent-aware planner must reach.
pub const TARGET: f64 = 0.20;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Met,
    NotMet,
    Inconclusive,
    NotEvaluated,
}

impl Verdict {
    pub fn word(self) -> &'static str {
        match self {
            Verdict::Met => "met",
            Verdict::NotMet => "not met",
            Verdict::Inconclusive => "inconclusive",
            Verdict::NotEvaluated => "not evaluated",
        }
    }

    fn of(target: Option<&Interval>) -> Self {
        match target {
            None => Verdict::NotEvaluated,
            Some(t) if t.hi < 0.0 => Verdict::Met,
            Some(t) if t.lo > 0.0 => Verdict::NotMet,
            Some(_) => Verdict::Inconclusive,
        }
    }
}

/// The two privileged rows of one training budget and what separates them.
#[derive(Debug, Clone)]
pub struct Headroom<'a> {
    pub steps: u64,
    pub ego: &'a Row,
    pub agents: &'a Row,
    /// ADE(agents) − ADE(ego), paired: over all clips and over the interactive ones.
    pub gap: Option<Interval>,
    pub gap_interactive: Option<Interval>,
    /// 1 − ADE(agents) / ADE(ego) on the interactive clips (point estimate).
    pub relative_interactive: Option<f64>,
    /// ADE(agents) − (1 − TARGET) · ADE(ego) on the interactive clips.
    pub target: Option<Interval>,
    pub verdict: Verdict,
}

/// `row` restricted to its interactive clips (agent dependence above each evaluation's
/// threshold); members without the subset keep no clip.
pub fn interactive_row(row: &Row) -> Row {
    let members = row
        .members
        .iter()
        .map(|m| {
            let mut m = m.clone();
            let t = m.eval.interactive.as_ref().map(|i| i.threshold_m);
            m.eval.clips.retain(|c| matches!((t, c.agent_dependence), (Some(t), Some(d)) if d > t));
            m
        })
        .collect();
    Row { kind: row.kind.clone(), members }
}

fn has_clips(r: &Row) -> bool {
    r.members.iter().all(|m| !m.eval.clips.is_empty())
}

/// A row's mean ADE over all clips and over the interactive ones, with intervals.
fn ades(row: &Row) -> (Option<Interval>, Option<Interval>) {
    let i = interactive_row(row);
    (bootstrap::ade(row), if has_clips(&i) { bootstrap::ade(&i) } else { None })
}

/// One [`Headroom`] per training budget both privileged planners were trained for.
pub fn check(res: &Results) -> Vec<Headroom<'_>> {
    let find = |agents: bool, steps: u64| res.row(&RowKind::Privileged { agents, steps });
    let mut out = Vec::new();
    for r in &res.rows {
        let RowKind::Privileged { agents: false, steps } = r.kind else { continue };
        let Some(a) = find(true, steps) else { continue };
        let (ie, ia) = (interactive_row(r), interactive_row(a));
        let both = has_clips(&ie) && has_clips(&ia);
        let target =
            both.then(|| bootstrap::contrast(&[(&ia, 1.0), (&ie, -(1.0 - TARGET))], |c| c.ade, 0)).flatten();
        let relative =
            both.then(|| Some(1.0 - bootstrap::ade(&ia)?.estimate / bootstrap::ade(&ie)?.estimate)).flatten();
        out.push(Headroom {
            steps,
            ego: r,
            agents: a,
            gap: bootstrap::ade_difference(a, r),
            gap_interactive: both.then(|| bootstrap::ade_difference(&ia, &ie)).flatten(),
            relative_interactive: relative,
            verdict: Verdict::of(target.as_ref()),
            target,
        });
    }
    out
}

fn fmt(i: Option<Interval>) -> String {
    i.map(|i| i.fmt(3)).unwrap_or_else(|| "n/a".into())
}

fn fmt_signed(i: Option<&Interval>) -> String {
    i.map(|i| i.fmt_signed(3)).unwrap_or_else(|| "n/a".into())
}

impl Headroom<'_> {
    /// One line for the command's output.
    pub fn summary(&self) -> String {
        let (_, e) = ades(self.ego);
        let (_, a) = ades(self.agents);
        format!(
            "interactive ADE ego {} vs ego + agents {} ({} steps): {} better (target ≥ {:.0} %) — {}",
            fmt(e),
            fmt(a),
            self.steps,
            self.relative_interactive.map(|r| format!("{:.1} %", 100.0 * r)).unwrap_or_else(|| "n/a".into()),
            100.0 * TARGET,
            self.verdict.word()
        )
    }
}

/// The RESULTS.md section.
pub fn markdown(res: &Results) -> String {
    let hs = check(res);
    if hs.is_empty() {
        return "Not evaluated: no pair of privileged planners (`lcdrive train privileged --inputs \
                ego|ego-agents`, same training steps) was evaluated.\n"
            .into();
    }
    let mut s = String::from(
        "The same network (`model::privileged`: ego encoder, fusion MLPs, regression head) trained on the \
         ground truth with None's Stage-0 schedule (`[train.stage0]`) and no camera: once on the ego \
         history alone, once also on every other road user's observed history (the 1.0 s window of LWM₀, \
         every agent token attended, no two-token compressor). Their plans are deterministic. ∅ (None) \
         and LWM0-only* are there for scale: what the VLA reaches from the cameras, and with GT LWM₀.\n\n\
         | Planner | reads | training steps | seeds | ADE [95 %] | Interactive ADE [95 %] | Interactive clips |\n\
         |---|---|---|---|---|---|---|\n",
    );
    let seeds = |r: &Row| r.members.iter().map(|m| m.run_seed().to_string()).collect::<Vec<_>>().join(", ");
    let steps = |r: &Row| match r.kind {
        RowKind::Model { steps, .. } | RowKind::Privileged { steps, .. } => steps.to_string(),
        RowKind::Reference(_) => String::new(),
    };
    let clips = |r: &Row| super::interactive_counts(&r.members);
    let mut line = |name: &str, reads: &str, r: &Row| {
        let (o, i) = ades(r);
        let _ = writeln!(
            s,
            "| {name} | {reads} | {} | {} | {} | {} | {} |",
            steps(r),
            seeds(r),
            fmt(o),
            fmt(i),
            clips(r)
        );
    };
    let mut shown: Vec<RowKind> = Vec::new();
    for h in &hs {
        for (r, reads) in [(h.ego, "GT ego history"), (h.agents, "GT ego + agent history")] {
            if !shown.contains(&r.kind) {
                line(&r.kind.label(), reads, r);
                shown.push(r.kind.clone());
            }
        }
    }
    for (t, reads) in
        [(Table1Row::None, "cameras + ego history"), (Table1Row::Lwm0Star, "cameras + ego history + GT LWM₀")]
    {
        if let Some(r) = res.table1(t) {
            line(t.short(), reads, r);
        }
    }
    s.push('\n');
    for h in &hs {
        let _ = writeln!(
            s,
            "At {} training steps, ADE(ego + agents) − ADE(ego), paired over seeds and clips: {} m over all \
             clips, {} m over the interactive ones; the agent-aware planner is {} better on the interactive \
             clips. Target ≥ {:.0} %: **{}** (ADE(ego + agents) − {:.1} · ADE(ego) on the interactive clips: \
             {} m).",
            h.steps,
            fmt_signed(h.gap.as_ref()),
            fmt_signed(h.gap_interactive.as_ref()),
            h.relative_interactive.map(|r| format!("{:.1} %", 100.0 * r)).unwrap_or_else(|| "n/a".into()),
            100.0 * TARGET,
            h.verdict.word(),
            1.0 - TARGET,
            fmt_signed(h.target.as_ref())
        );
        if matches!(h.verdict, Verdict::NotMet | Verdict::Inconclusive) {
            s.push_str(
                "Knowing the agents' history is not clearly worth the target on the clips whose expert depends \
                 on them: at this training budget, on this benchmark, a world model has too little to win.\n",
            );
        }
    }
    s.push('\n');
    s.push_str(&lwm0_check_markdown(res));
    s
}

/// The gain LWM0-only* must show over None on the interactive clips, per training seed.
pub const LWM0_TARGET: f64 = 0.10;
/// ... by more than this many bootstrap standard errors of the paired difference.
pub const LWM0_SE: f64 = 3.0;

/// LWM0-only* (GT LWM₀) against None at the same training steps, on one seed's interactive clips.
#[derive(Debug, Clone)]
pub struct Lwm0Check {
    pub seed: u64,
    pub steps: u64,
    /// ADE(LWM0-only*) − ADE(None), paired over the interactive clips.
    pub diff: Interval,
    /// 1 − ADE(LWM0-only*) / ADE(None).
    pub relative: f64,
    /// The difference in bootstrap standard errors ((hi − lo) / 3.92 for a 95 % interval).
    pub z: f64,
    pub met: bool,
}

fn steps_of(r: &Row) -> Option<u64> {
    match r.kind {
        RowKind::Model { steps, .. } => Some(steps),
        _ => None,
    }
}

/// One [`Lwm0Check`] per seed and budget that both None and LWM0-only* were evaluated for at
/// equal steps: Stage 0's, then the matched-budget pair (Stage 0 + Stage 1 steps) where trained.
pub fn lwm0_check(res: &Results) -> Vec<Lwm0Check> {
    let mut out = Vec::new();
    for (none, star) in
        [(Table1Row::None, Table1Row::Lwm0Star), (Table1Row::NoneMatched, Table1Row::Lwm0StarMatched)]
    {
        if let (Some(none), Some(star)) = (res.table1(none), res.table1(star)) {
            out.extend(lwm0_check_pair(none, star));
        }
    }
    out
}

fn lwm0_check_pair(none: &Row, star: &Row) -> Vec<Lwm0Check> {
    if steps_of(none) != steps_of(star) {
        return vec![];
    }
    let (none, star) = (interactive_row(none), interactive_row(star));
    let mut out = Vec::new();
    for m in &none.members {
        let seed = m.run_seed();
        let pick = |r: &Row| Row {
            kind: r.kind.clone(),
            members: r.members.iter().filter(|x| x.run_seed() == seed).cloned().collect(),
        };
        let (n, l) = (pick(&none), pick(&star));
        if l.members.is_empty() || !has_clips(&n) || !has_clips(&l) {
            continue;
        }
        let (Some(diff), Some(an), Some(al)) =
            (bootstrap::ade_difference(&l, &n), bootstrap::ade(&n), bootstrap::ade(&l))
        else {
            continue;
        };
        let se = (diff.hi - diff.lo) / 3.92;
        // A difference the same on every clip has no spread: it is beyond any number of errors.
        let z = if se > 0.0 {
            -diff.estimate / se
        } else if diff.estimate < 0.0 {
            f64::INFINITY
        } else {
            0.0
        };
        let relative = 1.0 - al.estimate / an.estimate;
        out.push(Lwm0Check {
            seed,
            steps: steps_of(&n).unwrap_or(0),
            diff,
            relative,
            z,
            met: relative >= LWM0_TARGET && z > LWM0_SE,
        });
    }
    out
}

fn lwm0_check_markdown(res: &Results) -> String {
    let cs = lwm0_check(res);
    if cs.is_empty() {
        return "LWM0-only* vs None: not evaluated (both rows, at equal training steps and a common seed, are \
                needed).\n"
            .into();
    }
    let mut s = format!(
        "**Does GT LWM₀ help the VLA?** LWM0-only* against None, same training steps (Stage 0's, and the \
         matched-budget pair), per training seed, on the interactive clips (target: ≥ {:.0} % lower ADE and a paired difference beyond {:.0} bootstrap \
         standard errors):\n\n| seed | steps | ADE(LWM0-only*) − ADE(None) [95 %] | gain | z | target |\n|---|---|---|---|---|---|\n",
        100.0 * LWM0_TARGET,
        LWM0_SE
    );
    for c in &cs {
        let _ = writeln!(
            s,
            "| {} | {} | {} m | {:.1} % | {:.1} | {} |",
            c.seed,
            c.steps,
            c.diff.fmt_signed(3),
            100.0 * c.relative,
            c.z,
            if c.met { "met" } else { "not met" }
        );
    }
    s
}
