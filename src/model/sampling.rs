//! Batched temperature / top-p (nucleus) sampling with a seeded RNG, returning log-probabilities.
//!
//! The returned log-probability is that of the chosen token under the temperature-scaled
//! distribution *before* the top-p cut (what TRL/verl use as the policy log-prob in GRPO).
//! Temperature 0 is greedy (argmax; log-prob under the unscaled distribution).
use candle_core::{bail, DType, Result, Tensor};
use rand::Rng as _;

use crate::rng::Rng;

#[derive(Debug, Clone)]
pub struct Sampler {
    pub temperature: f64,
    pub top_p: f64,
    rng: Rng,
    /// One stream per row (see [`Sampler::per_row`]); empty: every row draws from `rng`.
    rows: Vec<Rng>,
}

impl Sampler {
    /// A sampler drawing from `rng` (make it with `crate::rng::rng_for(seed, stream, index)`).
    pub fn new(temperature: f64, top_p: f64, rng: Rng) -> Self {
        Self { temperature, top_p, rng, rows: Vec::new() }
    }

    /// A sampler whose row `r` always draws from `rngs[r]`: each row's tokens then depend only
    /// on its own stream and logits, not on which other rows share the batch (evaluation).
    pub fn per_row(temperature: f64, top_p: f64, rngs: Vec<Rng>) -> Self {
        Self { temperature, top_p, rng: crate::rng::rng_for(0, "unused", 0), rows: rngs }
    }

    pub fn greedy() -> Self {
        Self::new(0.0, 1.0, crate::rng::rng_for(0, "greedy", 0))
    }

    /// One token per row of `logits: (B, V)`, and its log-probability.
    pub fn sample(&mut self, logits: &Tensor) -> Result<(Vec<u32>, Vec<f32>)> {
        let rows = logits.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        if !self.rows.is_empty() && self.rows.len() != rows.len() {
            bail!("sampler: {} logit rows for {} per-row streams", rows.len(), self.rows.len());
        }
        let mut toks = Vec::with_capacity(rows.len());
        let mut lps = Vec::with_capacity(rows.len());
        for (i, row) in rows.iter().enumerate() {
            let rng = if self.rows.is_empty() { &mut self.rng } else { &mut self.rows[i] };
            let (t, lp) = sample_row(self.temperature, self.top_p, rng, row)?;
            toks.push(t);
            lps.push(lp);
        }
        Ok((toks, lps))
    }
}

