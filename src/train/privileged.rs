//! Training of the privileged reference planners (`lcdrive train privileged --inputs
//! ego|ego-agents`): on the train split, with `[train.stage0]` — None's steps, batch and
//! schedule, at the planner's own peak lr (`privileged.lr`) — through the shared runner (seeded
//! batches, AdamW, atomic checkpoints, exact resume).
use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use candle_core::Tensor;

use super::runner::{Objective, Runner};
use crate::config::Config;
use crate::data::Clip;
use crate::model::privileged::{loss, targets, PrivilegedBatch, PrivilegedInputs, PrivilegedPlanner};
use crate::rng::Rng;
use crate::run::privileged::{PrivilegedRunInfo, PRIVILEGED_INFO};

/// Everything `lcdrive train privileged` is given.
pub struct PrivilegedArgs<'a> {
    pub inputs: PrivilegedInputs,
    pub data: &'a Path,
    pub out: &'a Path,
    pub resume: bool,
}

/// The regression objective of [`crate::model::privileged`] on ground-truth futures.
pub struct PrivilegedFit<'a> {
    pub planner: &'a PrivilegedPlanner,
    pub train: &'a [Clip],
    pub val: &'a [Clip],
    pub val_batch: usize,
}

impl PrivilegedFit<'_> {
    fn parts(&self, clips: &[&Clip]) -> Result<(Tensor, f64, f64)> {
        let dev = self.planner.device();
        let p = self.planner;
        let b = PrivilegedBatch::new(clips, p.inputs, p.cfg.agents, p.cfg.route_command, dev)?;
        Ok(loss(&p.forward(&b)?, &targets(clips, dev)?, p.cfg.yaw_weight)?)
    }
}

impl Objective for PrivilegedFit<'_> {
    fn loss(&mut self, batch: &[usize], _rng: &mut Rng) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let clips: Vec<&Clip> = batch.iter().map(|&i| &self.train[i]).collect();
        let (l, ade, yaw) = self.parts(&clips)?;
        Ok((l, BTreeMap::from([("ade".to_string(), ade), ("yaw_err".to_string(), yaw)])))
    }

    /// Loss, ADE and heading error over the val clips (the plan is deterministic: `val_ade` is
    /// the evaluator's ADE on these clips).
    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        anyhow::ensure!(!self.val.is_empty(), "privileged validation: no validation clips");
        let mut sums = [0.0; 3];
        for chunk in self.val.chunks(self.val_batch.max(1)) {
            let clips: Vec<&Clip> = chunk.iter().collect();
            let (l, ade, yaw) = self.parts(&clips)?;
            let w = clips.len() as f64;
            sums[0] += l.to_scalar::<f32>()? as f64 * w;
            sums[1] += ade * w;
            sums[2] += yaw * w;
        }
        let n = self.val.len() as f64;
        Ok(BTreeMap::from([
            ("loss".to_string(), sums[0] / n),
            ("ade".to_string(), sums[1] / n),
            ("yaw_err".to_string(), sums[2] / n),
        ]))
    }

    /// The 64 predicted poses count as a clip's tokens.
    fn tokens_per_clip(&self) -> usize {
        crate::data::clip::FUT
    }
}

