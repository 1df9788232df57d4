//! The paper's qualitative findings, each checked against the merged rows: it holds, does not
//! hold, or cannot be evaluated (and why), with the figures that decide it.
use std::fmt::Write as _;

use super::bootstrap::{self, Interval};
use super::{reasoning_tokens, Results, Row, RowKind, Table1Row};

/// A claim about a difference holds when the 95 % interval of the difference excludes 0 in the
/// claimed direction, fails when it excludes 0 in the other, and is inconclusive otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Holds,
    Fails,
    Inconclusive,
    NotEvaluated,
}

impl Verdict {
    pub fn word(self) -> &'static str {
        match self {
            Verdict::Holds => "holds",
            Verdict::Fails => "fails",
            Verdict::Inconclusive => "inconclusive",
            Verdict::NotEvaluated => "not evaluated",
        }
    }

    /// The verdict on "the difference `d` is negative".
    fn negative(d: &Interval) -> Self {
        if d.hi < 0.0 {
            Verdict::Holds
        } else if d.lo > 0.0 {
            Verdict::Fails
        } else {
            Verdict::Inconclusive
        }
    }

    /// The verdict on "`d` is positive".
    fn positive(d: &Interval) -> Self {
        Self::negative(&Interval { estimate: -d.estimate, lo: -d.hi, hi: -d.lo })
    }

    /// The verdict on "the two are on par": the difference's interval lies inside ±`band`
    /// (holds), outside it (fails), or straddles its edge (inconclusive).
    fn on_par(d: &Interval, band: f64) -> Self {
        if d.lo > -band && d.hi < band {
            Verdict::Holds
        } else if d.lo >= band || d.hi <= -band {
            Verdict::Fails
        } else {
            Verdict::Inconclusive
        }
    }

    /// The verdict on "no gain": the gain (a negative difference) is smaller than `band` for
    /// certain (holds), larger for certain (fails), or either (inconclusive).
    fn no_gain(d: &Interval, band: f64) -> Self {
        if d.lo > -band {
            Verdict::Holds
        } else if d.hi <= -band {
            Verdict::Fails
        } else {
            Verdict::Inconclusive
        }
    }

    /// Several differences claimed together: all hold → holds, any fails → fails.
    fn all(vs: impl IntoIterator<Item = Verdict>) -> Self {
        let vs: Vec<Verdict> = vs.into_iter().collect();
        if vs.contains(&Verdict::Fails) {
            Verdict::Fails
        } else if !vs.is_empty() && vs.iter().all(|v| *v == Verdict::Holds) {
            Verdict::Holds
        } else {
            Verdict::Inconclusive
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Claim {
    pub claim: &'static str,
    /// Where the paper states it, with its numbers.
    pub paper: &'static str,
    pub verdict: Verdict,
    /// The measured numbers behind the verdict.
    pub evidence: String,
}

fn missing(res: &Results, rows: &[Table1Row]) -> Option<String> {
    let m: Vec<&str> = rows.iter().filter(|r| res.table1(**r).is_none()).map(|r| r.short()).collect();
    (!m.is_empty()).then(|| format!("rows not evaluated: {}", m.join(", ")))
}

fn not_evaluated(claim: &'static str, paper: &'static str, why: impl Into<String>) -> Claim {
    Claim { claim, paper, verdict: Verdict::NotEvaluated, evidence: why.into() }
}

/// The row's training budget (optimiser steps along its chain of runs).
fn steps(row: &Row) -> u64 {
    match row.kind {
        RowKind::Model { steps, .. } | RowKind::Privileged { steps, .. } => steps,
        RowKind::Reference(_) => 0,
    }
}

/// The baseline a claim compares against: the matched-budget row where it was trained.
fn baseline(res: &Results, matched: Table1Row, plain: Table1Row) -> Table1Row {
    if res.table1(matched).is_some() {
        matched
    } else {
        plain
    }
}

fn row_ade(row: &Row) -> String {
    bootstrap::ade(row).map(|i| i.fmt(3)).unwrap_or_else(|| "n/a".into())
}

/// "`a` has the lower ADE", from the paired interval of ADE(a) − ADE(b).
fn less(res: &Results, a: Table1Row, b: Table1Row, claim: &'static str, paper: &'static str) -> Claim {
    let (Some(x), Some(y)) = (res.table1(a), res.table1(b)) else {
        return not_evaluated(claim, paper, missing(res, &[a, b]).unwrap_or_default());
    };
    let Some(d) = bootstrap::ade_difference(x, y) else {
        return not_evaluated(claim, paper, "the rows share no clips");
    };
    Claim {
        claim,
        paper,
        verdict: Verdict::negative(&d),
        evidence: format!(
            "ADE {} {} vs {} {}; difference {} m ({} vs {} training steps)",
            a.short(),
            row_ade(x),
            b.short(),
            row_ade(y),
            d.fmt_signed(3),
            steps(x),
            steps(y)
        ),
    }
}

fn rl_gain(res: &Results) -> Claim {
    let claim = "RL helps Latent CoT more than it helps the LWM0-only baseline";
    let paper = "§4.2: “Note that RL is beneficial only when the model conducts reasoning” (Latent CoT* 1.268 → 1.197 with RL, −0.071; LWM0-only* 1.393 → 1.397, +0.004)";
    let (Some(l0), Some(l0rl)) = (res.table1(Table1Row::Lwm0Star), res.table1(Table1Row::Lwm0StarRl)) else {
        return not_evaluated(
            claim,
            paper,
            missing(res, &[Table1Row::Lwm0Star, Table1Row::Lwm0StarRl]).unwrap_or_default(),
        );
    };
    let star = res.table1(Table1Row::LatentStar).zip(res.table1(Table1Row::LatentStarRl));
    let pred = res.table1(Table1Row::Latent).zip(res.table1(Table1Row::LcDrive));
    let ((lat, latrl), which) = match (star, pred) {
        (Some(p), _) => (p, "Latent CoT* (GT LWM)"),
        (None, Some(p)) => (p, "Latent CoT (pred LWM)"),
        (None, None) => return not_evaluated(claim, paper, "no latent row with and without RL"),
    };
    let ade = |c: &crate::eval::ClipMetrics| c.ade;
    let gain = |before: &Row, after: &Row| bootstrap::contrast(&[(after, 1.0), (before, -1.0)], ade, 0);
    let dd = bootstrap::contrast(&[(latrl, 1.0), (lat, -1.0), (l0rl, -1.0), (l0, 1.0)], ade, 0);
    let (Some(dl), Some(d0), Some(dd)) = (gain(lat, latrl), gain(l0, l0rl), dd) else {
        return not_evaluated(claim, paper, "the rows share no clips");
    };
    let mut ev = format!(
        "ΔADE from RL: {which} {} m, LWM0-only* {} m; difference of the two {} m",
        dl.fmt_signed(3),
        d0.fmt_signed(3),
        dd.fmt_signed(3)
    );
    if let (Some(_), Some((p, prl))) = (star, pred) {
        if let Some(g) = gain(p, prl) {
            let _ = write!(ev, "; with predicted LWM (Latent CoT → LCDrive) {} m", g.fmt_signed(3));
        }
    }
    Claim { claim, paper, verdict: Verdict::negative(&dd), evidence: ev }
}

/// Spearman rank correlation of (x, y) (average ranks for ties).
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    fn ranks(v: &[f64]) -> Vec<f64> {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let mut r = vec![0.0; v.len()];
        let mut i = 0;
        while i < idx.len() {
            let mut j = i;
            while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
                j += 1;
            }
            for &k in &idx[i..=j] {
                r[k] = (i + j) as f64 / 2.0 + 1.0;
            }
            i = j + 1;
        }
        r
    }
    if x.len() < 3 || x.len() != y.len() {
        return None;
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let n = x.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my).powi(2)).sum();
    (vx > 0.0 && vy > 0.0).then(|| cov / (vx * vy).sqrt())
}