fn sample_row(temperature: f64, top_p: f64, rng: &mut Rng, logits: &[f32]) -> Result<(u32, f32)> {
    if logits.is_empty() {
        bail!("sampling from an empty row of logits");
    }
    let greedy = temperature <= 0.0;
    let inv_t = if greedy { 1.0 } else { 1.0 / temperature as f32 };
    let mx = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !mx.is_finite() {
        bail!("sampling: logits are not finite (max {mx})");
    }
    let probs: Vec<f32> = logits.iter().map(|&l| ((l - mx) * inv_t).exp()).collect();
    let z: f32 = probs.iter().sum();
    let log_z = z.ln();
    let lp = |i: usize| (logits[i] - mx) * inv_t - log_z;
    if greedy {
        let i = logits.iter().enumerate().fold(0, |b, (i, &v)| if v > logits[b] { i } else { b });
        return Ok((i as u32, lp(i)));
    }
    let u: f32 = rng.random::<f32>();
    let pick = if top_p >= 1.0 {
        // Inverse CDF over the whole vocabulary, no sort needed.
        let target = u * z;
        let mut acc = 0f32;
        let mut pick = probs.len() - 1;
        for (i, &p) in probs.iter().enumerate() {
            acc += p;
            if acc >= target {
                pick = i;
                break;
            }
        }
        pick
    } else {
        let mut order: Vec<usize> = (0..probs.len()).collect();
        order.sort_unstable_by(|&a, &b| probs[b].total_cmp(&probs[a]).then(a.cmp(&b)));
        // Smallest prefix whose mass reaches top_p (at least one token).
        let budget = top_p as f32 * z;
        let mut kept = 0f32;
        let mut n = 0;
        for &i in &order {
            kept += probs[i];
            n += 1;
            if kept >= budget {
                break;
            }
        }
        let target = u * kept;
        let mut acc = 0f32;
        let mut pick = order[n - 1];
        for &i in &order[..n] {
            acc += probs[i];
            if acc >= target {
                pick = i;
                break;
            }
        }
        pick
    };
    Ok((pick as u32, lp(pick)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn logits(rows: &[&[f32]]) -> Tensor {
        let v: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_vec(v, (rows.len(), rows[0].len()), &Device::Cpu).unwrap()
    }

    #[test]
    fn greedy_picks_argmax_with_log_prob() {
        let l = logits(&[&[0.0, 2.0, 1.0], &[3.0, 0.0, 0.0]]);
        let (t, lp) = Sampler::greedy().sample(&l).unwrap();
        assert_eq!(t, vec![1, 0]);
        let z = (0f32.exp() + 2f32.exp() + 1f32.exp()).ln();
        assert!((lp[0] - (2.0 - z)).abs() < 1e-6);
    }

    #[test]
    fn top_p_excludes_the_tail_and_seed_reproduces() {
        // p ≈ [0.665, 0.245, 0.09]: top_p 0.7 keeps the first two tokens only.
        let l = logits(&[&[2.0, 1.0, 0.0]]);
        let mut s = Sampler::new(1.0, 0.7, crate::rng::rng_for(3, "t", 0));
        let mut counts = [0usize; 3];
        let mut seq = vec![];
        for _ in 0..2000 {
            let (t, lp) = s.sample(&l).unwrap();
            counts[t[0] as usize] += 1;
            seq.push(t[0]);
            let p = [0.6652f32, 0.2447, 0.0900][t[0] as usize];
            assert!((lp[0] - p.ln()).abs() < 1e-3);
        }
        assert_eq!(counts[2], 0);
        let frac = counts[0] as f64 / 2000.0;
        assert!((frac - 0.6652 / 0.9099).abs() < 0.04, "{counts:?}");
        let mut s2 = Sampler::new(1.0, 0.7, crate::rng::rng_for(3, "t", 0));
        let seq2: Vec<u32> = (0..2000).map(|_| s2.sample(&l).unwrap().0[0]).collect();
        assert_eq!(seq, seq2);
    }

    /// Row r's draws depend on its own stream only: the same rows sampled alone or next to other
    /// rows give the same tokens.
    #[test]
    fn per_row_streams_do_not_depend_on_the_batch() {
        let l = logits(&[&[0.5, 0.4, 0.3, 0.2], &[0.1, 0.2, 0.3, 0.4], &[0.0, 0.0, 0.0, 0.0]]);
        let rngs = |idx: &[u64]| idx.iter().map(|&i| crate::rng::rng_for(9, "t", i)).collect::<Vec<_>>();
        let mut all = Sampler::per_row(1.0, 0.98, rngs(&[0, 1, 2]));
        let mut one = Sampler::per_row(1.0, 0.98, rngs(&[1]));
        let row1 = logits(&[&[0.1, 0.2, 0.3, 0.4]]);
        let mut seq_all = vec![];
        let mut seq_one = vec![];
        for _ in 0..200 {
            seq_all.push(all.sample(&l).unwrap().0[1]);
            seq_one.push(one.sample(&row1).unwrap().0[0]);
        }
        assert_eq!(seq_all, seq_one);
        assert!(seq_one.iter().any(|&t| t != seq_one[0]), "the stream must actually sample");
        assert!(one.sample(&l).is_err(), "3 rows for 1 stream is an error");
    }

    #[test]
    fn temperature_sharpens() {
        let l = logits(&[&[1.0, 0.0]]);
        let mut s = Sampler::new(0.25, 1.0, crate::rng::rng_for(1, "t", 0));
        let n0 = (0..2000).filter(|_| s.sample(&l).unwrap().0[0] == 0).count();
        // p0 = 1 / (1 + e^-4) ≈ 0.982
        assert!((n0 as f64 / 2000.0 - 0.982).abs() < 0.015, "{n0}");
    }
}
