//! ViT pretraining (`lcdrive train vit`): the ViT and a [`BevHead`] learn, from each
//! camera frame alone, the BEV grid of what is around the ego at that frame's time
//! ([`crate::model::perception`]). Run once per benchmark; Stage 0 loads the ViT (`--vit-dir`)
//! and, with `vit.trainable = false`, keeps it frozen. The report says what the features carry:
//! per channel, the head's cross-entropy and IoU on val against the constant predictor that
//! outputs each cell's train-split mean.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::runner::{self, Runner};
use crate::config::{Config, Dinov2Config};
use crate::data::Clip;
use crate::model::inputs::image_batch;
use crate::model::perception::{
    batch_targets, bce_with_logits, channel_weights, BevGrid, BevHead, TargetTable, CHANNELS, CHANNEL_NAMES,
};
use crate::model::vit::Vit;
use crate::nn::params::{seeded_varbuilder, sorted_params, Params};

/// The ViT's weights in a `train vit` directory (names under `vit.`, as in the VLA).
pub const WEIGHTS_FILE: &str = "vit.safetensors";
/// Its `[model.vit]` config, checked against the policy's on load.
pub const CONFIG_FILE: &str = "vit_config.json";
const PREFIX: &str = "vit.";

/// One channel of the probe table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelProbe {
    pub channel: String,
    /// Val cells with a target, and the fraction of them that are occupied (≥ 0.5).
    pub cells: usize,
    pub occupied: f64,
    /// Mean cross-entropy (nats per cell) of the head and of the train-mean predictor.
    pub bce: f64,
    pub prior_bce: f64,
    /// IoU of the cells predicted ≥ 0.5 with the cells occupied ≥ 0.5.
    pub iou: f64,
    pub prior_iou: f64,
}

/// `RUN/pretrain_report.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VitReport {
    pub stage: String,
    pub seed: u64,
    pub steps: u64,
    pub train_clips: usize,
    pub val_clips: usize,
    pub parameters_vit: usize,
    pub parameters_head: usize,
    pub probe: Vec<ChannelProbe>,
    pub train_seconds: f64,
}

struct Objective<'a> {
    vit: &'a Vit,
    head: &'a BevHead,
    train: &'a [Clip],
    val: &'a [Clip],
    train_t: &'a TargetTable,
    val_t: &'a TargetTable,
    prior: &'a [f64],
    weights: [f32; CHANNELS],
    frames: usize,
    batch: usize,
    dev: Device,
}

impl Objective<'_> {
    fn logits(&self, clips: &[&Clip]) -> Result<Tensor> {
        let x = self.vit.forward(&image_batch(clips, &self.dev)?)?;
        Ok(self.head.forward(&x, self.frames)?)
    }

    /// The probe table over the whole val split.
    fn probe(&self) -> Result<Vec<ChannelProbe>> {
        #[derive(Default, Clone)]
        struct Acc {
            cells: f64,
            occ: f64,
            bce: f64,
            prior_bce: f64,
            inter: f64,
            union: f64,
            p_inter: f64,
            p_union: f64,
        }
        let mut acc = vec![Acc::default(); CHANNELS];
        let values = self.prior.len();
        let cells = values / CHANNELS;
        let bce = |p: f64, y: f64| -(y * p.max(1e-7).ln() + (1.0 - y) * (1.0 - p).max(1e-7).ln());
        let refs: Vec<&Clip> = self.val.iter().collect();
        for chunk in refs.chunks(self.batch.max(1)) {
            let logits: Vec<f32> = self.logits(chunk)?.flatten_all()?.to_vec1()?;
            let (t, m) = batch_targets(chunk, self.val_t, None, &self.dev)?;
            let (t, m): (Vec<f32>, Vec<f32>) = (t.flatten_all()?.to_vec1()?, m.flatten_all()?.to_vec1()?);
            for (i, ((&x, &y), &k)) in logits.iter().zip(&t).zip(&m).enumerate() {
                if k == 0.0 {
                    continue;
                }
                let v = i % values;
                let a = &mut acc[v / cells];
                let (p, q, y) = (1.0 / (1.0 + (-x as f64).exp()), self.prior[v], y as f64);
                a.cells += 1.0;
                a.bce += bce(p, y);
                a.prior_bce += bce(q, y);
                let (yo, po, qo) = (y >= 0.5, p >= 0.5, q >= 0.5);
                a.occ += yo as u8 as f64;
                a.inter += (yo && po) as u8 as f64;
                a.union += (yo || po) as u8 as f64;
                a.p_inter += (yo && qo) as u8 as f64;
                a.p_union += (yo || qo) as u8 as f64;
            }
        }
        let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
        Ok(acc
            .iter()
            .zip(CHANNEL_NAMES)
            .map(|(a, name)| ChannelProbe {
                channel: name.to_string(),
                cells: a.cells as usize,
                occupied: ratio(a.occ, a.cells),
                bce: ratio(a.bce, a.cells),
                prior_bce: ratio(a.prior_bce, a.cells),
                iou: ratio(a.inter, a.union),
                prior_iou: ratio(a.p_inter, a.p_union),
            })
            .collect())
    }
}

