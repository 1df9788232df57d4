//! AdamW (PyTorch / optax semantics: decoupled weight decay, bias-corrected moments) whose moment
//! state can be saved and restored bit-exactly, a cosine learning-rate schedule with linear
//! warmup, and global-norm gradient clipping. Works on any name-sorted [`Params`].
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::nn::params::Params;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// AdamW over a fixed, name-sorted parameter list.
pub struct AdamW {
    params: Params,
    /// Whether weight decay applies (by default: matrices yes, biases / norm gains / vectors no).
    decay: Vec<bool>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    cfg: AdamWConfig,
}

impl AdamW {
    /// Weight decay on parameters of rank ≥ 2 only (the usual exclusion of biases and gains).
    pub fn new(params: Params, cfg: AdamWConfig) -> Result<Self> {
        Self::with_decay(params, cfg, |_, v| v.rank() >= 2)
    }

    pub fn with_decay(params: Params, cfg: AdamWConfig, decay: impl Fn(&str, &Var) -> bool) -> Result<Self> {
        for w in params.windows(2) {
            if w[0].0 >= w[1].0 {
                bail!("AdamW: parameters must be sorted by unique name (`{}` before `{}`)", w[0].0, w[1].0);
            }
        }
        let decay = params.iter().map(|(n, v)| decay(n, v)).collect();
        let m = params.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self { params, decay, m, v, step: 0, cfg })
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Updates taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One update at learning rate `lr`, gradients multiplied by `grad_scale` first (the clipping
    /// coefficient). A parameter without a gradient is left untouched, moments included.
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step += 1;
        let c = self.cfg;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2_sqrt = (1.0 - c.beta2.powi(t)).sqrt();
        for (i, (_, var)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = g.detach();
            let g = if grad_scale != 1.0 { g.affine(grad_scale, 0.0)? } else { g };
            let p = var.as_tensor().detach();
            let p = if self.decay[i] && c.weight_decay != 0.0 {
                p.affine(1.0 - lr * c.weight_decay, 0.0)?
            } else {
                p
            };
            self.m[i] = ((&self.m[i] * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            self.v[i] = ((&self.v[i] * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let denom = ((self.v[i].sqrt()? / bc2_sqrt)? + c.eps)?;
            let upd = (self.m[i].div(&denom)? * (lr / bc1))?;
            var.set(&(p - upd)?)?;
        }
        Ok(())
    }

    /// Clip gradients to `max_norm` (global L2; `None` or ≤ 0 disables) and step. Returns the
    /// gradient norm before clipping.
    pub fn clip_and_step(&mut self, grads: &GradStore, lr: f64, max_norm: Option<f64>) -> Result<f64> {
        let norm = grad_global_norm(grads, &self.params)?;
        let scale = match max_norm {
            Some(m) if m > 0.0 => clip_coef(norm, m),
            _ => 1.0,
        };
        self.step(grads, lr, scale)?;
        Ok(norm)
    }

    /// The moments as named tensors (`<prefix>m.<name>`, `<prefix>v.<name>`), for a run
    /// checkpoint ([`crate::run::checkpoint::save`]); the step count goes in its `TrainState`.
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut ts = Vec::with_capacity(2 * self.params.len());
        for (i, (n, _)) in self.params.iter().enumerate() {
            ts.push((format!("{prefix}m.{n}"), self.m[i].clone()));
            ts.push((format!("{prefix}v.{n}"), self.v[i].clone()));
        }
        ts
    }

    /// Restore what [`AdamW::state_tensors`] gave, and the step count. Every parameter's moments
    /// must be there with its shape; tensors outside `prefix` are ignored.
    pub fn load_state_tensors(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
        step: u64,
    ) -> Result<()> {
        for (i, (n, var)) in self.params.iter().enumerate() {
            for (key, slot) in
                [(format!("{prefix}m.{n}"), &mut self.m[i]), (format!("{prefix}v.{n}"), &mut self.v[i])]
            {
                let t = tensors.get(&key).with_context(|| format!("optimiser state: missing `{key}`"))?;
                if t.dims() != var.dims() {
                    bail!("optimiser state: `{key}` has shape {:?}, expected {:?}", t.dims(), var.dims());
                }
                *slot = t.to_device(var.device())?.to_dtype(var.dtype())?;
            }
        }
        let expected = 2 * self.params.len();
        let found = tensors.keys().filter(|k| k.starts_with(prefix)).count();
        if found != expected {
            bail!(
                "optimiser state: {found} tensors under `{prefix}`, expected {expected} (another model's?)"
            );
        }
        self.step = step;
        Ok(())
    }

    /// Moments and step as a standalone safetensors file (metadata `step`), written atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let meta = HashMap::from([
            ("step".to_string(), self.step.to_string()),
            ("optimizer".to_string(), "adamw".to_string()),
        ]);
        crate::fsutil::atomic_write(
            path,
            &crate::nn::params::safetensors_bytes(&self.state_tensors(""), &meta)?,
        )
    }

