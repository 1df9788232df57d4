//! `[lwm]`: the latent world model, its pretraining and probe; `LwmSource`, where LWM tokens come
//! from during generation.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;
use super::train::RunConfig;

/// Where LWM tokens come from during generation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LwmSource {
    /// f_phi's predictions (the deployable model).
    Pred,
    /// The encoder over GT boxes, re-centred along the model's own proposals (oracle rows, *).
    Gt,
}

impl LwmSource {
    /// The name in configs and on the command line.
    pub fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self).expect("every source has a name").get_name().to_string()
    }
}

/// The latent world model (paper App. A.1) and its encoder pretraining (`train lwm`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LwmConfig {
    /// Width of agent tokens and LWM tokens.
    pub d_lwm: usize,
    /// N: nearest agents encoded per window (paper 64).
    pub agents: usize,
    /// M: LWM tokens per window (paper 2).
    pub queries: usize,
    /// Residual MLP blocks of the per-agent temporal encoder.
    pub mlp_blocks: usize,
    /// Applications of the (parameter-shared) compressor layer (paper 4).
    pub compressor_layers: usize,
    /// Attention heads of the temporal pooling and the compressor (paper 8).
    pub heads: usize,
    /// Feed-forward width as a multiple of d_lwm.
    pub ffn_mult: usize,
    /// Pretraining forecast horizon in 0.1 s steps (from the window's last frame).
    pub horizon: usize,
    /// Pretraining optimisation (`[lwm.pretrain]`; its batch counts windows, 4 per clip).
    pub pretrain: RunConfig,
    /// Beyond the paper: weight of an auxiliary pretraining loss that decodes the `probe_agents`
    /// nearest agents' boxes from the M LWM tokens alone (`lwm::boxes`). 0 pretrains by
    /// forecasting only, as the paper does; its forecasting head reads each agent's own token, so
    /// nothing there makes the two LWM tokens keep the agents.
    pub box_weight: f64,
    /// Probe (LWM tokens → the nearest agents' boxes, `train lwm`): agents decoded.
    pub probe_agents: usize,
    /// Probe optimiser steps.
    pub probe_steps: usize,
    /// Probe learning rate.
    pub probe_lr: f64,
    /// Where the ego starts each proposal block of the action-conditioned LWM targets (Stage 1,
    /// and GT LWM at evaluation).
    pub target_anchor: TargetAnchor,
}

/// The ego pose a proposal block's LWM target starts from (docs/reasoning.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TargetAnchor {
    /// The GT ego pose at the block's start (paper App. A.2): a proposal's drift is erased.
    Gt,
    /// Where the proposal itself has put the ego: its blocks integrated from t0, so each
    /// block's tokens see the road users from that proposal's own position.
    Proposal,
}

impl Default for LwmConfig {
    fn default() -> Self {
        Self {
            d_lwm: 128,
            agents: 64,
            queries: 2,
            mlp_blocks: 2,
            compressor_layers: 4,
            heads: 8,
            ffn_mult: 4,
            horizon: 30,
            pretrain: RunConfig {
                steps: 2000,
                batch: 32,
                lr: 1e-3,
                warmup: 100,
                min_lr_ratio: 0.05,
                log_every: 50,
                val_every: 500,
                checkpoint_every: 500,
                ..Default::default()
            },
            box_weight: 0.0,
            probe_agents: 8,
            probe_steps: 1000,
            probe_lr: 1e-3,
            target_anchor: TargetAnchor::Gt,
        }
    }
}

impl LwmConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let l = self;
        check(
            l.heads > 0 && l.d_lwm % l.heads == 0,
            "lwm.d_lwm",
            "must be a positive multiple of lwm.heads",
        )?;
        check(l.agents > 0, "lwm.agents", "must be > 0")?;
        check(l.queries > 0, "lwm.queries", "must be > 0")?;
        check(l.compressor_layers > 0, "lwm.compressor_layers", "must be > 0")?;
        check(l.ffn_mult > 0, "lwm.ffn_mult", "must be > 0")?;
        l.pretrain.validate("lwm.pretrain")?;
        check(l.probe_lr > 0.0, "lwm.probe_lr", "must be > 0")?;
        check(l.box_weight >= 0.0 && l.box_weight.is_finite(), "lwm.box_weight", "must be finite and >= 0")?;
        // The last pretraining window ends at t0 + 3 s; its forecast must stay inside the clip.
        check((1..=34).contains(&l.horizon), "lwm.horizon", "must be in 1..=34 steps")?;
        check(
            l.probe_agents > 0 && l.probe_agents <= l.agents,
            "lwm.probe_agents",
            "must be in 1..=lwm.agents",
        )
    }
}
