//! The latent world model (paper §3.1 "Latent World Model", App. A.1–A.2): the N nearest agents
//! of a 1.0 s window → per-agent tokens ([`AgentEncoder`]) → M LWM tokens ([`Compressor`]).
//!
//! - [`features`]: agent selection and per-timestep features, the LWM_0 history window;
//! - [`targets`]: action-conditioned targets (GT boxes re-centred along a proposal block);
//! - [`forecast`]: the forecasting head that pretrains the encoder (`lcdrive train lwm`);
//! - [`boxes`]: decoding the nearest agents' boxes from the LWM tokens (the probe, and an optional
//!   auxiliary pretraining objective).
pub mod boxes;
pub mod compressor;
pub mod encoder;
pub mod features;
pub mod forecast;
pub mod layers;
pub mod targets;

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

pub use compressor::Compressor;
pub use encoder::AgentEncoder;
pub use features::{Window, WindowBatch};

use crate::config::LwmConfig;

/// Agent encoder + compressor: what Stage 1 loads and keeps training.
pub struct LatentWorldModel {
    pub encoder: AgentEncoder,
    pub compressor: Compressor,
    pub cfg: LwmConfig,
}

impl LatentWorldModel {
    /// Parameters live under `encoder.*` and `compressor.*` of `vb` (by convention `vb.pp(PREFIX)`).
    pub fn new(cfg: &LwmConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            encoder: AgentEncoder::new(cfg, vb.pp("encoder"))?,
            compressor: Compressor::new(cfg, vb.pp("compressor"))?,
            cfg: cfg.clone(),
        })
    }

    /// Agent tokens `[B, S, d]` (S = `w.slots()`) and LWM tokens `[B, M, d]`.
    pub fn forward(&self, w: &WindowBatch) -> candle_core::Result<(Tensor, Tensor)> {
        let agents = self.encoder.forward(w)?;
        let lwm = self.compressor.forward(&agents, &w.agent_valid)?;
        Ok((agents, lwm))
    }

    /// LWM tokens `[B, M, d]`.
    pub fn encode(&self, w: &WindowBatch) -> candle_core::Result<Tensor> {
        Ok(self.forward(w)?.1)
    }

    /// Build an LWM under [`PREFIX`] in `varmap` and fill it from `dir` (as [`Self::save`] wrote
    /// it). Its variables stay trainable (Stage 1 keeps optimising them).
    pub fn load(dir: &Path, varmap: &VarMap, dev: &Device) -> Result<Self> {
        let cfg = Self::load_config(dir)?;
        let model = Self::new(&cfg, crate::nn::params::seeded_varbuilder(varmap, 0, dev).pp(PREFIX))?;
        Self::load_weights(dir, varmap)?;
        Ok(model)
    }

    /// The config saved next to the weights.
    pub fn load_config(dir: &Path) -> Result<LwmConfig> {
        let p = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
    }

    /// Fill the `lwm.*` variables of `varmap` (an LWM built under [`PREFIX`], possibly inside a
    /// larger model) from `dir`.
    pub fn load_weights(dir: &Path, varmap: &VarMap) -> Result<()> {
        crate::nn::params::load_params(&dir.join(WEIGHTS_FILE), &lwm_params(varmap)).map(|_| ())
    }

    /// Save the `lwm.*` variables of `varmap` (names without the prefix) and the config, atomically.
    pub fn save(&self, dir: &Path, varmap: &VarMap) -> Result<()> {
        let meta = std::collections::HashMap::from([("format".to_string(), "lcdrive-lwm-1".to_string())]);
        crate::nn::params::save_params(&dir.join(WEIGHTS_FILE), &lwm_params(varmap), &meta)?;
        crate::fsutil::atomic_write(
            &dir.join(CONFIG_FILE),
            serde_json::to_string_pretty(&self.cfg)?.as_bytes(),
        )
    }
}

/// The LWM's variables in `varmap`, sorted, with the `lwm.` prefix stripped.
pub fn lwm_params(varmap: &VarMap) -> crate::nn::params::Params {
    let pre = format!("{PREFIX}.");
    crate::nn::params::sorted_params(varmap)
        .into_iter()
        .filter_map(|(n, v)| n.strip_prefix(&pre).map(|s| (s.to_string(), v)))
        .collect()
}

/// The variable prefix an LWM lives under in a larger model's VarMap (`lwm.encoder.*`, …).
pub const PREFIX: &str = "lwm";
pub const WEIGHTS_FILE: &str = "lwm.safetensors";
pub const CONFIG_FILE: &str = "lwm_config.json";

#[cfg(test)]
pub(crate) mod tests;