    /// Restore what [`AdamW::save`] wrote.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let dev = self.params.first().map(|p| p.1.device().clone()).unwrap_or(candle_core::Device::Cpu);
        let (ts, meta) = crate::nn::params::read_safetensors(path, &dev)?;
        let step = meta.get("step").and_then(|s| s.parse::<u64>().ok());
        let step = step.with_context(|| format!("{}: no `step` in the metadata", path.display()))?;
        self.load_state_tensors(&ts, "", step).with_context(|| format!("{}", path.display()))
    }
}

/// Global L2 norm over the gradients of `params` (missing gradients count as zero).
pub fn grad_global_norm(grads: &GradStore, params: &Params) -> Result<f64> {
    let mut sq = 0f64;
    for (_, v) in params {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt())
}

/// The factor that brings a gradient of norm `norm` down to `max_norm` (PyTorch's
/// `clip_grad_norm_`: `max_norm / (norm + 1e-6)`, never above 1).
pub fn clip_coef(norm: f64, max_norm: f64) -> f64 {
    (max_norm / (norm + 1e-6)).min(1.0)
}

/// Linear warmup then cosine decay to `min_lr` (HF `get_cosine_schedule_with_warmup`
/// convention: the lr at step s < warmup is base · s / warmup).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CosineSchedule {
    pub base_lr: f64,
    pub min_lr: f64,
    pub warmup: u64,
    pub total: u64,
}

impl CosineSchedule {
    pub fn lr(&self, step: u64) -> f64 {
        if step < self.warmup {
            return self.base_lr * step as f64 / self.warmup.max(1) as f64;
        }
        let progress = (step - self.warmup) as f64 / (self.total.saturating_sub(self.warmup)).max(1) as f64;
        let f = 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos());
        self.min_lr + (self.base_lr - self.min_lr) * f
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn var(name: &str, vals: &[f32], shape: &[usize]) -> (String, Var) {
        (name.to_string(), Var::from_tensor(&Tensor::from_slice(vals, shape, &Device::Cpu).unwrap()).unwrap())
    }

    fn vals(v: &Var) -> Vec<f32> {
        v.flatten_all().unwrap().to_vec1().unwrap()
    }

    /// loss = Σ c ⊙ p (gradient c) for fixed coefficients: known gradients without a model.
    fn grads_for(params: &Params, coefs: &[Vec<f32>]) -> GradStore {
        let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
        for ((_, v), c) in params.iter().zip(coefs) {
            let c = Tensor::from_slice(c, v.shape(), &Device::Cpu).unwrap();
            loss = (loss + (v.as_tensor() * c).unwrap().sum_all().unwrap()).unwrap();
        }
        loss.backward().unwrap()
    }

    #[test]
    fn one_step_matches_hand_computation() {
        // Step 1 of AdamW: m̂ = g, v̂ = g², so p ← p(1 − lr·wd) − lr · g / (|g| + eps).
        let params = vec![var("b", &[0.5, -1.0], &[2]), var("w", &[1.0, 2.0, 3.0, 4.0], &[2, 2])];
        let cfg = AdamWConfig { beta1: 0.9, beta2: 0.99, eps: 1e-8, weight_decay: 0.1 };
        let mut opt = AdamW::new(params.clone(), cfg).unwrap();
        let g = vec![vec![2.0, -0.5], vec![1.0, -1.0, 0.25, 0.0]];
        opt.step(&grads_for(&params, &g), 0.01, 1.0).unwrap();
        let b = vals(&params[0].1);
        let w = vals(&params[1].1);
        // Bias: no decay.
        assert!((b[0] - (0.5 - 0.01 * 2.0 / (2.0 + 1e-8))).abs() < 1e-7);
        assert!((b[1] - (-1.0 + 0.01)).abs() < 1e-7);
        // Weight: decayed, and a zero gradient moves it only by the decay.
        assert!((w[0] - (1.0 * (1.0 - 0.001) - 0.01)).abs() < 1e-6);
        assert!((w[3] - 4.0 * (1.0 - 0.001)).abs() < 1e-6);
        assert_eq!(opt.step_count(), 1);
    }

