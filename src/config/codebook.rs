//! `[codebook]`: the trajectory tokenizer's k-means.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// The trajectory codebook (paper §3.1 "Trajectory Tokenizer"): k-means over Δ-poses.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CodebookConfig {
    /// Number of codes, including the explicit zero-motion code 0.
    pub k: usize,
    /// Metres per radian of Δψ in the clustering and encoding distance. 5 m ≈ the distance from
    /// the rear axle to the footprint's front corners, so a yaw error weighs what it moves a corner.
    pub yaw_scale: f64,
    /// Lloyd iteration budget.
    pub max_iters: usize,
    /// Stop when the summed squared centre shift is ≤ `tol` × the data's mean per-axis variance
    /// (scikit-learn's rule); 0 runs until the assignment stops changing or the budget ends.
    pub tol: f64,
}

impl Default for CodebookConfig {
    fn default() -> Self {
        Self { k: 1024, yaw_scale: 5.0, max_iters: 100, tol: 1e-4 }
    }
}

impl CodebookConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let k = self;
        check(k.k >= 2, "codebook.k", "must be >= 2 (code 0 is the zero-motion code)")?;
        check(k.yaw_scale.is_finite() && k.yaw_scale > 0.0, "codebook.yaw_scale", "must be > 0")?;
        check(k.max_iters > 0, "codebook.max_iters", "must be > 0")?;
        check(k.tol.is_finite() && k.tol >= 0.0, "codebook.tol", "must be >= 0")
    }
}
