//! `[reproduce]`: what the main job produces.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// The main job (`lcdrive reproduce`): which seeds, sweep points and pictures it produces.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReproduceConfig {
    /// Seeds of the headline rows (None, LWM0-only*, Latent CoT, LCDrive, the privileged pair):
    /// the master seed and the next `seeds - 1` (see `seed_scope`).
    pub seeds: usize,
    /// (K, B) points of the App.-C sweep (Stage 1, GT LWM, no RL) besides the main (vla.k, vla.b).
    pub kb_sweep: Vec<[usize; 2]>,
    /// Processes each model evaluation is split over (`eval --shard i/n`), run side by side.
    pub eval_shards: usize,
    /// Clips timed at batch 1 per model row (`eval --latency`).
    pub latency_clips: usize,
    /// Clips per scenario category drawn by `lcdrive viz eval` (Fig. 4).
    pub viz_per_scenario: usize,
    /// Processes run side by side (independent steps, eval shards), each with an equal share of
    /// the threads; 0: one per core. The demo's small models are bound by per-op overhead, so
    /// one thread per process and several processes use a multi-core CPU best.
    pub jobs: usize,
    /// Also train None, LWM0-only* and Text CoT (every seed) for as many Stage-0 steps as the
    /// reasoning rows' Stage 0 + Stage 1: the matched-budget rows the claims compare against.
    pub matched_baselines: bool,
    /// Also drive the reference drivers and the headline rows closed loop (`lcdrive sim`, first
    /// seed, the evaluation split).
    pub closed_loop: bool,
    /// What a seed changes: `all` (its own synthetic benchmark, codebook, LWM pretraining,
    /// training and evaluation sampling) or `training` (the master seed's benchmark, codebook
    /// and LWM encoder are shared; only training and sampling change).
    pub seed_scope: SeedScope,
    /// Also train Text CoT at the matched budget on rationales of only what each clip shows at
    /// t0 (`text.rationale = "observable"`), every seed.
    pub observable_text: bool,
    /// Also train None (first seed) for as many Stage-0 steps as give it the decoder tokens of
    /// Latent CoT's Stage 0 + Stage 1 (a latent sequence is longer than None's): the second view
    /// of a matched budget. Off in the demo, whose 45 minutes do not hold it.
    pub tokens_matched_baseline: bool,
    /// Evaluate every seed's Latent CoT* again under each usage ablation (`eval --ablate`) for
    /// RESULTS.md's "Does the action use the reasoning?" (no training: four more evaluations).
    pub usage_ablations: bool,
}

/// What a seed of `lcdrive reproduce` replicates.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum SeedScope {
    All,
    Training,
}

impl Default for ReproduceConfig {
    fn default() -> Self {
        Self {
            seeds: 2,
            kb_sweep: vec![[1, 2], [2, 2], [3, 2], [5, 1]],
            eval_shards: 1,
            latency_clips: 20,
            viz_per_scenario: 2,
            jobs: 0,
            matched_baselines: true,
            closed_loop: true,
            seed_scope: SeedScope::All,
            observable_text: true,
            tokens_matched_baseline: false,
            usage_ablations: true,
        }
    }
}

impl ReproduceConfig {
    /// `max_branches`: `vla.max_branches`, the largest B a sweep point may use.
    pub(super) fn validate(&self, max_branches: usize) -> Result<()> {
        let r = self;
        check(r.seeds >= 1, "reproduce.seeds", "must be >= 1")?;
        check(r.eval_shards >= 1, "reproduce.eval_shards", "must be >= 1")?;
        for &[k, b] in &r.kb_sweep {
            check(
                (1..=6).contains(&k) && b >= 1 && b <= max_branches,
                "reproduce.kb_sweep",
                "each [K, B] needs K in 1..=6 and B in 1..=vla.max_branches",
            )?;
        }
        Ok(())
    }
}