fn kb(r: &Row) -> (usize, usize) {
    match r.kind {
        RowKind::Model { k, b, .. } => (k, b),
        _ => (0, 0),
    }
}

fn deeper(res: &Results) -> Claim {
    let claim = "Deeper reasoning (larger K) lowers ADE";
    let paper = "App. C, Fig. 6: “As we increase (K, B), performance improves smoothly … The largest gains are obtained when moving from shallow reasoning (e.g., K = 1, 2) to larger reasoning depth (K = 3–5)” (GT LWM, no RL)";
    let b = res.main_kb.1;
    let pts: Vec<&Row> = res.sweep().into_iter().filter(|r| kb(r).1 == b).collect();
    if pts.len() < 2 {
        return Claim {
            claim,
            paper,
            verdict: Verdict::NotEvaluated,
            evidence: format!("{} sweep point(s) with B = {b}; need at least 2", pts.len()),
        };
    }
    let mut pts = pts;
    pts.sort_by_key(|r| kb(r).0);
    let ks: Vec<f64> = pts.iter().map(|r| kb(r).0 as f64).collect();
    let ades: Vec<f64> = pts.iter().map(|r| r.ade().mean()).collect();
    let (first, last) = (pts[0], pts[pts.len() - 1]);
    let rho = spearman(&ks, &ades);
    let list: Vec<String> = pts.iter().map(|r| format!("K={} {}", kb(r).0, row_ade(r))).collect();
    let Some(d) = bootstrap::ade_difference(last, first) else {
        return not_evaluated(claim, paper, "the sweep points share no clips");
    };
    Claim {
        claim,
        paper,
        verdict: Verdict::negative(&d),
        evidence: format!(
            "B = {b}: {}; K={} − K={}: {} m; Spearman ρ(K, ADE) = {}",
            list.join(", "),
            kb(last).0,
            kb(first).0,
            d.fmt_signed(3),
            rho.map(|r| format!("{r:+.2}")).unwrap_or_else(|| "n/a (< 3 points)".into())
        ),
    }
}

