//! Encoder pretraining (`lcdrive train lwm`). The paper initialises its agent encoder
//! from an internal trajectory-prediction model trained end-to-end on forecasting (App. A.1);
//! we pretrain ours the same way with [`crate::lwm::forecast::Forecaster`], whose head starts
//! from the constant-velocity prior and must learn from the encoding what it misses; the val
//! forecast ADE is compared with constant velocity alone on the same agents. Afterwards a probe
//! ([`super::probe`]) measures what the frozen LWM tokens keep of the agents' boxes.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::probe::{self, ProbeReport};
use super::runner::{self, Runner};
use crate::config::{Config, LwmConfig};
use crate::data::Clip;
use crate::lwm::boxes::{targets as box_targets, BoxDecoder, BOX};
use crate::lwm::features::WINDOW;
use crate::lwm::forecast::{
    evaluate, forecast_sample, ForecastBatch, ForecastMetrics, ForecastSample, Forecaster, ANCHORS,
};
use crate::nn::params::{seeded_varbuilder, sorted_params};

/// `RUN/pretrain_report.json` (the per-step curve is in `RUN/metrics.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainReport {
    pub stage: String,
    pub seed: u64,
    pub config_hash: String,
    pub steps: u64,
    pub train_clips: usize,
    pub val_clips: usize,
    pub parameters_lwm: usize,
    pub parameters_head: usize,
    /// Val forecasts over all windows, and over LWM_0 (history) windows only.
    pub val: ForecastMetrics,
    pub val_lwm0: ForecastMetrics,
    pub probe: ProbeReport,
    /// Wall time of the training loop in this process (validation and checkpoints included) and
    /// its throughput in windows per second; `benches/lwm.rs` measures the steps alone.
    pub train_seconds: f64,
    pub train_windows_per_s: f64,
}

fn samples_for(clips: &[Clip], cfg: &LwmConfig) -> (Vec<ForecastSample>, Vec<usize>) {
    let idx: Vec<(usize, usize)> = (0..clips.len()).flat_map(|c| (0..ANCHORS).map(move |a| (c, a))).collect();
    let s = idx.par_iter().map(|&(c, a)| forecast_sample(&clips[c], a, cfg.agents, cfg.horizon)).collect();
    (s, idx.iter().map(|p| p.1).collect())
}

/// The forecasting objective for [`Runner`]: batches index windows. With `box_weight > 0` it
/// adds the auxiliary loss of decoding the nearest boxes from the LWM tokens (`lwm::boxes`).
struct Objective<'a> {
    model: &'a Forecaster,
    aux: Option<(BoxDecoder, f64)>,
    train: &'a [ForecastSample],
    val: &'a [ForecastSample],
    val_anchor: &'a [usize],
    horizon: usize,
    agents: usize,
    dev: Device,
    steps: u64,
}

impl runner::Objective for Objective<'_> {
    fn loss(
        &mut self,
        batch: &[usize],
        _rng: &mut crate::rng::Rng,
    ) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let refs: Vec<&ForecastSample> = batch.iter().map(|&i| &self.train[i]).collect();
        let (forecast, tokens) =
            self.model.loss_with_tokens(&ForecastBatch::new(&refs, self.horizon, &self.dev)?)?;
        self.steps += 1;
        let Some((dec, weight)) = &self.aux else {
            return Ok((forecast, BTreeMap::new()));
        };
        let p = dec.agents();
        let (mut boxes, mut present) = (Vec::with_capacity(refs.len() * p * BOX), Vec::new());
        for s in &refs {
            let (b, e) = box_targets(&s.window, p);
            boxes.extend(b);
            present.extend(e);
        }
        let n = refs.len();
        let aux = dec.loss(
            &tokens,
            &Tensor::from_vec(boxes, (n, p, BOX), &self.dev)?,
            &Tensor::from_vec(present, (n, p), &self.dev)?,
        )?;
        let m = BTreeMap::from([
            ("forecast".to_string(), forecast.to_scalar::<f32>()? as f64),
            ("box_aux".to_string(), aux.to_scalar::<f32>()? as f64),
        ]);
        Ok(((forecast + (aux * *weight)?)?, m))
    }

    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        Ok(evaluate(self.model, self.val, self.val_anchor, self.horizon, &self.dev)?.0.to_map())
    }

    fn tokens_per_clip(&self) -> usize {
        self.agents * WINDOW
    }
}

