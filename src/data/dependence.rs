//! The distribution of clips' agent dependence ([`Clip::agent_dependence`]): per scenario and
//! over a whole split, as the manifest records it and `data inspect` prints it.
//!
//! A clip is *interactive* when its agent dependence exceeds the threshold
//! (`eval.interactive_threshold_m`); clips whose dependence is unknown count as `unknown` and
//! nowhere else. Quantiles interpolate linearly between order statistics (numpy's default), so
//! `scripts/lcdrive_shards.py` computes the same numbers.
use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use super::clip::{Clip, Scenario};

/// The distribution over one set of clips. Values are in metres; `None` when no clip of the set
/// has the value.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct DependenceStats {
    /// Clips with a known agent dependence.
    pub clips: usize,
    /// Clips whose agent dependence is unknown (excluded from everything else).
    pub unknown: usize,
    pub mean: Option<f64>,
    pub median: Option<f64>,
    pub p90: Option<f64>,
    /// Fraction of the known clips above the threshold, in [0, 1].
    pub interactive: Option<f64>,
    /// Clips with a key-only dependence (the scenario has a decisive participant), and its mean.
    pub key_clips: usize,
    pub key_mean: Option<f64>,
}

/// The manifest's record for one split.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DependenceTable {
    /// The threshold `interactive` was computed at (m).
    pub threshold_m: f64,
    pub overall: DependenceStats,
    /// Per scenario name, for the scenarios the split has.
    pub scenarios: BTreeMap<String, DependenceStats>,
}

/// Linear-interpolation quantile of ascending `v` (non-empty), `q` in [0, 1].
fn quantile(v: &[f64], q: f64) -> f64 {
    let pos = q * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

fn mean(v: &[f64]) -> Option<f64> {
    // Summed in order, like Python's `sum`, so the mirror agrees to the bit.
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

impl DependenceStats {
    /// The distribution of `(agent_dependence, agent_dependence_key)` pairs, in order.
    pub fn of(values: &[(Option<f32>, Option<f32>)], threshold_m: f64) -> Self {
        let known: Vec<f64> = values.iter().filter_map(|v| v.0).map(f64::from).collect();
        let keys: Vec<f64> = values.iter().filter_map(|v| v.1).map(f64::from).collect();
        let mut sorted = known.clone();
        sorted.sort_by(f64::total_cmp);
        let any = !sorted.is_empty();
        DependenceStats {
            clips: known.len(),
            unknown: values.len() - known.len(),
            mean: mean(&known),
            median: any.then(|| quantile(&sorted, 0.5)),
            p90: any.then(|| quantile(&sorted, 0.9)),
            interactive: any
                .then(|| known.iter().filter(|&&d| d > threshold_m).count() as f64 / known.len() as f64),
            key_clips: keys.len(),
            key_mean: mean(&keys),
        }
    }
}

impl DependenceTable {
    /// The table of `(scenario, agent_dependence, agent_dependence_key)` rows; `None` when no
    /// clip's dependence is known (then the manifest says nothing about it).
    pub fn of_values(rows: &[(Scenario, Option<f32>, Option<f32>)], threshold_m: f64) -> Option<Self> {
        if rows.iter().all(|r| r.1.is_none()) {
            return None;
        }
        let all: Vec<(Option<f32>, Option<f32>)> = rows.iter().map(|r| (r.1, r.2)).collect();
        let mut per: BTreeMap<String, Vec<(Option<f32>, Option<f32>)>> = BTreeMap::new();
        for r in rows {
            per.entry(r.0.name().to_string()).or_default().push((r.1, r.2));
        }
        Some(DependenceTable {
            threshold_m,
            overall: DependenceStats::of(&all, threshold_m),
            scenarios: per.into_iter().map(|(k, v)| (k, DependenceStats::of(&v, threshold_m))).collect(),
        })
    }

    /// The table of `clips` (in order).
    pub fn of(clips: &[Clip], threshold_m: f64) -> Option<Self> {
        let rows: Vec<_> =
            clips.iter().map(|c| (c.scenario, c.agent_dependence, c.agent_dependence_key)).collect();
        Self::of_values(&rows, threshold_m)
    }

    /// The table as `data inspect` prints it, scenarios in the paper's order.
    pub fn render(&self) -> String {
        let f = |v: Option<f64>| v.map(|x| format!("{x:.2}")).unwrap_or_else(|| "–".into());
        let pct = |v: Option<f64>| v.map(|x| format!("{:.0} %", 100.0 * x)).unwrap_or_else(|| "–".into());
        let mut s = String::new();
        let _ = writeln!(
            s,
            "  agent dependence (expert ADE, m, with the other road users hidden; interactive: > {} m)",
            self.threshold_m
        );
        let _ = writeln!(
            s,
            "  {:<32} {:>6} {:>7} {:>6} {:>6} {:>6} {:>11} {:>8}",
            "category", "clips", "unknown", "mean", "median", "p90", "interactive", "key mean"
        );
        let names = Scenario::ALL.iter().map(|s| s.name()).filter(|n| self.scenarios.contains_key(*n));
        for (name, st) in names.map(|n| (n, &self.scenarios[n])).chain([("Overall", &self.overall)]) {
            let _ = writeln!(
                s,
                "  {:<32} {:>6} {:>7} {:>6} {:>6} {:>6} {:>11} {:>8}",
                name,
                st.clips,
                st.unknown,
                f(st.mean),
                f(st.median),
                f(st.p90),
                pct(st.interactive),
                f(st.key_mean)
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_by_hand() {
        let v = [
            (Some(0.5), None),
            (None, None),
            (Some(3.0), Some(2.0)),
            (Some(1.0), Some(0.0)),
            (Some(2.0), None),
        ];
        let s = DependenceStats::of(&v, 1.0);
        assert_eq!((s.clips, s.unknown, s.key_clips), (4, 1, 2));
        assert_eq!(s.mean, Some(1.625));
        // Sorted 0.5, 1, 2, 3: median between 1 and 2, p90 at 2.7 of 3 intervals.
        assert_eq!(s.median, Some(1.5));
        assert!((s.p90.unwrap() - 2.7).abs() < 1e-12);
        // "Exceeds": 1.0 itself is not interactive.
        assert_eq!(s.interactive, Some(0.5));
        assert_eq!(s.key_mean, Some(1.0));
        let none = DependenceStats::of(&[(None, None)], 1.0);
        assert_eq!((none.clips, none.unknown, none.mean, none.interactive), (0, 1, None, None));
        assert!(DependenceTable::of_values(&[(Scenario::CutIn, None, None)], 1.0).is_none());
    }
}
