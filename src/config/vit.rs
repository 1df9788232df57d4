//! `[vit]`: how the ViT is trained (its shape is `[model.vit]`).
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;
use super::train::RunConfig;

/// How the ViT is trained. The paper's starts from DINOv2; here it is pretrained once per
/// benchmark (`train vit`) on a BEV perception objective (`model::perception`), then
/// either frozen — its features computed once per clip and shared by every step — or trained
/// on with the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VitConfig {
    /// Train the ViT with the policy (end to end, from `--vit-dir` or from scratch). `false`
    /// freezes it: Stage 0 needs the pretrained ViT (`--vit-dir`), later stages inherit it.
    pub trainable: bool,
    /// BEV grid of the perception objective, in the ego frame of each camera frame's time:
    /// forward range (m).
    pub bev_range_m: f64,
    /// BEV grid half width (m).
    pub bev_half_width_m: f64,
    /// BEV grid square cell side (m).
    pub bev_cell_m: f64,
    /// Width of the BEV head's per-patch projection.
    pub head_dim: usize,
    /// Pretraining optimisation (`[vit.pretrain]`; its batch counts clips, every frame of each).
    pub pretrain: RunConfig,
}

impl Default for VitConfig {
    fn default() -> Self {
        Self {
            trainable: true,
            bev_range_m: 48.0,
            bev_half_width_m: 16.0,
            bev_cell_m: 2.0,
            head_dim: 16,
            pretrain: RunConfig {
                steps: 1500,
                batch: 32,
                lr: 1e-3,
                warmup: 20,
                min_lr_ratio: 0.05,
                log_every: 25,
                val_every: 500,
                checkpoint_every: 500,
                ..Default::default()
            },
        }
    }
}

impl VitConfig {
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    pub(super) fn validate(&self) -> Result<()> {
        let vt = self;
        vt.pretrain.validate("vit.pretrain")?;
        for (ok, key) in [
            (vt.bev_cell_m > 0.0 && vt.bev_cell_m.is_finite(), "vit.bev_cell_m"),
            (vt.bev_range_m >= vt.bev_cell_m, "vit.bev_range_m"),
            (vt.bev_half_width_m * 2.0 >= vt.bev_cell_m, "vit.bev_half_width_m"),
        ] {
            check(ok, key, "must be positive and hold at least one cell")?;
        }
        check(vt.head_dim > 0, "vit.head_dim", "must be > 0")
    }
}
