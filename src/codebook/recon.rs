//! The reconstruction report: GT → codes → trajectory on a split. Its errors are the floor every
//! model row sits above (a model that picks the best code at every step reaches exactly this).
use std::fmt;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::Codebook;
use crate::data::Clip;
use crate::geometry::Pose2;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReconReport {
    pub clips: usize,
    /// Mean over clips of the mean L2 over the 64 steps (m).
    pub ade: f64,
    /// Mean over clips of the L2 at step 64 (m).
    pub fde: f64,
    /// Largest L2 at any step of any clip (m), and the clip it occurs in.
    pub max_error: f64,
    pub max_error_clip: String,
    /// Mean absolute yaw error over all steps (rad).
    pub yaw_error: f64,
    /// Distinct codes the split's encodings use.
    pub codes_used: usize,
    pub k: usize,
    /// Codes no training point was assigned to.
    pub dead_codes: usize,
}

impl ReconReport {
    pub fn compute(cb: &Codebook, clips: &[Clip]) -> ReconReport {
        let rows: Vec<(Vec<u32>, f64, f64, f64, f64)> = clips
            .par_iter()
            .map(|c| {
                let gt = c.future_poses();
                let codes = cb.encode(&Pose2::IDENTITY, &gt);
                let rec = cb.decode(&Pose2::IDENTITY, &codes).expect("encode yields valid codes");
                let errs: Vec<f64> = rec.iter().zip(&gt).map(|(a, b)| (a.x - b.x).hypot(a.y - b.y)).collect();
                let yaw: f64 =
                    rec.iter().zip(&gt).map(|(a, b)| crate::geometry::wrap_angle(a.yaw - b.yaw).abs()).sum();
                let max = errs.iter().cloned().fold(0.0, f64::max);
                (codes, crate::geometry::ade(&rec, &gt), errs[errs.len() - 1], max, yaw)
            })
            .collect();
        let n = clips.len().max(1) as f64;
        let mut used = vec![false; cb.k()];
        let (mut max_error, mut max_error_clip) = (0.0, String::new());
        for (r, c) in rows.iter().zip(clips) {
            for &code in &r.0 {
                used[code as usize] = true;
            }
            if r.3 > max_error {
                max_error = r.3;
                max_error_clip = c.id.clone();
            }
        }
        let steps: usize = rows.iter().map(|r| r.0.len()).sum();
        ReconReport {
            clips: clips.len(),
            ade: rows.iter().map(|r| r.1).sum::<f64>() / n,
            fde: rows.iter().map(|r| r.2).sum::<f64>() / n,
            max_error,
            max_error_clip,
            yaw_error: rows.iter().map(|r| r.4).sum::<f64>() / steps.max(1) as f64,
            codes_used: used.iter().filter(|&&u| u).count(),
            k: cb.k(),
            dead_codes: cb.meta.counts.iter().filter(|&&c| c == 0).count(),
        }
    }
}

impl fmt::Display for ReconReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "reconstruction GT → codes → trajectory over {} clips (closed-loop encode):",
            self.clips
        )?;
        writeln!(
            f,
            "  ADE {:.4} m   FDE {:.4} m   max error {:.4} m (clip {})",
            self.ade, self.fde, self.max_error, self.max_error_clip
        )?;
        writeln!(f, "  mean |yaw error| {:.5} rad", self.yaw_error)?;
        write!(
            f,
            "  codes used {} / {}; dead codes (no training point) {}",
            self.codes_used, self.k, self.dead_codes
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codebook::{tests::toy_clips, training_deltas};
    use crate::config::CodebookConfig;

    #[test]
    fn more_codes_reconstruct_better() {
        let clips = toy_clips();
        let d = training_deltas(&clips);
        let rep = |k| {
            let cfg = CodebookConfig { k, yaw_scale: 5.0, max_iters: 50, tol: 0.0 };
            ReconReport::compute(&Codebook::fit(&d, &cfg, 0).unwrap(), &clips)
        };
        let (small, large) = (rep(4), rep(64));
        assert!(large.ade < small.ade && large.fde < small.fde, "{small:?}\n{large:?}");
        assert!(large.ade < 0.05, "{large}");
        assert!(large.max_error >= large.fde && large.codes_used <= 64 && large.codes_used > 4);
        assert_eq!(large.clips, clips.len());
    }
}
