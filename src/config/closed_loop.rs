//! `[closed_loop]`: closed-loop evaluation in the synthetic world.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// Closed-loop evaluation in the synthetic world (`lcdrive sim`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ClosedLoopConfig {
    /// Replans per second; the ego follows the last plan in between. Must divide 10.
    pub replan_hz: usize,
    /// Simulated time after t0 (s, a multiple of 0.1; 6.4 is a clip's future).
    pub horizon_s: f64,
    /// TTC: how far ahead (s) ego and agents are extrapolated at constant velocity.
    pub ttc_s: f64,
    /// Ego progress counts as full when neither the driver nor the expert gets this far (m).
    pub min_progress_m: f64,
    /// How the ego moves along a plan: `tracker` (NAVSIM's LQR tracker on a kinematic bicycle)
    /// or `follow` (the rear axle put on the plan's poses).
    pub ego: SimEgo,
}

/// How a closed-loop ego moves along its plan.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum SimEgo {
    #[default]
    Tracker,
    Follow,
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        Self { replan_hz: 2, horizon_s: 6.4, ttc_s: 1.0, min_progress_m: 5.0, ego: SimEgo::Tracker }
    }
}

impl ClosedLoopConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let cl = self;
        check(
            cl.replan_hz > 0 && 10 % cl.replan_hz == 0,
            "closed_loop.replan_hz",
            "must divide 10 (1, 2, 5 or 10)",
        )?;
        let steps = cl.horizon_s * 10.0;
        check(
            steps >= 0.5 && (steps - steps.round()).abs() < 1e-6 && cl.horizon_s <= 600.0,
            "closed_loop.horizon_s",
            "must be a multiple of 0.1 s in [0.1, 600]",
        )?;
        check(cl.ttc_s >= 0.1 && cl.ttc_s <= 10.0, "closed_loop.ttc_s", "must be in [0.1, 10]")?;
        check(cl.min_progress_m >= 0.0, "closed_loop.min_progress_m", "must be >= 0")
    }
}