fn wider(res: &Results) -> Claim {
    let claim = "Wider reasoning (more branches B at the same K) lowers ADE";
    let paper = "App. C: “Models with multiple branches (e.g., K = 5, B = 2) outperform the one with the same depth but fewer branches (e.g., K = 5, B = 1)”";
    let sweep = res.sweep();
    let mut pairs = Vec::new();
    for a in &sweep {
        for b in &sweep {
            let ((ka, ba), (kb_, bb)) = (kb(a), kb(b));
            if ka == kb_ && ba < bb {
                pairs.push((ka, ba, bb, *a, *b));
            }
        }
    }
    if pairs.is_empty() {
        return Claim {
            claim,
            paper,
            verdict: Verdict::NotEvaluated,
            evidence: "no two sweep points share K with different B".into(),
        };
    }
    let mut verdicts = Vec::new();
    let ev: Vec<String> = pairs
        .iter()
        .map(|(k, b1, b2, narrow, wide)| {
            let d = bootstrap::ade_difference(wide, narrow);
            verdicts.push(d.map(|d| Verdict::negative(&d)).unwrap_or(Verdict::Inconclusive));
            format!(
                "K={k}: B={b1} {} vs B={b2} {}, difference {} m",
                row_ade(narrow),
                row_ade(wide),
                d.map(|d| d.fmt_signed(3)).unwrap_or_else(|| "n/a".into())
            )
        })
        .collect();
    Claim { claim, paper, verdict: Verdict::all(verdicts), evidence: ev.join("; ") }
}

fn any_reasoning_beats_baseline(res: &Results) -> Claim {
    let claim = "Every latent-CoT budget beats the non-reasoning LWM0-only* baseline";
    let paper = "App. C: “Introducing even a minimal amount of latent reasoning (e.g., K = 1, B = 2 with 24 tokens) produces a clear reduction in ADE”";
    let base_row = baseline(res, Table1Row::Lwm0StarMatched, Table1Row::Lwm0Star);
    let (Some(base), sweep) = (res.table1(base_row), res.sweep()) else {
        return Claim {
            claim,
            paper,
            verdict: Verdict::NotEvaluated,
            evidence: "LWM0-only* not evaluated".into(),
        };
    };
    if sweep.is_empty() {
        return Claim { claim, paper, verdict: Verdict::NotEvaluated, evidence: "no sweep points".into() };
    }
    let mut verdicts = Vec::new();
    let ev: Vec<String> = sweep
        .iter()
        .map(|r| {
            let (k, bb) = kb(r);
            let d = bootstrap::ade_difference(r, base);
            verdicts.push(d.map(|d| Verdict::negative(&d)).unwrap_or(Verdict::Inconclusive));
            format!(
                "({k},{bb}) {} tok: {} m",
                reasoning_tokens(r),
                d.map(|d| d.fmt_signed(3)).unwrap_or_else(|| "n/a".into())
            )
        })
        .collect();
    Claim {
        claim,
        paper,
        verdict: Verdict::all(verdicts),
        evidence: format!(
            "LWM0-only* {}; ADE difference of each point from it: {}",
            row_ade(base),
            ev.join(", ")
        ),
    }
}

