//! Reasoning–action analysis (paper App. B, Table "reasoning action analysis"): how the
//! proposals of the latent CoT relate to each other, to the final trajectory and to the expert.
//!
//! Per sampled completion, let τ̂_k (k = 0 … B−1) be branch k's proposal rollout — its K action
//! blocks (K·10 codes) integrated from the t0 pose, 50 steps at the paper's K = 5 — let τ̂_final
//! be the final trajectory truncated to the same horizon H = min(50, 10·K), and τ* the expert
//! future over the same H steps. With ADE(a, b) = (1/H) Σ_{i ≤ H} ‖(x, y)_a,i − (x, y)_b,i‖ (m):
//!
//! - **Diversity** = ADE(τ̂_0, τ̂_1): how different the two branches are. For B > 2 the mean
//!   over all branch pairs; undefined (`null`) for B = 1.
//! - **Reasoning–Action Alignment** = min_k ADE(τ̂_final, τ̂_k): how close the final action lies
//!   to at least one proposal.
//! - **Reasoning Quality** = (1/B) Σ_k ADE(τ̂_k, τ*): how good the proposals are.
//! - **Final-Action Quality** = ADE(τ̂_final, τ*) over the first H steps (not the 64-step ADE).
//!
//! A clip's value is the mean over its samples (as every metric in §4.1); a split's is the mean
//! over clips. The paper reports these for LCDrive with GT LWM, with and without RL; we compute
//! them for every latent row (pred or GT LWM).
use std::fmt::Write as _;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use crate::geometry::Pose2;

/// The paper's comparison horizon (K = 5 blocks of 10 steps).
pub const ANALYSIS_STEPS: usize = 50;

/// The four App.-B metrics (m) of one sample, one clip (mean over samples) or a split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Reasoning {
    /// Horizon H the ADEs are taken over, and branches B.
    pub steps: usize,
    pub branches: usize,
    /// `null` with a single branch.
    pub diversity: Option<f64>,
    pub alignment: f64,
    pub quality: f64,
    pub final_action: f64,
}

/// A split's means, over `clips` clips.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReasoningSummary {
    pub clips: usize,
    #[serde(flatten)]
    pub mean: Reasoning,
}

/// ADE over the first `h` steps (XY only).
pub fn ade_prefix(a: &[Pose2], b: &[Pose2], h: usize) -> f64 {
    crate::geometry::ade(&a[..h], &b[..h])
}

/// The metrics of one sample: `proposals[k]` is branch k's rollout (all the same length, 10·K),
/// `final_traj` and `gt` the 64-step final and expert trajectories.
pub fn of_sample(proposals: &[Vec<Pose2>], final_traj: &[Pose2], gt: &[Pose2]) -> Result<Reasoning> {
    let Some(first) = proposals.first() else { bail!("reasoning analysis: no proposal branches") };
    let h = first.len().min(ANALYSIS_STEPS);
    if h == 0 || proposals.iter().any(|p| p.len() != first.len()) {
        bail!("reasoning analysis: proposal rollouts must be non-empty and of one length");
    }
    if final_traj.len() < h || gt.len() < h {
        bail!("reasoning analysis: final ({}) or GT ({}) shorter than {h} steps", final_traj.len(), gt.len());
    }
    let b = proposals.len();
    let mut pairs = Vec::new();
    for i in 0..b {
        for j in i + 1..b {
            pairs.push(ade_prefix(&proposals[i], &proposals[j], h));
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let to_final: Vec<f64> = proposals.iter().map(|p| ade_prefix(final_traj, p, h)).collect();
    let to_gt: Vec<f64> = proposals.iter().map(|p| ade_prefix(p, gt, h)).collect();
    Ok(Reasoning {
        steps: h,
        branches: b,
        diversity: (!pairs.is_empty()).then(|| mean(&pairs)),
        alignment: to_final.iter().copied().fold(f64::INFINITY, f64::min),
        quality: mean(&to_gt),
        final_action: ade_prefix(final_traj, gt, h),
    })
}

/// The mean of several samples' (or clips') metrics; `None` for none. All must share H and B.
pub fn mean<'a>(rows: impl IntoIterator<Item = &'a Reasoning>) -> Result<Option<Reasoning>> {
    let rows: Vec<&Reasoning> = rows.into_iter().collect();
    let Some(r0) = rows.first() else { return Ok(None) };
    if rows.iter().any(|r| (r.steps, r.branches) != (r0.steps, r0.branches)) {
        bail!("reasoning analysis: rows with different horizons or branch counts cannot be averaged");
    }
    let n = rows.len() as f64;
    let m = |f: &dyn Fn(&Reasoning) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
    Ok(Some(Reasoning {
        steps: r0.steps,
        branches: r0.branches,
        diversity: r0.diversity.is_some().then(|| m(&|r| r.diversity.unwrap_or(f64::NAN))),
        alignment: m(&|r| r.alignment),
        quality: m(&|r| r.quality),
        final_action: m(&|r| r.final_action),
    }))
}

/// A split's summary over the clips that have the analysis.
pub fn summarise<'a>(rows: impl IntoIterator<Item = &'a Reasoning>) -> Result<Option<ReasoningSummary>> {
    let rows: Vec<&Reasoning> = rows.into_iter().collect();
    Ok(mean(rows.iter().copied())?.map(|mean| ReasoningSummary { clips: rows.len(), mean }))
}

