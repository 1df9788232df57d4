//! `[train]` and its `[train.stage0]` / `[train.stage1]` / `[train.stage2]` schedules; `RunConfig`
//! is every stage's optimisation block (also `[lwm.pretrain]`, `[vit.pretrain]`).
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// Optimisation knobs of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Clips per micro-batch.
    pub batch: usize,
    /// Micro-batches per optimiser step (gradient accumulation).
    pub accum: usize,
    /// Peak learning rate (after warmup; cosine decay to `min_lr_ratio` × it).
    pub lr: f64,
    /// Linear warmup (optimiser steps).
    pub warmup: usize,
    /// Floor of the cosine schedule, as a fraction of the peak lr.
    pub min_lr_ratio: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip (≤ 0 disables).
    pub grad_clip: f64,
    /// Log the training loss every this many steps.
    pub log_every: usize,
    /// Validation every this many steps (0: only at the end).
    pub val_every: usize,
    /// Checkpoint every this many steps (and always at the end).
    pub checkpoint_every: usize,
    /// Scheduled checkpoints kept: each new one prunes all but the newest this many.
    pub keep_checkpoints: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            steps: 200,
            batch: 8,
            accum: 1,
            lr: 1e-3,
            warmup: 20,
            min_lr_ratio: 0.1,
            weight_decay: 0.01,
            grad_clip: 1.0,
            log_every: 10,
            val_every: 100,
            checkpoint_every: 100,
            keep_checkpoints: 2,
        }
    }
}

impl RunConfig {
    pub fn validate(&self, key: &str) -> Result<()> {
        let bad = |f: &str, m: &str| anyhow::anyhow!("key `{key}.{f}`: {m}");
        if self.batch == 0 {
            return Err(bad("batch", "must be > 0"));
        }
        if self.accum == 0 {
            return Err(bad("accum", "must be > 0"));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(bad("lr", "must be a positive number"));
        }
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return Err(bad("min_lr_ratio", "must be in [0, 1]"));
        }
        if self.log_every == 0 || self.checkpoint_every == 0 {
            return Err(bad("log_every", "log_every and checkpoint_every must be > 0"));
        }
        Ok(())
    }
}

/// Stage 0 / 1 / 2 optimisation and the Stage-1 objective (paper §3.3, §4.1 "Implementation").
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Stage 0 (non-reasoning SFT) schedule.
    pub stage0: RunConfig,
    /// Stage 1 (latent-CoT cold start) schedule.
    pub stage1: RunConfig,
    /// Stage 2 (GRPO) schedule; its batch counts clips, each with `grpo.group` completions.
    pub stage2: RunConfig,
    /// λ of the Stage-1 loss L_token + λ·L_lwm (paper 0.1).
    pub lambda_lwm: f64,
    /// How L_lwm reduces the squared error over a clip's LWM states (docs/reasoning.md).
    pub lwm_loss: LwmLoss,
    /// Weight of the proposal tokens' CE in Stage 1's L_token (paper 1; 0: the proposals are fed
    /// but not imitated, the control for what imitating the teacher's samples costs).
    pub proposal_ce_weight: f64,
    /// Detach the LWM targets inside the MSE (the encoder still trains through the LWM inputs).
    pub stop_grad_targets: bool,
    /// Train the LWM encoder and compressor jointly with the VLA (paper: yes, in Stage 1).
    pub train_lwm: bool,
    /// Validation clips (0: the whole val split).
    pub val_clips: usize,
    /// Validation batch (clips).
    pub val_batch: usize,
    /// Stage 0/1 validation also decodes a greedy plan (f_phi's LWM) for the first this many
    /// validation clips and logs its ADE (`val_ade`, the learning curve); 0: off.
    pub val_ade_clips: usize,
    /// Stage 0/1 teacher forcing: each final-action token fed as an input is replaced by a
    /// uniformly drawn code with this probability (the targets stay the ground truth), so the
    /// policy cannot lean on copying its previous tokens (exposure bias). 0: off (the paper).
    pub token_noise: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            stage0: RunConfig::default(),
            stage1: RunConfig::default(),
            // Paper: lr 1e-6; 4 clips × G 8 = the 32 completions per update of `[grpo]`.
            stage2: RunConfig { lr: 1e-6, batch: 4, ..Default::default() },
            lambda_lwm: 0.1,
            proposal_ce_weight: 1.0,
            lwm_loss: LwmLoss::Mean,
            stop_grad_targets: true,
            train_lwm: true,
            val_clips: 0,
            val_batch: 16,
            val_ade_clips: 32,
            token_noise: 0.0,
        }
    }
}

impl TrainConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let t = self;
        t.stage0.validate("train.stage0")?;
        t.stage1.validate("train.stage1")?;
        t.stage2.validate("train.stage2")?;
        check(t.lambda_lwm >= 0.0, "train.lambda_lwm", "must be >= 0")?;
        check(
            t.proposal_ce_weight >= 0.0 && t.proposal_ce_weight.is_finite(),
            "train.proposal_ce_weight",
            "must be a finite number >= 0",
        )?;
        check((0.0..1.0).contains(&t.token_noise), "train.token_noise", "must be in [0, 1)")?;
        check(t.val_batch > 0, "train.val_batch", "must be > 0")
    }
}

/// The reduction of the Stage-1 LWM loss over a clip's states (LWM_0 and every LWM_{t+1}), each
/// M·d_lwm numbers; both are then averaged over the clips of the batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LwmLoss {
    /// The mean squared error over every number of every state.
    Mean,
    /// The paper's Σ_states ‖LWM − LWM̃‖²: the squared error summed over every number of every
    /// state (S·M·d_lwm times the mean).
    Sum,
}