impl runner::Objective for Objective<'_> {
    fn loss(
        &mut self,
        batch: &[usize],
        _rng: &mut crate::rng::Rng,
    ) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let clips: Vec<&Clip> = batch.iter().map(|&i| &self.train[i]).collect();
        let (t, m) = batch_targets(&clips, self.train_t, Some(&self.weights), &self.dev)?;
        let loss = bce_with_logits(&self.logits(&clips)?, &t, &m)?;
        Ok((loss, BTreeMap::new()))
    }

    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        let mut out = BTreeMap::new();
        for p in self.probe()? {
            out.insert(format!("bce_{}", p.channel), p.bce);
            out.insert(format!("iou_{}", p.channel), p.iou);
        }
        Ok(out)
    }

    fn tokens_per_clip(&self) -> usize {
        let p = self.vit.config().patch_size;
        let per = self
            .train
            .first()
            .and_then(|c| c.cameras.as_ref())
            .map(|k| k.cameras * k.frames * (k.height / p) * (k.width / p));
        per.unwrap_or(0)
    }
}

/// Pretrain the ViT on `data`'s train split; write `OUT/{vit.safetensors, vit_config.json,
/// pretrain_report.json, metrics.jsonl}` and resumable checkpoints under `OUT/checkpoints/`.
pub fn run(cfg: &Config, data: &Path, out: &Path, resume: bool) -> Result<VitReport> {
    let dev = crate::run::device(cfg)?;
    let ds = crate::data::Dataset::open_with(data, &cfg.data.limits)?;
    let train = ds.load_split("train")?;
    let val = ds.load_split("val")?;
    if train.is_empty() || val.is_empty() {
        bail!("{}: train vit needs clips in both `train` and `val`", data.display());
    }
    // Every clip has the first one's camera shape (the error names the one that differs).
    crate::run::image_geometry(&train, "train split")?;
    let cam = train[0].cameras.as_ref().context("train split: the first clip has no camera frames")?;
    let (cameras, frames, h, w) = (cam.cameras, cam.frames, cam.height, cam.width);
    let grid = BevGrid::new(&cfg.vit);
    let t = Instant::now();
    let (train_t, val_t) = (TargetTable::new(&train, &grid), TargetTable::new(&val, &grid));
    let (prior, prior_bce) = train_t.mean();
    let weights = channel_weights(&prior_bce);
    eprintln!(
        "vit pretrain: {} train / {} val clips, {} images each, BEV {}×{} cells of {} m × {CHANNELS} channels \
         (targets in {:.1} s; channel weights {weights:?}), device {dev:?}",
        train.len(),
        val.len(),
        cameras * frames,
        grid.nx,
        grid.ny,
        grid.cell,
        t.elapsed().as_secs_f64()
    );
    let vcfg = &cfg.model.vit;
    let varmap = VarMap::new();
    let vb = seeded_varbuilder(&varmap, cfg.seed, &dev);
    let vit = Vit::new(vcfg, vb.pp("vit"))?;
    let patches = (h / vcfg.patch_size) * (w / vcfg.patch_size);
    let skip = 1 + vcfg.num_register_tokens;
    let head =
        BevHead::new(vcfg.hidden_size, patches, skip, cameras, &grid, cfg.vit.head_dim, vb.pp("bev_head"))?;
    let params = sorted_params(&varmap);
    let count =
        |pre: &str| params.iter().filter(|(n, _)| n.starts_with(pre)).map(|(_, v)| v.elem_count()).sum();
    let (parameters_vit, parameters_head) = (count(PREFIX), count("bev_head."));
    let mut run_cfg = cfg.vit.pretrain.clone();
    run_cfg.batch = run_cfg.batch.min(train.len());
    let mut runner = Runner::new(out, "vit", &run_cfg, cfg, params, train.len(), resume)?;
    let mut obj = Objective {
        vit: &vit,
        head: &head,
        train: &train,
        val: &val,
        train_t: &train_t,
        val_t: &val_t,
        prior: &prior,
        weights,
        frames,
        batch: cfg.train.val_batch,
        dev: dev.clone(),
    };
    let t = Instant::now();
    runner.run(&mut obj)?;
    let train_seconds = t.elapsed().as_secs_f64();
    let probe = obj.probe()?;
    save(out, vcfg, &varmap)?;
    let report = VitReport {
        stage: "vit".into(),
        seed: cfg.seed,
        steps: runner.step,
        train_clips: train.len(),
        val_clips: val.len(),
        parameters_vit,
        parameters_head,
        probe,
        train_seconds,
    };
    crate::fsutil::atomic_write(
        &out.join("pretrain_report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}

/// The `vit.*` variables of `varmap` (names keep the prefix).
fn vit_params(varmap: &VarMap) -> Params {
    sorted_params(varmap).into_iter().filter(|(n, _)| n.starts_with(PREFIX)).collect()
}

fn save(dir: &Path, vcfg: &Dinov2Config, varmap: &VarMap) -> Result<()> {
    let meta = std::collections::HashMap::from([("format".to_string(), "lcdrive-vit-1".to_string())]);
    crate::nn::params::save_params(&dir.join(WEIGHTS_FILE), &vit_params(varmap), &meta)?;
    crate::fsutil::atomic_write(&dir.join(CONFIG_FILE), serde_json::to_string_pretty(vcfg)?.as_bytes())
}

/// Load a pretrained ViT from `dir` into the `vit.*` variables of `varmap`, after checking that
/// it has the shape `want` (`[model.vit]`).
pub fn load_into(dir: &Path, want: &Dinov2Config, varmap: &VarMap) -> Result<()> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("reading {} (a `train vit` run)", path.display()))?;
    let saved: Dinov2Config =
        serde_json::from_str(&text).with_context(|| format!("{}: not a ViT config", path.display()))?;
    if &saved != want {
        bail!(
            "{}: the pretrained ViT's config differs from this run's [model.vit] (hidden_size {} vs {}, layers {} vs {}, \
             patch_size {} vs {})",
            path.display(),
            saved.hidden_size,
            want.hidden_size,
            saved.num_hidden_layers,
            want.num_hidden_layers,
            saved.patch_size,
            want.patch_size
        );
    }
    crate::nn::params::load_params(&dir.join(WEIGHTS_FILE), &vit_params(varmap)).map(|_| ())
}

impl VitReport {
    /// The probe table as text.
    pub fn summary(&self) -> String {
        use std::fmt::Write as _;
        let mut s = format!(
            "ViT pretraining: {} steps on {} train clips ({:.0} s); {} ViT + {} head parameters\n\
             probe on {} val clips (BEV cells; prior = each cell's train mean):\n\
             | channel | cells | occupied | BCE | prior BCE | IoU | prior IoU |\n|---|---|---|---|---|---|---|\n",
            self.steps, self.train_clips, self.train_seconds, self.parameters_vit, self.parameters_head, self.val_clips
        );
        for p in &self.probe {
            let _ = writeln!(
                s,
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                p.channel, p.cells, p.occupied, p.bce, p.prior_bce, p.iou, p.prior_iou
            );
        }
        s
    }
}