fn final_beats_proposals(res: &Results) -> Claim {
    let claim = "The final action beats the proposals (Final-Action Quality < Reasoning Quality)";
    let paper = "App. B: “the final action lies closer to one of the reasoning proposals than either proposal lies to the ground truth” (Table 3: Final-Action 0.784 < Quality 0.976 without RL, 0.749 < 0.961 with RL; GT LWM)";
    let rows: Vec<(Table1Row, &Row)> =
        [Table1Row::LatentStar, Table1Row::LatentStarRl, Table1Row::Latent, Table1Row::LcDrive]
            .into_iter()
            .filter_map(|r| res.table1(r).map(|row| (r, row)))
            .filter(|(_, row)| row.members.iter().all(|m| m.eval.reasoning.is_some()))
            .collect();
    if rows.is_empty() {
        return Claim {
            claim,
            paper,
            verdict: Verdict::NotEvaluated,
            evidence: "no latent row carries the reasoning analysis".into(),
        };
    }
    // Per clip: Final-Action Quality − Reasoning Quality (clips without the analysis count 0,
    // and there are none in a row that carries it: every clip of a latent row has proposals).
    fn gap(c: &crate::eval::ClipMetrics) -> f64 {
        c.reasoning.as_ref().map(|r| r.final_action - r.quality).unwrap_or(0.0)
    }
    let stat = |row: &Row, f: fn(&crate::eval::reasoning::Reasoning) -> f64| {
        row.stat(|m| m.eval.reasoning.as_ref().map(|r| f(&r.mean))).expect("filtered")
    };
    let mut verdicts = Vec::new();
    let ev: Vec<String> = rows
        .iter()
        .map(|(r, row)| {
            let (fa, q) = (stat(row, |x| x.final_action), stat(row, |x| x.quality));
            let d = bootstrap::contrast(&[(row, 1.0)], gap, 0);
            verdicts.push(d.map(|d| Verdict::negative(&d)).unwrap_or(Verdict::Inconclusive));
            format!(
                "{}: final {} vs proposals {}, difference {} m",
                r.short(),
                fa.fmt(3),
                q.fmt(3),
                d.map(|d| d.fmt_signed(3)).unwrap_or_else(|| "n/a".into())
            )
        })
        .collect();
    Claim { claim, paper, verdict: Verdict::all(verdicts), evidence: ev.join("; ") }
}