    #[test]
    fn matches_optax_golden() {
        // scripts/gen_optim_golden.py: optax.adamw with decay masked to the matrix, several steps
        // with varying lr and clip_by_global_norm.
        let g: serde_json::Value = serde_json::from_str(include_str!("testdata/adamw_golden.json")).unwrap();
        let f = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
        };
        let params = vec![var("b", &f(&g["b0"]), &[3]), var("w", &f(&g["w0"]), &[3, 2])];
        let cfg = AdamWConfig {
            beta1: g["beta1"].as_f64().unwrap(),
            beta2: g["beta2"].as_f64().unwrap(),
            eps: g["eps"].as_f64().unwrap(),
            weight_decay: g["weight_decay"].as_f64().unwrap(),
        };
        let max_norm = g["max_norm"].as_f64().unwrap();
        let mut opt = AdamW::new(params.clone(), cfg).unwrap();
        for s in g["steps"].as_array().unwrap() {
            let grads = grads_for(&params, &[f(&s["gb"]), f(&s["gw"])]);
            let norm = grad_global_norm(&grads, &params).unwrap();
            // optax clips by max/norm without PyTorch's +1e-6.
            let scale = if norm > max_norm { max_norm / norm } else { 1.0 };
            opt.step(&grads, s["lr"].as_f64().unwrap(), scale).unwrap();
            for (got, want) in [(vals(&params[0].1), f(&s["b"])), (vals(&params[1].1), f(&s["w"]))] {
                for (a, b) in got.iter().zip(&want) {
                    assert!((a - b).abs() < 2e-6, "{got:?} vs {want:?}");
                }
            }
        }
    }

    #[test]
    fn clipping_scales_to_max_norm() {
        let params = vec![var("a", &[0.0, 0.0], &[2])];
        let grads = grads_for(&params, &[vec![3.0, 4.0]]);
        let n = grad_global_norm(&grads, &params).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        assert!((clip_coef(n, 1.0) - 1.0 / (5.0 + 1e-6)).abs() < 1e-12);
        assert_eq!(clip_coef(n, 10.0), 1.0);
        // Adam's first update is scale-free (m̂/√v̂), so check the clipped gradient in the moment.
        let mut opt = AdamW::new(params.clone(), AdamWConfig::default()).unwrap();
        assert!((opt.clip_and_step(&grads, 0.1, Some(1.0)).unwrap() - 5.0).abs() < 1e-6);
        let m: Vec<f32> = opt.m[0].to_vec1().unwrap();
        assert!((m[0] - 0.1 * 0.6).abs() < 1e-6 && (m[1] - 0.1 * 0.8).abs() < 1e-6, "{m:?}");
    }

    #[test]
    fn schedule_values() {
        let s = CosineSchedule { base_lr: 1.0, min_lr: 0.1, warmup: 10, total: 110 };
        assert_eq!(s.lr(0), 0.0);
        assert!((s.lr(5) - 0.5).abs() < 1e-12);
        assert!((s.lr(10) - 1.0).abs() < 1e-12);
        assert!((s.lr(60) - 0.55).abs() < 1e-12); // halfway: min + (base − min)/2
        assert!((s.lr(110) - 0.1).abs() < 1e-12);
        assert!((s.lr(500) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn save_load_resumes_bit_exactly() {
        let mk = || vec![var("a", &[0.3, -0.7, 1.1], &[3]), var("w", &[0.1, 0.2, 0.3, 0.4], &[2, 2])];
        let g = vec![vec![0.2, -0.1, 0.05], vec![1.0, 0.5, -0.25, 0.125]];
        let g2 = vec![vec![-0.3, 0.6, 0.05], vec![0.1, 0.5, 0.25, -1.0]];
        // Uninterrupted: 4 steps.
        let p1 = mk();
        let mut o1 = AdamW::new(p1.clone(), AdamWConfig::default()).unwrap();
        for k in 0..4 {
            o1.step(&grads_for(&p1, if k % 2 == 0 { &g } else { &g2 }), 0.01, 1.0).unwrap();
        }
        // Interrupted after 2, state saved, restored into fresh objects.
        let d = tempfile::tempdir().unwrap();
        let p2 = mk();
        let mut o2 = AdamW::new(p2.clone(), AdamWConfig::default()).unwrap();
        for k in 0..2 {
            o2.step(&grads_for(&p2, if k % 2 == 0 { &g } else { &g2 }), 0.01, 1.0).unwrap();
        }
        o2.save(&d.path().join("opt.safetensors")).unwrap();
        crate::nn::params::save_params(&d.path().join("p.safetensors"), &p2, &HashMap::new()).unwrap();
        let p3 = mk();
        crate::nn::params::load_params(&d.path().join("p.safetensors"), &p3).unwrap();
        let mut o3 = AdamW::new(p3.clone(), AdamWConfig::default()).unwrap();
        o3.load(&d.path().join("opt.safetensors")).unwrap();
        assert_eq!(o3.step_count(), 2);
        for k in 2..4 {
            o3.step(&grads_for(&p3, if k % 2 == 0 { &g } else { &g2 }), 0.01, 1.0).unwrap();
        }
        for (a, b) in p1.iter().zip(&p3) {
            let (x, y) = (vals(&a.1), vals(&b.1));
            assert_eq!(
                x.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                y.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }

    #[test]
    fn unsorted_params_are_refused() {
        let params = vec![var("z", &[0.0], &[1]), var("a", &[0.0], &[1])];
        assert!(AdamW::new(params, AdamWConfig::default()).is_err());
    }
}