/// Train a privileged planner into `a.out`. Returns a short summary.
pub fn run_privileged(cfg: &Config, a: &PrivilegedArgs) -> Result<String> {
    cfg.train.stage0.validate("train.stage0")?;
    let run_cfg = &crate::config::RunConfig { lr: cfg.privileged.lr, ..cfg.train.stage0.clone() };
    let dev = crate::run::device(cfg)?;
    let (mut train, mut val) = super::stages::load_data(cfg, a.data)?;
    anyhow::ensure!(!train.is_empty(), "{}: the train split has no clips", a.data.display());
    // The planner never looks at a camera; drop the frames rather than hold them in memory.
    for c in train.iter_mut().chain(val.iter_mut()) {
        c.cameras = None;
    }
    let (varmap, planner) = crate::run::privileged::build(cfg, a.inputs, &dev)?;
    let params = crate::nn::params::sorted_params(&varmap);
    let stage = format!("privileged-{}", a.inputs.name());
    // Everything that can refuse the command runs before the first write.
    let mut runner = Runner::new(a.out, &stage, run_cfg, cfg, params, train.len(), a.resume)?;
    let info = PrivilegedRunInfo { inputs: a.inputs, config: toml::to_string(cfg)? };
    if runner.step > 0 {
        info.check_resumes(a.out)?;
    }
    std::fs::create_dir_all(a.out)?;
    crate::fsutil::atomic_write(
        &a.out.join(PRIVILEGED_INFO),
        serde_json::to_string_pretty(&info)?.as_bytes(),
    )?;
    let mut obj =
        PrivilegedFit { planner: &planner, train: &train, val: &val, val_batch: cfg.train.val_batch };
    let v = runner.run(&mut obj)?;
    let mut s =
        format!("stage {stage}: {} steps on {} clips → {}\n", runner.step, train.len(), a.out.display());
    for (k, x) in &v {
        s.push_str(&format!("  val {k}: {x:.4}\n"));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;
    use crate::nn::params::sorted_params;
    use candle_core::Device;

    fn clips(n: usize) -> Vec<Clip> {
        (0..n)
            .map(|i| toy_clip(&format!("c{i}"), 4.0 + i as f32, (i % 3) as f32 * 0.05 - 0.05, None))
            .collect()
    }

    /// Train a few steps into a fresh directory and return the weights.
    fn train_weights(seed: u64, inputs: PrivilegedInputs, data: &[Clip]) -> Vec<Vec<f32>> {
        let mut cfg = Config::default();
        cfg.seed = seed;
        cfg.privileged.d = 16;
        cfg.privileged.heads = 2;
        cfg.train.stage0 = crate::config::RunConfig {
            steps: 6,
            batch: 4,
            warmup: 1,
            log_every: 2,
            checkpoint_every: 3,
            ..Default::default()
        };
        let d = tempfile::tempdir().unwrap();
        let (vm, planner) = crate::run::privileged::build(&cfg, inputs, &Device::Cpu).unwrap();
        let mut r = Runner::new(
            d.path(),
            "privileged",
            &cfg.train.stage0,
            &cfg,
            sorted_params(&vm),
            data.len(),
            false,
        )
        .unwrap();
        let mut obj = PrivilegedFit { planner: &planner, train: data, val: &data[..2], val_batch: 2 };
        let v = r.run(&mut obj).unwrap();
        assert!(v["ade"].is_finite());
        sorted_params(&vm)
            .iter()
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    }

    /// Same seed, same weights after training; another seed, other weights.
    #[test]
    fn same_seed_same_weights() {
        let data = clips(10);
        for inputs in [PrivilegedInputs::Ego, PrivilegedInputs::EgoAgents] {
            let a = train_weights(4, inputs, &data);
            assert_eq!(a, train_weights(4, inputs, &data), "{inputs:?}");
            assert_ne!(a, train_weights(5, inputs, &data), "{inputs:?}");
        }
    }

    /// Training lowers the validation ADE of the constant-velocity start on clips that turn.
    #[test]
    fn training_fits_the_train_clips() {
        let data = clips(12);
        let mut cfg = Config::default();
        cfg.privileged.d = 16;
        cfg.privileged.heads = 2;
        cfg.train.stage0 = crate::config::RunConfig {
            steps: 150,
            batch: 6,
            lr: 3e-3,
            warmup: 5,
            log_every: 50,
            checkpoint_every: 150,
            ..Default::default()
        };
        let d = tempfile::tempdir().unwrap();
        let (vm, planner) =
            crate::run::privileged::build(&cfg, PrivilegedInputs::EgoAgents, &Device::Cpu).unwrap();
        let mut obj = PrivilegedFit { planner: &planner, train: &data, val: &data, val_batch: 12 };
        let before = obj.validate().unwrap()["ade"];
        let mut r = Runner::new(
            d.path(),
            "privileged",
            &cfg.train.stage0,
            &cfg,
            sorted_params(&vm),
            data.len(),
            false,
        )
        .unwrap();
        let after = r.run(&mut obj).unwrap()["ade"];
        assert!(after < 0.5 * before, "val ADE {before} → {after}");
    }
}
