//! The paper's qualitative findings, each checked against the merged rows: it holds, does not
//! hold, or cannot be evaluated (and why), with the figures that decide it.
use std::fmt::Write as _;

use super::{reasoning_tokens, Results, Row, RowKind, Stat, Table1Row};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Holds,
    DoesNotHold,
    NotEvaluated,
}

impl Verdict {
    pub fn word(self) -> &'static str {
        match self {
            Verdict::Holds => "holds",
            Verdict::DoesNotHold => "does not hold",
            Verdict::NotEvaluated => "not evaluated",
        }
    }
    fn of(b: bool) -> Self {
        if b {
            Verdict::Holds
        } else {
            Verdict::DoesNotHold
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

/// Whether `a` < `b` is beyond the seeds' spread: the gap exceeds the larger s.d. (only
/// meaningful with ≥ 2 seeds on a side).
fn spread_note(a: &Stat, b: &Stat) -> String {
    match (a.sd(), b.sd()) {
        (None, None) => " (one seed each: no spread to compare against)".into(),
        (sa, sb) => {
            let s = sa.unwrap_or(0.0).max(sb.unwrap_or(0.0));
            let gap = (b.mean() - a.mean()).abs();
            if gap > s {
                format!(" (gap {gap:.3} m exceeds the seed s.d. {s:.3} m)")
            } else {
                format!(" (gap {gap:.3} m is within the seed s.d. {s:.3} m)")
            }
        }
    }
}

fn ade(res: &Results, r: Table1Row) -> Stat {
    res.table1(r).expect("checked present").ade()
}

fn less(res: &Results, a: Table1Row, b: Table1Row, claim: &'static str, paper: &'static str) -> Claim {
    if let Some(why) = missing(res, &[a, b]) {
        return Claim { claim, paper, verdict: Verdict::NotEvaluated, evidence: why };
    }
    let (x, y) = (ade(res, a), ade(res, b));
    Claim {
        claim,
        paper,
        verdict: Verdict::of(x.mean() < y.mean()),
        evidence: format!(
            "ADE {} {} vs {} {}{}",
            a.short(),
            x.fmt(3),
            b.short(),
            y.fmt(3),
            spread_note(&x, &y)
        ),
    }
}

fn rl_gain(res: &Results) -> Claim {
    let claim = "RL helps Latent CoT more than it helps the LWM0-only baseline";
    let paper = "Table 1: Latent CoT* 1.268 → 1.197 with RL (−0.071); LWM0-only* 1.393 → 1.397 (+0.004)";
    let pair = |a, b| -> Option<f64> { Some(res.table1(b)?.ade().mean() - res.table1(a)?.ade().mean()) };
    let lwm0 = pair(Table1Row::Lwm0Star, Table1Row::Lwm0StarRl);
    let star = pair(Table1Row::LatentStar, Table1Row::LatentStarRl);
    let pred = pair(Table1Row::Latent, Table1Row::LcDrive);
    let Some(d0) = lwm0 else {
        return Claim {
            claim,
            paper,
            verdict: Verdict::NotEvaluated,
            evidence: missing(res, &[Table1Row::Lwm0Star, Table1Row::Lwm0StarRl]).unwrap_or_default(),
        };
    };
    let (dl, which) = match (star, pred) {
        (Some(d), _) => (d, "Latent CoT* (GT LWM)"),
        (None, Some(d)) => (d, "Latent CoT (pred LWM)"),
        (None, None) => {
            return Claim {
                claim,
                paper,
                verdict: Verdict::NotEvaluated,
                evidence: "no latent row with and without RL".into(),
            }
        }
    };
    let mut ev = format!("ΔADE from RL: {which} {dl:+.3} m, LWM0-only* {d0:+.3} m");
    if let (Some(_), Some(p)) = (star, pred) {
        let _ = write!(ev, "; with predicted LWM (Latent CoT → LCDrive) {p:+.3} m");
    }
    Claim { claim, paper, verdict: Verdict::of(dl < d0), evidence: ev }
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
    let paper = "App. C, Fig. 6: ADE falls as (K, B) grows, most from K = 1, 2 to K = 3–5 (GT LWM, no RL)";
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
    let list: Vec<String> = pts.iter().map(|r| format!("K={} {:.3}", kb(r).0, r.ade().mean())).collect();
    let holds = last.ade().mean() < first.ade().mean() && rho.is_none_or(|r| r < 0.0);
    Claim {
        claim,
        paper,
        verdict: Verdict::of(holds),
        evidence: format!(
            "B = {b}: {}; Spearman ρ(K, ADE) = {}",
            list.join(", "),
            rho.map(|r| format!("{r:+.2}")).unwrap_or_else(|| "n/a (< 3 points)".into())
        ),
    }
}

fn wider(res: &Results) -> Claim {
    let claim = "Wider reasoning (more branches B at the same K) lowers ADE";
    let paper = "App. C: (K, B) = (5, 2) beats (5, 1)";
    let sweep = res.sweep();
    let mut pairs = Vec::new();
    for a in &sweep {
        for b in &sweep {
            let ((ka, ba), (kb_, bb)) = (kb(a), kb(b));
            if ka == kb_ && ba < bb {
                pairs.push((ka, ba, bb, a.ade(), b.ade()));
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
    let holds = pairs.iter().all(|p| p.4.mean() < p.3.mean());
    let ev: Vec<String> = pairs
        .iter()
        .map(|(k, b1, b2, a1, a2)| format!("K={k}: B={b1} {} vs B={b2} {}", a1.fmt(3), a2.fmt(3)))
        .collect();
    Claim { claim, paper, verdict: Verdict::of(holds), evidence: ev.join("; ") }
}

fn any_reasoning_beats_baseline(res: &Results) -> Claim {
    let claim = "Every latent-CoT budget beats the non-reasoning LWM0-only* baseline";
    let paper = "App. C: even (K, B) = (1, 2) with 24 tokens clearly reduces ADE";
    let (Some(base), sweep) = (res.table1(Table1Row::Lwm0Star), res.sweep()) else {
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
    let b = base.ade().mean();
    let ev: Vec<String> = sweep
        .iter()
        .map(|r| {
            let (k, bb) = kb(r);
            format!("({k},{bb}) {} tok {:.3}", reasoning_tokens(r), r.ade().mean())
        })
        .collect();
    Claim {
        claim,
        paper,
        verdict: Verdict::of(sweep.iter().all(|r| r.ade().mean() < b)),
        evidence: format!("LWM0-only* {b:.3}; {}", ev.join(", ")),
    }
}

fn final_beats_proposals(res: &Results) -> Claim {
    let claim = "The final action beats the proposals (Final-Action Quality < Reasoning Quality)";
    let paper = "App. B, Table 3: 0.784 < 0.976 without RL, 0.749 < 0.961 with RL (GT LWM)";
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
    let stat = |row: &Row, f: fn(&crate::eval::reasoning::Reasoning) -> f64| {
        row.stat(|m| m.eval.reasoning.as_ref().map(|r| f(&r.mean))).expect("filtered")
    };
    let mut holds = true;
    let ev: Vec<String> = rows
        .iter()
        .map(|(r, row)| {
            let (fa, q) = (stat(row, |x| x.final_action), stat(row, |x| x.quality));
            holds &= fa.mean() < q.mean();
            format!("{}: final {} vs proposals {}", r.short(), fa.fmt(3), q.fmt(3))
        })
        .collect();
    Claim { claim, paper, verdict: Verdict::of(holds), evidence: ev.join("; ") }
}

/// Every paper claim this report checks, in the order RESULTS.md lists them.
pub fn check(res: &Results) -> Vec<Claim> {
    vec![
        less(
            res,
            Table1Row::LatentStar,
            Table1Row::Lwm0Star,
            "Latent CoT* beats LWM0-only* in ADE",
            "Table 1: 1.268 vs 1.393",
        ),
        rl_gain(res),
        less(
            res,
            Table1Row::LcDrive,
            Table1Row::None,
            "LCDrive beats None in ADE",
            "Table 1: 1.626 vs 1.762",
        ),
        less(
            res,
            Table1Row::Latent,
            Table1Row::None,
            "Latent CoT (predicted LWM, no RL) beats None in ADE",
            "Table 1: 1.668 vs 1.762",
        ),
        deeper(res),
        wider(res),
        any_reasoning_beats_baseline(res),
        final_beats_proposals(res),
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
        "\n{} of {} claims hold, {} do not, {} could not be evaluated on these rows.",
        n(Verdict::Holds),
        claims.len(),
        n(Verdict::DoesNotHold),
        n(Verdict::NotEvaluated)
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
