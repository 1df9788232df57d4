//! `[eval]` (the open-loop protocol) and `[sampling]` (how tokens are sampled everywhere).
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// How tokens are sampled everywhere (eval, the Stage-1 proposal bank, GRPO rollouts): paper
/// temperature 0.6, top-p 0.98. Samples per clip are `eval.samples`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SamplingConfig {
    /// Softmax temperature (0: greedy).
    pub temperature: f64,
    /// Nucleus: sample from the smallest set of tokens holding this much probability (1: all).
    pub top_p: f64,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self { temperature: 0.6, top_p: 0.98 }
    }
}

/// The open-loop evaluation protocol (paper §4.1).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Trajectories sampled per clip; every metric is averaged over them (paper: 6).
    pub samples: usize,
    /// Clips handed to a planner at once (model planners batch them).
    pub batch_size: usize,
    /// Whose ego box OffRoad, Coll and Corner Dist use.
    pub ego_box: EgoBoxRule,
    /// A clip is *interactive* when its agent dependence (the expert's ADE, m, between the real
    /// future and the one re-simulated with the other road users hidden) exceeds this. Every
    /// evaluation table has an Interactive row over those clips; `data synth` records the
    /// fraction per category in the manifest and `data inspect` prints it.
    pub interactive_threshold_m: f64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self { samples: 6, batch_size: 32, ego_box: EgoBoxRule::Clip, interactive_threshold_m: 1.0 }
    }
}

/// Which ego footprint the metrics put on the predicted and logged poses.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum EgoBoxRule {
    /// Each clip's own `ego_dims` (the vehicle that recorded it; the importer writes the real
    /// one), so ground truth never collides because of a box that is not the car's.
    Clip,
    /// The `[ego]` box for every clip, e.g. to score foreign data with NAVSIM's box.
    Config,
}

impl SamplingConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let sm = self;
        check(sm.temperature >= 0.0, "sampling.temperature", "must be >= 0")?;
        check(sm.top_p > 0.0 && sm.top_p <= 1.0, "sampling.top_p", "must be in (0, 1]")
    }
}

impl EvalConfig {
    pub(super) fn validate(&self) -> Result<()> {
        check(self.samples > 0, "eval.samples", "must be > 0")?;
        check(self.batch_size > 0, "eval.batch_size", "must be > 0")?;
        let t = self.interactive_threshold_m;
        check(t >= 0.0 && t.is_finite(), "eval.interactive_threshold_m", "must be a finite number ≥ 0")
    }
}
