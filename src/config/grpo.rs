//! `[grpo]`: Stage 2's group, loss normalisation and rollouts.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;
use super::lwm::LwmSource;

/// How the GRPO loss is normalised (see `train::grpo`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum GrpoNorm {
    /// The paper's −(1/G) Σ_j A_j Σ_t log π: sum over a completion's tokens, mean over completions.
    Sum,
    /// Additionally divided by the tokens per completion (= TRL's seq-mean and token-mean here,
    /// since every completion of a layout has the same length).
    Token,
}

/// Stage 2 (GRPO, paper §3.3); the optimisation schedule is `[train.stage2]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GrpoConfig {
    /// Completions per training clip, G (paper 8).
    pub group: usize,
    /// Completions per optimiser step (paper 32): `train.stage2.batch × accum × group`.
    pub completions_per_update: usize,
    /// How the loss is normalised: `sum` (the paper's, over a completion's tokens) or
    /// `token` (also divided by the tokens per completion).
    pub normalize: GrpoNorm,
    /// Divide the centred advantage by the group's std (original GRPO); the paper does not.
    pub std_advantage: bool,
    /// β of a k3 KL term against the frozen Stage-1 init (paper: none).
    pub kl_coef: f64,
    /// Where rollout LWM tokens come from: `pred` (f_phi) or `gt` (the encoder over GT boxes).
    pub lwm: LwmSource,
    /// Rollout softmax temperature; 1.0 with `top_p` 1.0 samples π itself (the on-policy case
    /// the loss assumes).
    pub temperature: f64,
    /// Rollout nucleus (1: all tokens).
    pub top_p: f64,
}

impl Default for GrpoConfig {
    fn default() -> Self {
        Self {
            group: 8,
            completions_per_update: 32,
            normalize: GrpoNorm::Sum,
            std_advantage: false,
            kl_coef: 0.0,
            lwm: LwmSource::Pred,
            temperature: 1.0,
            top_p: 1.0,
        }
    }
}

impl GrpoConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let g = self;
        check(g.group >= 2, "grpo.group", "must be >= 2 (advantages are relative to the group)")?;
        check(
            g.completions_per_update >= g.group && g.completions_per_update % g.group == 0,
            "grpo.completions_per_update",
            "must be a positive multiple of grpo.group",
        )?;
        check(g.kl_coef >= 0.0 && g.kl_coef.is_finite(), "grpo.kl_coef", "must be >= 0")?;
        check(g.temperature > 0.0 && g.temperature.is_finite(), "grpo.temperature", "must be > 0")?;
        check(g.top_p > 0.0 && g.top_p <= 1.0, "grpo.top_p", "must be in (0, 1]")
    }
}
