//! Intervals for rows and for differences between rows: a bootstrap over seeds and clips.
//!
//! A contrast Σ_r w_r · ADE(row r) (one row: its mean; two rows with weights ±1: a difference;
//! four: a difference of differences) is estimated as the mean over seeds of the mean over clips.
//! Each bootstrap replicate draws seeds with replacement, then, inside each drawn seed, clips with
//! replacement. It is **paired** where the rows share their seeds: one seed draw and, per seed,
//! one clip draw (over the clip ids every row evaluated) serve every row, so what the rows have in
//! common — the same clips, the same data, codebook and LWM of a seed — cancels out of the
//! difference. Rows with different seeds are drawn independently. 95 % percentile intervals.
use rand::Rng as _;

use super::Row;
use crate::eval::ClipMetrics;

/// Bootstrap replicates per interval.
pub const REPS: usize = 2000;

/// A point estimate with its 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub estimate: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    /// `1.234 [1.200, 1.270]`.
    pub fn fmt(&self, prec: usize) -> String {
        format!("{:.p$} [{:.p$}, {:.p$}]", self.estimate, self.lo, self.hi, p = prec)
    }

    /// `+0.123 [+0.050, +0.200]` (for differences).
    pub fn fmt_signed(&self, prec: usize) -> String {
        format!("{:+.p$} [{:+.p$}, {:+.p$}]", self.estimate, self.lo, self.hi, p = prec)
    }
}

/// One row's values: per seed (members in row order), per clip id.
struct Table {
    seeds: Vec<u64>,
    clips: Vec<Vec<(String, f64)>>,
}

fn table(row: &Row, metric: fn(&ClipMetrics) -> f64) -> Table {
    Table {
        seeds: row.members.iter().map(|m| m.run_seed()).collect(),
        clips: row
            .members
            .iter()
            .map(|m| m.eval.clips.iter().map(|c| (c.id.clone(), metric(c))).collect())
            .collect(),
    }
}

/// `Σ w_r · row_r` with its interval (`seed` makes the draws reproducible); `None` when a row
/// has no members or a paired seed has no clip common to every row.
pub fn contrast(terms: &[(&Row, f64)], metric: fn(&ClipMetrics) -> f64, seed: u64) -> Option<Interval> {
    let tables: Vec<Table> = terms.iter().map(|(r, _)| table(r, metric)).collect();
    let weights: Vec<f64> = terms.iter().map(|t| t.1).collect();
    if tables.is_empty() || tables.iter().any(|t| t.seeds.is_empty()) {
        return None;
    }
    let paired = tables.iter().all(|t| t.seeds == tables[0].seeds);
    // groups[g][r][s] = values of row r at seed s, over the clips of group g. Paired: one group,
    // each seed's clips restricted to the ids every row has (in the first row's order).
    let groups: Vec<Vec<Vec<Vec<f64>>>> = if paired {
        let mut per_row = vec![Vec::new(); tables.len()];
        for s in 0..tables[0].seeds.len() {
            let maps: Vec<std::collections::HashMap<&str, f64>> =
                tables.iter().map(|t| t.clips[s].iter().map(|(id, v)| (id.as_str(), *v)).collect()).collect();
            let ids: Vec<&str> = tables[0].clips[s]
                .iter()
                .map(|(id, _)| id.as_str())
                .filter(|id| maps.iter().all(|m| m.contains_key(id)))
                .collect();
            if ids.is_empty() {
                return None;
            }
            for (r, m) in maps.iter().enumerate() {
                per_row[r].push(ids.iter().map(|id| m[id]).collect());
            }
        }
        vec![per_row]
    } else {
        tables
            .iter()
            .map(|t| vec![t.clips.iter().map(|c| c.iter().map(|x| x.1).collect()).collect()])
            .collect()
    };
    let weight_of = |g: usize, r: usize| if paired { weights[r] } else { weights[g] };
    // Mean over the drawn seeds of the mean over the drawn clips, for each row of a group.
    let group_stat = |g: &Vec<Vec<Vec<f64>>>, gi: usize, draw: Option<&mut crate::rng::Rng>| -> f64 {
        let seeds = g[0].len();
        let mut acc = vec![0.0; g.len()];
        match draw {
            None => {
                for (r, row) in g.iter().enumerate() {
                    acc[r] = row.iter().map(|c| c.iter().sum::<f64>() / c.len() as f64).sum::<f64>()
                        / seeds as f64;
                }
            }
            Some(rng) => {
                for _ in 0..seeds {
                    let s = rng.random_range(0..seeds);
                    let n = g[0][s].len();
                    let picks: Vec<usize> = (0..n).map(|_| rng.random_range(0..n)).collect();
                    for (r, row) in g.iter().enumerate() {
                        acc[r] += picks.iter().map(|&c| row[s][c]).sum::<f64>() / n as f64;
                    }
                }
                for a in &mut acc {
                    *a /= seeds as f64;
                }
            }
        }
        acc.iter().enumerate().map(|(r, a)| weight_of(gi, r) * a).sum()
    };
    let estimate: f64 = groups.iter().enumerate().map(|(gi, g)| group_stat(g, gi, None)).sum();
    let mut rng = crate::rng::rng_for(seed, "bootstrap", 0);
    let mut reps: Vec<f64> = (0..REPS)
        .map(|_| groups.iter().enumerate().map(|(gi, g)| group_stat(g, gi, Some(&mut rng))).sum())
        .collect();
    reps.sort_by(f64::total_cmp);
    let q = |p: f64| reps[((p * REPS as f64) as usize).min(REPS - 1)];
    Some(Interval { estimate, lo: q(0.025), hi: q(0.975) })
}