/// The App.-B table, one column per row label (the paper's columns are No RL / With RL).
pub fn table(cols: &[(&str, &ReasoningSummary)]) -> String {
    let mut s = String::from("| Metric (ADE, m) |");
    for (name, r) in cols {
        let _ = write!(s, " {name} ({} clips, H = {}) |", r.clips, r.mean.steps);
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(cols.len()));
    s.push('\n');
    let rows: [(&str, &dyn Fn(&Reasoning) -> Option<f64>); 4] = [
        ("Reasoning Diversity", &|r| r.diversity),
        ("Reasoning–Action Alignment", &|r| Some(r.alignment)),
        ("Reasoning Quality", &|r| Some(r.quality)),
        ("Final-Action Quality", &|r| Some(r.final_action)),
    ];
    for (label, f) in rows {
        let _ = write!(s, "| {label} |");
        for (_, r) in cols {
            match f(&r.mean) {
                Some(v) => {
                    let _ = write!(s, " {v:.3} |");
                }
                None => s.push_str(" n/a |"),
            }
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` poses at x = 1 … n m, lateral offset `y`.
    fn line(n: usize, y: f64) -> Vec<Pose2> {
        (1..=n).map(|i| Pose2::new(i as f64, y, 0.0)).collect()
    }

    #[test]
    fn known_answers_on_parallel_lines() {
        let gt = line(64, 0.0);
        // The final trajectory is 0.5 m left for 50 steps, then wanders far off: only the first
        // 50 steps count.
        let mut fin = line(64, 0.5);
        for p in fin.iter_mut().skip(50) {
            p.y = 100.0;
        }
        let props = vec![line(50, 1.0), line(50, -3.0)];
        let r = of_sample(&props, &fin, &gt).unwrap();
        assert_eq!((r.steps, r.branches), (50, 2));
        assert!((r.diversity.unwrap() - 4.0).abs() < 1e-12);
        assert!((r.alignment - 0.5).abs() < 1e-12, "min(0.5, 3.5)");
        assert!((r.quality - 2.0).abs() < 1e-12, "(1 + 3) / 2");
        assert!((r.final_action - 0.5).abs() < 1e-12);
    }

    #[test]
    fn shallow_reasoning_uses_its_own_horizon_and_errors_grow_along_it() {
        // K = 2: 20-step proposals. Branch 0 drifts 0.1 m/step to the left (mean over 20 steps of
        // 0.1·i = 1.05 m), branch 1 equals GT; the final trajectory equals branch 0.
        let gt = line(64, 0.0);
        let drift: Vec<Pose2> = (1..=20).map(|i| Pose2::new(i as f64, 0.1 * i as f64, 0.0)).collect();
        let mut fin = gt.clone();
        fin[..20].copy_from_slice(&drift);
        let r = of_sample(&[drift.clone(), line(20, 0.0)], &fin, &gt).unwrap();
        assert_eq!(r.steps, 20);
        assert!((r.diversity.unwrap() - 1.05).abs() < 1e-12);
        assert!(r.alignment.abs() < 1e-12);
        assert!((r.quality - 0.525).abs() < 1e-12);
        assert!((r.final_action - 1.05).abs() < 1e-12);
    }

    #[test]
    fn branches_other_than_two_and_means() {
        let gt = line(64, 0.0);
        let fin = line(64, 0.0);
        let three = [line(50, 0.0), line(50, 1.0), line(50, 3.0)];
        let r = of_sample(&three, &fin, &gt).unwrap();
        // Pairs: 1, 3, 2 → mean 2.
        assert!((r.diversity.unwrap() - 2.0).abs() < 1e-12);
        assert!((r.quality - 4.0 / 3.0).abs() < 1e-12);
        let one = of_sample(&[line(50, 2.0)], &fin, &gt).unwrap();
        assert_eq!(one.diversity, None);
        assert!((one.alignment - 2.0).abs() < 1e-12);
        let a = of_sample(&[line(50, 1.0), line(50, -1.0)], &fin, &gt).unwrap();
        let b = of_sample(&[line(50, 2.0), line(50, 0.0)], &fin, &gt).unwrap();
        let s = summarise([&a, &b]).unwrap().unwrap();
        assert_eq!(s.clips, 2);
        assert!((s.mean.diversity.unwrap() - 2.0).abs() < 1e-12);
        assert!((s.mean.alignment - 0.5).abs() < 1e-12, "(1 + 0) / 2");
        assert!((s.mean.quality - 1.0).abs() < 1e-12, "(1 + 1) / 2");
        assert!(summarise([] as [&Reasoning; 0]).unwrap().is_none());
        assert!(mean([&a, &one]).is_err(), "B = 2 and B = 1 rows do not mix");
        let t = table(&[("latent", &s)]);
        assert!(t.contains("| Reasoning Diversity | 2.000 |") && t.contains("H = 50"), "{t}");
    }

    #[test]
    fn malformed_inputs_are_errors() {
        let gt = line(64, 0.0);
        assert!(of_sample(&[], &gt, &gt).is_err());
        assert!(of_sample(&[line(50, 0.0), line(40, 0.0)], &gt, &gt).is_err());
        assert!(of_sample(&[line(50, 0.0)], &gt[..30], &gt).is_err());
    }
}