/// A per-clip metric a claim compares, by name.
type Metric = (&'static str, fn(&crate::eval::ClipMetrics) -> f64);

const ADE: Metric = ("ADE", |c| c.ade);
const OFFROAD_2_5: Metric = ("OffRoad₂.₅ (%)", |c| 100.0 * c.offroad_2_5.unwrap_or(0.0));
const OFFROAD_5_0: Metric = ("OffRoad₅.₀ (%)", |c| 100.0 * c.offroad_5_0.unwrap_or(0.0));
const COLL_5_0: Metric = ("Coll₅.₀ (%)", |c| 100.0 * c.coll_5_0);
const QUALITY: Metric = ("Reasoning Quality", |c| c.reasoning.as_ref().map_or(0.0, |r| r.quality));
const ALIGNMENT: Metric =
    ("Reasoning-Action Alignment", |c| c.reasoning.as_ref().map_or(0.0, |r| r.alignment));
const DIVERSITY: Metric =
    ("Reasoning Diversity", |c| c.reasoning.as_ref().and_then(|r| r.diversity).unwrap_or(0.0));

/// How close two ADEs must be to count as "on par" / "no gain": 5 % of the reference row's.
const PAR_BAND: f64 = 0.05;

/// What a claim says about `a − b` on a metric.
#[derive(Clone, Copy)]
enum Direction {
    Lower,
    Higher,
    /// |a − b| < PAR_BAND · metric(b).
    OnPar,
    /// a − b > −PAR_BAND · metric(b): `a` is not better than `b` by more than the band.
    NoGain,
}

/// "`a` is `dir` than `b` on each of `metrics`" (all must hold), from paired intervals. A
/// comparison of rows trained for different step counts says so first.
fn compare(
    res: &Results,
    a: Table1Row,
    b: Table1Row,
    dir: Direction,
    metrics: &[Metric],
    claim: &'static str,
    paper: &'static str,
) -> Claim {
    let (Some(x), Some(y)) = (res.table1(a), res.table1(b)) else {
        return not_evaluated(claim, paper, missing(res, &[a, b]).unwrap_or_default());
    };
    if metrics.iter().any(|m| m.0.starts_with("Reasoning"))
        && !x.members.iter().chain(&y.members).all(|m| m.eval.reasoning.is_some())
    {
        return not_evaluated(claim, paper, "a row carries no reasoning analysis");
    }
    let mut verdicts = Vec::new();
    let mut ev = Vec::new();
    // An RL row against the row its Stage 2 started from differs by the Stage-2 steps by design;
    // any other pair of budgets should match.
    let rl_of = matches!(
        (&x.kind, &y.kind),
        (RowKind::Model { variant: va, rl: true, .. }, RowKind::Model { variant: vb, rl: false, .. }) if va == vb
    );
    if rl_of {
        ev.push(format!("{} + {} Stage-2 steps", steps(y), steps(x).saturating_sub(steps(y))));
    } else if steps(x) != steps(y) {
        ev.push(format!("**unmatched budgets** ({} vs {} training steps)", steps(x), steps(y)));
    }
    for &(name, f) in metrics {
        let Some(d) = bootstrap::contrast(&[(x, 1.0), (y, -1.0)], f, 0) else {
            return not_evaluated(claim, paper, "the rows share no clips");
        };
        let mean = |r: &Row| {
            bootstrap::contrast(&[(r, 1.0)], f, 0).map(|i| i.fmt(3)).unwrap_or_else(|| "n/a".into())
        };
        let band = PAR_BAND * bootstrap::contrast(&[(y, 1.0)], f, 0).map_or(0.0, |i| i.estimate.abs());
        verdicts.push(match dir {
            Direction::Lower => Verdict::negative(&d),
            Direction::Higher => Verdict::positive(&d),
            Direction::OnPar => Verdict::on_par(&d, band),
            Direction::NoGain => Verdict::no_gain(&d, band),
        });
        let band_note = match dir {
            Direction::OnPar | Direction::NoGain => format!(" (band ±{band:.3})"),
            _ => String::new(),
        };
        ev.push(format!(
            "{name} {} {} vs {} {}, difference {}{band_note}",
            a.short(),
            mean(x),
            b.short(),
            mean(y),
            d.fmt_signed(3)
        ));
    }
    Claim { claim, paper, verdict: Verdict::all(verdicts), evidence: ev.join("; ") }
}

/// Every paper claim this report checks, in the order RESULTS.md lists them.
pub fn check(res: &Results) -> Vec<Claim> {
    vec![
        less(
            res,
            Table1Row::LatentStar,
            baseline(res, Table1Row::Lwm0StarMatched, Table1Row::Lwm0Star),
            "Latent CoT* beats LWM0-only* in ADE",
            "§4.2: “Latent CoT* substantially outperforms simply conditioning on the history state (LWM0-only*): ADE improves from 1.393 to 1.268”",
        ),
        rl_gain(res),
        less(
            res,
            Table1Row::LcDrive,
            baseline(res, Table1Row::NoneMatched, Table1Row::None),
            "LCDrive beats None in ADE",
            "§4.2: “LCDrive outperforms the non-reasoning baseline by a clear margin (ADE 1.626 vs. 1.762 …)”",
        ),
        less(
            res,
            Table1Row::Latent,
            baseline(res, Table1Row::NoneMatched, Table1Row::None),
            "Latent CoT (predicted LWM, no RL) beats None in ADE",
            "§4.2: “the interleaved Latent CoT yields consistent gains over the non-reasoning policy” (Table 1: 1.668 vs 1.762)",
        ),
        deeper(res),
        wider(res),
        any_reasoning_beats_baseline(res),
        final_beats_proposals(res),
        compare(
            res,
            Table1Row::LcDrive,
            baseline(res, Table1Row::TextCotMatched, Table1Row::TextCot),
            Direction::Lower,
            &[ADE],
            "LCDrive beats Text CoT in ADE",
            "§4.2: “After RL, LCDrive achieves 1.626 ADE and lower risk … despite Text CoT being trained on a much larger, CoT-annotated dataset” (Text CoT 1.650)",
        ),
        compare(
            res,
            Table1Row::LcDrive,
            baseline(res, Table1Row::TextCotMatched, Table1Row::TextCot),
            Direction::Lower,
            &[OFFROAD_2_5, COLL_5_0],
            "LCDrive has lower risk than Text CoT",
            "§4.2: “lower risk (OffRoad2.5 1.219 vs. 1.391; Coll5 0.836 vs. 0.905)”",
        ),
        compare(
            res,
            Table1Row::Latent,
            baseline(res, Table1Row::TextCotMatched, Table1Row::TextCot),
            Direction::OnPar,
            &[ADE],
            "Latent CoT without RL is on par with Text CoT (latent vs text reasoning)",
            "§4.2: “Before RL, LCDrive (ADE 1.668) is on par with Text CoT (1.650)”",
        ),
        compare(
            res,
            Table1Row::Lwm0StarRl,
            Table1Row::Lwm0Star,
            Direction::NoGain,
            &[ADE],
            "RL gives the non-reasoning LWM0-only* no ADE gain",
            "§4.2: “adding RL to LWM0-only* yields no gain in ADE” (1.393 → 1.397)",
        ),
        compare(
            res,
            Table1Row::Lwm0StarRl,
            Table1Row::Lwm0Star,
            Direction::Higher,
            &[OFFROAD_5_0],
            "RL worsens LWM0-only*'s OffRoad₅.₀",
            "§4.2: “… and worsens OffRoad5” (3.104 → 4.218)",
        ),
        compare(
            res,
            Table1Row::LatentStarRl,
            Table1Row::LatentStar,
            Direction::Lower,
            &[COLL_5_0],
            "RL on Latent CoT* improves safety (Coll₅.₀)",
            "§4.2: “RL further reduces it to 1.197 while also improving safety (e.g., reducing Coll5.0 …)” (Latent CoT* 0.905 → 0.867)",
        ),
        compare(
            res,
            Table1Row::LcDrive,
            Table1Row::Latent,
            Direction::Lower,
            &[ADE, COLL_5_0],
            "RL on predicted LWM improves accuracy and safety (LCDrive vs Latent CoT)",
            "§4.2: “adding RL on top of predicted LWM further improves accuracy and safety” (ADE 1.668 → 1.626, Coll5 1.591 → 0.836)",
        ),
        compare(
            res,
            Table1Row::LcDrive,
            baseline(res, Table1Row::NoneMatched, Table1Row::None),
            Direction::Lower,
            &[OFFROAD_2_5, COLL_5_0],
            "LCDrive has lower risk than None",
            "§4.2: “OffRoad2.5 1.219 vs. 1.753; Coll5 0.836 vs. 2.207”",
        ),
        compare(
            res,
            Table1Row::LatentStarRl,
            Table1Row::LatentStar,
            Direction::Lower,
            &[QUALITY],
            "RL improves proposal quality (GT LWM)",
            "App. B: “RL makes exploration more targeted towards better proposal quality (0.976 → 0.961)”",
        ),
        compare(
            res,
            Table1Row::LatentStarRl,
            Table1Row::LatentStar,
            Direction::Lower,
            &[ALIGNMENT],
            "RL improves reasoning-action alignment (GT LWM)",
            "App. B: “After RL, the alignment improves (0.614 → 0.581)”",
        ),
        compare(
            res,
            Table1Row::LatentStarRl,
            Table1Row::LatentStar,
            Direction::Lower,
            &[DIVERSITY],
            "RL slightly reduces reasoning diversity (GT LWM)",
            "App. B: “RL slightly reduces diversity (0.412 → 0.353)”",
        ),
    ]
}

pub fn markdown(claims: &[Claim]) -> String {
    let mut s = String::from("| Claim | paper | here | verdict |\n|---|---|---|---|\n");
    for c in claims {
        let _ = writeln!(s, "| {} | {} | {} | **{}** |", c.claim, c.paper, c.evidence, c.verdict.word());
    }
    let n = |v| claims.iter().filter(|c| c.verdict == v).count();
    let _ = writeln!(
        s,
        "\n{} of {} claims hold, {} fail, {} are inconclusive, {} could not be evaluated on these rows. \
         Intervals are 95 % from a bootstrap over seeds and clips ({} replicates), paired where rows share \
         their seeds and clips; a claim holds when the interval of its difference excludes 0 in the \
         claimed direction, fails when it excludes 0 in the other, and is inconclusive otherwise. A row \
         trained with one seed has no seed level to resample: its interval covers the clips only.",
        n(Verdict::Holds),
        claims.len(),
        n(Verdict::Fails),
        n(Verdict::Inconclusive),
        n(Verdict::NotEvaluated),
        bootstrap::REPS
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_matches_hand_values() {
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]), Some(0.8));
        // Ties take average ranks: x ranks 1, 2.5, 2.5, 4.
        let r = spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((r - 0.9486832980505138).abs() < 1e-12, "{r}");
        assert_eq!(spearman(&[1.0, 2.0], &[2.0, 1.0]), None);
        assert_eq!(spearman(&[1.0, 1.0, 1.0], &[2.0, 1.0, 3.0]), None);
    }
}
