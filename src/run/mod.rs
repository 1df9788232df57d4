//! A run directory and the model it holds: build the VLA (+ LWM) from a config, record what the
//! model is (`run.json`), and rebuild a trained model from its directory. Training writes runs;
//! evaluation, reports and the main job read them.
//!
//! Run directory: `run.json`, `metrics.jsonl`, `checkpoints/step_*/` ([`checkpoint`]), and for a
//! Stage-0 run used as a teacher `proposal_bank/*.safetensors`. A privileged reference planner's
//! run holds `privileged.json` instead of `run.json` ([`privileged`]).

pub mod checkpoint;
pub mod privileged;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::codebook::Codebook;
use crate::config::Config;
use crate::data::Clip;
use crate::lwm::LatentWorldModel;
use crate::model::sequence::Variant;
use crate::model::vla::{Vla, VlaSpec};

/// What a run directory holds, written when the run starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunInfo {
    /// `0`, `1` or `2`.
    pub stage: String,
    pub variant: Variant,
    /// The codebook the model speaks (absolute path) and its data hash.
    pub codebook: PathBuf,
    pub codebook_hash: String,
    /// Image geometry the model was built for.
    pub images_per_clip: usize,
    pub image_hw: (usize, usize),
    /// The full config (TOML) the model was built from.
    pub config: String,
    /// The run this one was initialised from, if any.
    pub init: Option<PathBuf>,
}

pub const RUN_INFO: &str = "run.json";

impl RunInfo {
    pub fn read(run: &Path) -> Result<Self> {
        let p = run.join(RUN_INFO);
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("reading {} (is this a run directory?)", p.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
    }

    pub fn config(&self) -> Result<Config> {
        Config::from_toml_str(&self.config, "run.json")
    }

    /// Refuse to resume the run in `run` as another model than the one its `run.json` records:
    /// another stage or variant, another codebook, another image geometry. (The config is checked
    /// key by key against the checkpoint's.) A run without `run.json` has nothing to compare.
    pub fn check_resumes(&self, run: &Path) -> Result<()> {
        if !run.join(RUN_INFO).exists() {
            return Ok(());
        }
        let old = RunInfo::read(run)?;
        let mut diffs = Vec::new();
        let mut differ = |what: &str, then: String, now: String| {
            if then != now {
                diffs.push(format!("{what}: run {then} vs now {now}"));
            }
        };
        differ("stage", old.stage.clone(), self.stage.clone());
        differ("variant", old.variant.name().into(), self.variant.name().into());
        if old.codebook_hash != self.codebook_hash {
            differ(
                "codebook",
                format!("{} (data hash {})", old.codebook.display(), old.codebook_hash),
                format!("{} (data hash {})", self.codebook.display(), self.codebook_hash),
            );
        }
        differ("images per clip", old.images_per_clip.to_string(), self.images_per_clip.to_string());
        differ("image size", format!("{:?}", old.image_hw), format!("{:?}", self.image_hw));
        if !diffs.is_empty() {
            bail!(
                "{}: cannot resume this run as another model: {}",
                run.join(RUN_INFO).display(),
                diffs.join("; ")
            );
        }
        Ok(())
    }
}

/// A VLA and its LWM in one VarMap (Stage 1 trains both).
pub struct Model {
    pub varmap: VarMap,
    pub vla: Vla,
    pub lwm: LatentWorldModel,
}

pub fn device(cfg: &Config) -> Result<Device> {
    Ok(cfg.model.device.open()?)
}

/// Cameras × frames and image size of a split (every clip must match the first).
pub fn image_geometry(clips: &[Clip], what: &str) -> Result<(usize, (usize, usize))> {
    let c = clips.first().with_context(|| format!("{what}: no clips"))?;
    let cam = c.cameras.as_ref().with_context(|| {
        format!("{what}: clip {}: field camera: missing (the VLA needs camera frames)", c.id)
    })?;
    Ok((cam.cameras * cam.frames, (cam.height, cam.width)))
}

pub fn spec(cfg: &Config, codes: usize, images_per_clip: usize, image_hw: (usize, usize)) -> VlaSpec {
    VlaSpec {
        vla: cfg.vla.clone(),
        decoder: cfg.model.decoder.clone(),
        vit: cfg.model.vit.clone(),
        codes,
        d_lwm: cfg.lwm.d_lwm,
        m: cfg.lwm.queries,
        images_per_clip,
        image_hw,
        text_vocab: 0,
        dtype: cfg.model.dtype.dtype(),
    }
}

/// Optimiser steps along the chain of runs that made `run`: its newest checkpoint's step plus,
/// through each `init`, those of the runs it started from (LWM pretraining, shared by every LWM
/// row, is not counted). `None` when a run of the chain is gone.
pub fn training_steps(run: &Path) -> Option<u64> {
    let mut total = 0;
    let mut cur = Some(run.to_path_buf());
    for _ in 0..8 {
        let Some(r) = cur else { return Some(total) };
        total += checkpoint::list(&r).ok()?.last().copied()?;
        cur = RunInfo::read(&r).ok()?.init;
    }
    None
}

/// Build a fresh model (seeded init) on `dev`.
pub fn build(cfg: &Config, spec: &VlaSpec, dev: &Device) -> Result<Model> {
    let varmap = VarMap::new();
    let vb = crate::nn::params::seeded_varbuilder(&varmap, cfg.seed, dev);
    let vla = Vla::new(spec, vb.clone())?;
    let lwm = LatentWorldModel::new(&cfg.lwm, vb.pp(crate::lwm::PREFIX))?;
    Ok(Model { varmap, vla, lwm })
}

/// Fill every variable of `varmap` from the newest checkpoint of `run` (names must match).
pub fn load_weights_from_run(varmap: &VarMap, run: &Path, dev: &Device) -> Result<u64> {
    let l = checkpoint::load_latest(run, dev)?
        .with_context(|| format!("{}: no checkpoint to load", run.display()))?;
    for (name, var) in crate::nn::params::sorted_params(varmap) {
        let key = format!("model/{name}");
        let t = l.tensors.get(&key).with_context(|| {
            format!("{}: checkpoint has no `{key}` (trained with another model config?)", l.dir.display())
        })?;
        if t.dims() != var.dims() {
            bail!(
                "{}: `{key}` has shape {:?}, this model {:?} (another model config?)",
                l.dir.display(),
                t.dims(),
                var.dims()
            );
        }
        var.set(&t.to_device(dev)?)?;
    }
    Ok(l.state.step)
}

/// Rebuild a trained model from its run directory (the config it was trained with, not the
/// current one) with the newest checkpoint's weights.
pub fn load_run(run: &Path, dev: &Device) -> Result<(Model, RunInfo, Codebook)> {
    let info = RunInfo::read(run)?;
    let cfg = info.config()?;
    let cb = Codebook::load(&info.codebook)?;
    if cb.meta.data_hash != info.codebook_hash {
        bail!("{}: codebook {} changed since the run was trained", run.display(), info.codebook.display());
    }
    let mut spec = spec(&cfg, cb.k(), info.images_per_clip, info.image_hw);
    if info.variant == Variant::Text {
        spec.text_vocab = crate::text::tokenizer::load_run_tokenizer(run)?.vocab_size();
    }
    let m = build(&cfg, &spec, dev)?;
    load_weights_from_run(&m.varmap, run, dev)?;
    Ok((m, info, cb))
}