/// The mean of one set of per-clip values with its interval (clips drawn with replacement).
pub fn mean(values: &[f64], seed: u64) -> Option<Interval> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let estimate = values.iter().sum::<f64>() / n as f64;
    let mut rng = crate::rng::rng_for(seed, "bootstrap", 0);
    let mut reps: Vec<f64> =
        (0..REPS).map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64).collect();
    reps.sort_by(f64::total_cmp);
    let q = |p: f64| reps[((p * REPS as f64) as usize).min(REPS - 1)];
    Some(Interval { estimate, lo: q(0.025), hi: q(0.975) })
}

/// A row's mean ADE with its interval.
pub fn ade(row: &Row) -> Option<Interval> {
    contrast(&[(row, 1.0)], |c| c.ade, 0)
}

/// ADE(a) − ADE(b) with its paired interval.
pub fn ade_difference(a: &Row, b: &Row) -> Option<Interval> {
    contrast(&[(a, 1.0), (b, -1.0)], |c| c.ade, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{EgoBoxUse, Evaluation};
    use crate::report::{Member, RowKind};

    fn member(seed: u64, values: &[f64]) -> Member {
        let rows = values
            .iter()
            .enumerate()
            .map(|(i, &v)| ClipMetrics {
                index: i,
                id: format!("c{i}"),
                scenario: "General Driving".into(),
                samples: 1,
                ade: v,
                min_ade: v,
                mean_plan_ade: Some(v),
                fde: v,
                corner_dist: v,
                offroad_2_5: None,
                offroad_5_0: None,
                coll_2_5: 0.0,
                coll_5_0: 0.0,
                sample_ade: vec![v],
                reasoning: None,
                extras: Default::default(),
                ego_box_differs: false,
                agent_dependence: None,
            })
            .collect();
        let ego = EgoBoxUse {
            rule: crate::config::EgoBoxRule::Clip,
            config: Default::default(),
            clips_differing: 0,
        };
        Member {
            files: vec![],
            data: "d".into(),
            split: "val".into(),
            planner: "p".into(),
            model: None,
            privileged: None,
            cost: None,
            config: serde_json::Value::Null,
            eval: Evaluation::from_rows("p".into(), 1, seed, ego, 1.0, rows).unwrap(),
            text: None,
        }
    }

    fn row(members: Vec<Member>) -> Row {
        Row { kind: RowKind::Reference("p".into()), members }
    }

    fn normal(rng: &mut crate::rng::Rng) -> f64 {
        // Box–Muller.
        let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// One seed of 400 iid clips with s.d. 2: the interval of the mean is the normal one,
    /// mean ± 1.96 · 2 / √400 = ± 0.196, within sampling error.
    #[test]
    fn interval_of_a_mean_matches_the_normal_approximation() {
        let mut rng = crate::rng::rng_for(1, "test", 0);
        let v: Vec<f64> = (0..400).map(|_| 5.0 + 2.0 * normal(&mut rng)).collect();
        let mean = v.iter().sum::<f64>() / 400.0;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 399.0).sqrt();
        let i = ade(&row(vec![member(0, &v)])).unwrap();
        assert!((i.estimate - mean).abs() < 1e-12);
        let half = 1.96 * sd / 20.0;
        assert!(((i.hi - i.lo) / 2.0 - half).abs() < 0.1 * half, "{i:?} vs ± {half}");
        assert!(i.lo < mean && mean < i.hi);
        // Reproducible.
        assert_eq!(ade(&row(vec![member(0, &v)])), Some(i));
    }

    /// Two rows on the same clips whose difference is small next to the spread between clips:
    /// paired, the interval of the difference is narrow and excludes 0; the same rows with
    /// different seeds (nothing to pair) give an interval that is wide and contains 0.
    #[test]
    fn pairing_removes_what_the_rows_share() {
        let mut rng = crate::rng::rng_for(2, "test", 0);
        let base: Vec<f64> = (0..300).map(|_| 5.0 + 3.0 * normal(&mut rng)).collect();
        let better: Vec<f64> = base.iter().map(|b| b - 0.2 + 0.05 * normal(&mut rng)).collect();
        let (a, b) = (row(vec![member(0, &better)]), row(vec![member(0, &base)]));
        let d = ade_difference(&a, &b).unwrap();
        assert!(d.hi < 0.0 && d.hi - d.lo < 0.05, "{d:?}");
        assert!((d.estimate + 0.2).abs() < 0.02, "{d:?}");
        let b_other_seed = row(vec![member(7, &base)]);
        let u = ade_difference(&a, &b_other_seed).unwrap();
        assert!(u.lo < 0.0 && u.hi > 0.0 && u.hi - u.lo > 0.5, "{u:?}");
        // Only the clips both rows evaluated are paired.
        let short = row(vec![member(0, &base[..100])]);
        let s = ade_difference(&a, &short).unwrap();
        let want = (0..100).map(|i| better[i] - base[i]).sum::<f64>() / 100.0;
        assert!((s.estimate - want).abs() < 1e-12);
    }

    /// Seeds are resampled too: three seeds whose rows differ by a constant 1 m between seeds and
    /// have no clip spread give an interval as wide as the seeds' spread, not zero.
    #[test]
    fn seeds_are_a_level_of_the_resampling() {
        let r = row(vec![member(0, &[1.0; 50]), member(1, &[2.0; 50]), member(2, &[3.0; 50])]);
        let i = ade(&r).unwrap();
        assert!((i.estimate - 2.0).abs() < 1e-12);
        assert!(i.lo < 1.7 && i.hi > 2.3, "{i:?}");
        // A constant difference is exact: the same seeds and clips on both sides.
        let s = row(vec![member(0, &[1.5; 50]), member(1, &[2.5; 50]), member(2, &[3.5; 50])]);
        let d = ade_difference(&s, &r).unwrap();
        assert!((d.lo - 0.5).abs() < 1e-12 && (d.hi - 0.5).abs() < 1e-12, "{d:?}");
    }
}
