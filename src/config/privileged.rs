//! `[privileged]`: the privileged reference planners.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// The privileged reference planners (`lcdrive train privileged`): no camera; the
/// ground-truth ego history and, with `--inputs ego-agents`, the other road users' observed
/// history regress the future poses. Their steps, batch and schedule are `[train.stage0]`'s
/// (None's budget); only the peak learning rate is their own.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PrivilegedConfig {
    /// Width of the ego token and of the agent tokens.
    pub d: usize,
    /// N: nearest agents read, each over the 1.0 s history window of LWM_0.
    pub agents: usize,
    /// Attention heads of the agent encoder's temporal pooling and of the fusion.
    pub heads: usize,
    /// Residual MLP blocks of the ego encoder and of the per-agent encoder.
    pub mlp_blocks: usize,
    /// Fusion layers: the ego token attends to itself and every agent token, then an MLP (the
    /// ego-only planner keeps the MLPs).
    pub layers: usize,
    /// Feed-forward width as a multiple of `d`.
    pub ffn_mult: usize,
    /// Metres of loss per radian of heading error (the positions' loss is their ADE).
    pub yaw_weight: f64,
    /// Peak learning rate. Stage 0's 3e-3 suits the VLA; on the demo at 750 steps both inputs
    /// reached their lowest val ADE at 1e-3 (of 3e-4, 1e-3, 3e-3, 1e-2; 2 seeds; docs/PROVENANCE.md).
    pub lr: f64,
    /// Append the route command one-hot (as `vla.route_command`) to the ego history.
    pub route_command: bool,
}

impl Default for PrivilegedConfig {
    fn default() -> Self {
        Self {
            d: 64,
            agents: 32,
            heads: 4,
            mlp_blocks: 2,
            layers: 2,
            ffn_mult: 2,
            yaw_weight: 1.0,
            lr: 1e-3,
            route_command: false,
        }
    }
}

impl PrivilegedConfig {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    pub(super) fn validate(&self) -> Result<()> {
        let p = self;
        check(
            p.heads > 0 && p.d % p.heads == 0,
            "privileged.d",
            "must be a positive multiple of privileged.heads",
        )?;
        check(p.agents > 0, "privileged.agents", "must be > 0")?;
        check(p.layers > 0, "privileged.layers", "must be > 0")?;
        check(p.ffn_mult > 0, "privileged.ffn_mult", "must be > 0")?;
        check(p.yaw_weight >= 0.0 && p.yaw_weight.is_finite(), "privileged.yaw_weight", "must be >= 0")?;
        check(p.lr > 0.0 && p.lr.is_finite(), "privileged.lr", "must be a positive number")
    }
}
