//! A privileged planner's run directory: `privileged.json` (which inputs, the config it was
//! built from) next to the runner's `metrics.jsonl` and `checkpoints/`. It has no `run.json`:
//! it is no VLA, speaks no codebook and has no LWM.
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::model::privileged::{PrivilegedInputs, PrivilegedPlanner};

pub const PRIVILEGED_INFO: &str = "privileged.json";

/// What a privileged run directory holds, written when the run starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrivilegedRunInfo {
    pub inputs: PrivilegedInputs,
    /// The full config (TOML) the model was built from.
    pub config: String,
}

impl PrivilegedRunInfo {
    pub fn read(run: &Path) -> Result<Self> {
        let p = run.join(PRIVILEGED_INFO);
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("reading {} (is this a privileged run?)", p.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
    }

    pub fn config(&self) -> Result<Config> {
        Config::from_toml_str(&self.config, PRIVILEGED_INFO)
    }

    /// Refuse to resume `run` with other inputs than it was started with (the config is checked
    /// key by key against the checkpoint's).
    pub fn check_resumes(&self, run: &Path) -> Result<()> {
        if !run.join(PRIVILEGED_INFO).exists() {
            return Ok(());
        }
        let old = Self::read(run)?;
        if old.inputs != self.inputs {
            bail!(
                "{}: cannot resume this run with other inputs: run {} vs now {}",
                run.join(PRIVILEGED_INFO).display(),
                old.inputs.name(),
                self.inputs.name()
            );
        }
        Ok(())
    }
}

/// Whether `run` is a privileged planner's run directory.
pub fn is_privileged_run(run: &Path) -> bool {
    run.join(PRIVILEGED_INFO).is_file()
}

/// A fresh planner (seeded init) and the VarMap holding its parameters.
pub fn build(cfg: &Config, inputs: PrivilegedInputs, dev: &Device) -> Result<(VarMap, PrivilegedPlanner)> {
    let varmap = VarMap::new();
    let vb = crate::nn::params::seeded_varbuilder(&varmap, cfg.seed, dev);
    let planner = PrivilegedPlanner::new(&cfg.privileged, inputs, vb)?;
    Ok((varmap, planner))
}

/// A trained planner from its run directory (the config it was trained with), with the newest
/// checkpoint's weights and that checkpoint's step.
pub fn load(run: &Path, dev: &Device) -> Result<(PrivilegedPlanner, PrivilegedRunInfo, u64)> {
    let info = PrivilegedRunInfo::read(run)?;
    let cfg = info.config()?;
    let (varmap, planner) = build(&cfg, info.inputs, dev)?;
    let step = super::load_weights_from_run(&varmap, run, dev)?;
    Ok((planner, info, step))
}