/// Pretrain the encoder on `data`'s train split, evaluate on val, fit the probe, and write
/// `OUT/{lwm.safetensors, lwm_config.json, probe.safetensors, pretrain_report.json,
/// metrics.jsonl}` plus resumable checkpoints under `OUT/checkpoints/`.
pub fn run(cfg: &Config, data: &Path, out: &Path, resume: bool) -> Result<PretrainReport> {
    let c = &cfg.lwm;
    let dev = Device::cuda_if_available(0)?;
    let ds = crate::data::Dataset::open_with(data, &cfg.data.limits)?;
    let train = ds.load_split("train")?;
    let val = ds.load_split("val")?;
    if train.is_empty() || val.is_empty() {
        bail!("{}: train lwm needs clips in both `train` and `val`", data.display());
    }
    let (train_s, _) = samples_for(&train, c);
    let (val_s, val_anchor) = samples_for(&val, c);
    eprintln!("lwm pretrain: {} train windows, {} val windows, device {:?}", train_s.len(), val_s.len(), dev);

    let varmap = VarMap::new();
    let vb = seeded_varbuilder(&varmap, cfg.seed, &dev);
    let model = Forecaster::new(c, vb.clone())?;
    let aux = if c.box_weight > 0.0 { Some((BoxDecoder::new(c, vb.pp("aux"))?, c.box_weight)) } else { None };
    let params = sorted_params(&varmap);
    let count =
        |pre: &str| params.iter().filter(|(n, _)| n.starts_with(pre)).map(|(_, v)| v.elem_count()).sum();
    let (parameters_lwm, parameters_head) = (count("lwm."), count("head."));
    let mut run_cfg = c.pretrain.clone();
    run_cfg.batch = run_cfg.batch.min(train_s.len());
    let mut runner = Runner::new(out, "lwm", &run_cfg, cfg, params, train_s.len(), resume)?;
    let mut obj = Objective {
        model: &model,
        aux,
        train: &train_s,
        val: &val_s,
        val_anchor: &val_anchor,
        horizon: c.horizon,
        agents: c.agents,
        dev: dev.clone(),
        steps: 0,
    };
    let t = Instant::now();
    let last = runner.run(&mut obj)?;
    let secs = t.elapsed().as_secs_f64();
    if let (Some(a), Some(b)) = (last.get("ade"), last.get("cv_ade")) {
        eprintln!("lwm pretrain: val ADE {a:.3} m vs constant velocity {b:.3} m");
    }
    let (val_m, val_lwm0) = evaluate(&model, &val_s, &val_anchor, c.horizon, &dev)?;
    model.lwm.save(out, &varmap)?;
    // The probe reads frozen LWM tokens of the final encoder.
    let probe = probe::fit(&model.lwm, &train_s, &val_s, c, cfg.seed, out, &dev)?;
    let report = PretrainReport {
        stage: "lwm".into(),
        seed: cfg.seed,
        config_hash: cfg.hash(),
        steps: runner.step,
        train_clips: train.len(),
        val_clips: val.len(),
        parameters_lwm,
        parameters_head,
        val: val_m,
        val_lwm0,
        probe,
        train_seconds: secs,
        train_windows_per_s: (obj.steps as f64 * run_cfg.batch as f64) / secs.max(1e-9),
    };
    crate::fsutil::atomic_write(
        &out.join("pretrain_report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}

impl PretrainReport {
    /// A short human summary.
    pub fn summary(&self) -> String {
        let (v, p) = (&self.val, &self.probe);
        let mut s = String::new();
        use std::fmt::Write as _;
        let _ = writeln!(
            s,
            "LWM pretraining: {} steps on {} train clips ({:.0} s, {:.0} windows/s)",
            self.steps, self.train_clips, self.train_seconds, self.train_windows_per_s
        );
        let _ = writeln!(
            s,
            "val agent forecast ({} pairs): ADE {:.3} m vs constant velocity {:.3} m; FDE {:.3} vs {:.3}",
            v.pairs, v.ade, v.cv_ade, v.fde, v.cv_fde
        );
        let _ = writeln!(
            s,
            "val LWM_0 windows only: ADE {:.3} m vs CV {:.3} m",
            self.val_lwm0.ade, self.val_lwm0.cv_ade
        );
        let _ = writeln!(s, "val ego forecast: ADE {:.3} m vs CV {:.3} m", v.ego_ade, v.ego_cv_ade);
        let _ = writeln!(
            s,
            "probe (LWM tokens → {} nearest boxes, {} val boxes): corner error {:.2} m (mean-box baseline {:.2} m; {:.2} m on its train windows), \
             position {:.2} m ({:.2}), heading {:.1}° ({:.1}°), size {:.2} m ({:.2}), existence accuracy {:.3} ({:.3})",
            p.agents,
            p.val_present,
            p.corner_err_m,
            p.baseline_corner_err_m,
            p.train_corner_err_m,
            p.pos_err_m,
            p.baseline_pos_err_m,
            p.heading_err_deg,
            p.baseline_heading_err_deg,
            p.size_err_m,
            p.baseline_size_err_m,
            p.existence_acc,
            p.baseline_existence_acc
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;
    use candle_nn::VarMap;

    use super::*;
    use crate::lwm::tests::pretraining::{dataset, tiny_cfg};
    use crate::lwm::LatentWorldModel;

    #[test]
    fn pretrain_runs_saves_and_resumes_exactly() {
        let d = tempfile::tempdir().unwrap();
        let data = d.path().join("data");
        dataset(&data);
        let cfg = tiny_cfg();
        let full = d.path().join("full");
        let r = run(&cfg, &data, &full, false).unwrap();
        let vals = |dir: &std::path::Path| {
            let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
            text.lines().filter(|l| l.contains("val_ade")).count()
        };
        assert_eq!(vals(&full), 2);
        assert_eq!(r.steps, 12);
        assert!(r.val.pairs > 0 && r.val.ade.is_finite() && r.val.cv_ade > 0.0);
        assert!(r.probe.val_present > 0 && r.probe.pos_err_m.is_finite());
        assert!(r.parameters_lwm > 0 && r.parameters_head > 0);
        for f in ["lwm.safetensors", "lwm_config.json", "probe.safetensors", "pretrain_report.json"] {
            assert!(full.join(f).exists(), "{f}");
        }
        // The saved encoder loads for Stage 1.
        let m = LatentWorldModel::load(&full, &VarMap::new(), &Device::Cpu).unwrap();
        assert_eq!(m.cfg, cfg.lwm);
        // Interrupted after step 6: only that checkpoint survives; resuming gives the same weights.
        let part = d.path().join("part");
        std::fs::create_dir_all(part.join("checkpoints")).unwrap();
        let src = full.join("checkpoints/step_0000006");
        let dst = part.join("checkpoints/step_0000006");
        std::fs::create_dir_all(&dst).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
        let r2 = run(&cfg, &data, &part, true).unwrap();
        assert_eq!(
            std::fs::read(full.join("lwm.safetensors")).unwrap(),
            std::fs::read(part.join("lwm.safetensors")).unwrap(),
            "resume diverged from the uninterrupted run"
        );
        assert_eq!(r2.val, r.val);
        assert_eq!(vals(&part), 1, "the resumed run validates once more, at step 12");
        // Without --resume an existing run directory is refused.
        assert!(run(&cfg, &data, &part, false).is_err());
        // A different config is refused, naming the key.
        let mut other = cfg.clone();
        other.lwm.pretrain.lr *= 2.0;
        let msg = format!("{:#}", run(&other, &data, &part, true).unwrap_err());
        assert!(msg.contains("lwm.pretrain.lr"), "{msg}");
    }
}
