//! `[vla]`: the VLA's own knobs: token layout, reasoning depth and branches, extra heads.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// The VLA's own knobs (the backbone shapes come from `[model]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VlaConfig {
    /// Merge r×r neighbouring ViT patch tokens into one decoder token (fewer image tokens).
    pub image_merge: usize,
    /// Egomotion tokens (the 16 history samples are grouped evenly).
    pub ego_tokens: usize,
    /// Reasoning depth K: proposal blocks per branch (paper 5).
    pub k: usize,
    /// Reasoning branches B (paper 2).
    pub b: usize,
    /// Hidden width of the LWM head f_phi.
    pub lwm_head_hidden: usize,
    /// Largest B any checkpoint of this config may use ([BR_i] tokens reserved).
    pub max_branches: usize,
    /// Beyond the paper: give every ego token the clip's route command (left / straight /
    /// right, `RouteCommand` of the data layer) as a one-hot. Off reproduces the paper's
    /// inputs.
    pub route_command: bool,
    /// Diagnostic: `false` leaves the image tokens out of the layout (the policy sees only the
    /// ego history), to measure what the cameras add.
    pub cameras: bool,
    /// A regression head on the decoder state at [TRAJ] (64 poses, decoded as the privileged
    /// planners decode them) trained with this weight on its ADE beside the token CE; its val
    /// ADE is logged (`val_reg_ade`). 0: no head.
    pub regression_weight: f64,
    /// Diagnostic: train the regression head alone, without the token CE — what the inputs and
    /// the decoder allow without motion tokens.
    pub regression_only: bool,
}

impl Default for VlaConfig {
    fn default() -> Self {
        Self {
            image_merge: 2,
            ego_tokens: 4,
            k: 5,
            b: 2,
            lwm_head_hidden: 256,
            max_branches: 4,
            route_command: false,
            cameras: true,
            regression_weight: 0.0,
            regression_only: false,
        }
    }
}

impl VlaConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let v = self;
        check(v.image_merge > 0, "vla.image_merge", "must be > 0")?;
        check(
            v.regression_weight >= 0.0 && v.regression_weight.is_finite(),
            "vla.regression_weight",
            "must be >= 0",
        )?;
        check(
            !v.regression_only || v.regression_weight > 0.0,
            "vla.regression_only",
            "needs the regression head (vla.regression_weight > 0)",
        )?;
        check(
            v.ego_tokens > 0 && 16 % v.ego_tokens == 0,
            "vla.ego_tokens",
            "must divide the 16 history samples",
        )?;
        check((1..=6).contains(&v.k), "vla.k", "must be in 1..=6 (1 s blocks within the 6.4 s future)")?;
        check(v.b >= 1 && v.b <= v.max_branches, "vla.b", "must be in 1..=vla.max_branches")
    }
}
