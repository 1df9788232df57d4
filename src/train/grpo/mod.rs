//! Stage 2: GRPO (paper §3.3 "Stage 2", App. A.3) — one driver for every policy: latent-CoT
//! rollouts and the baselines ([`latent`]), and Text CoT ([`text`]), whose sampled text is part
//! of the completion.
//!
//! Per training clip a group of G completions is sampled with the fixed (K, B) through
//! [`generate`] (shared prefix computed once, KV cache forked into the group). The reward is
//! R = −ADE(τ̂, τ*) over the 64 final steps, τ̂ decoded from the final codes starting at the
//! identity pose. The advantage is centred within the group, A_j = R_j − mean_k R_k (paper; the
//! std division of the original GRPO is [`GrpoConfig::std_advantage`]). The loss is
//!
//! ```text
//! L = −(1/G) Σ_j A_j Σ_t log π(x_t^{(j)} | context_t^{(j)})
//! ```
//!
//! over every *sampled discrete* token of completion j — proposal and final action tokens. LWM
//! positions carry no term: their vectors are fed back as fixed inputs, exactly those the rollout
//! used (f_phi's predictions, or GT with `lwm = "gt"`), so f_phi receives no gradient in Stage 2.
//!
//! One optimiser step per rollout batch, so the importance ratio π_θ/π_old is identically 1 and
//! no PPO clipping is needed. The learner pass re-scores the sampled tokens with teacher forcing
//! (logits / temperature, the sampling distribution); `logp_mismatch` logs how far that is from
//! the rollout's own log-probs (numerical noise only, unless top-p < 1 truncated the sampler).
//!
//! Normalisation ([`GrpoNorm`]): `sum` is the paper's formula (sum over a completion's tokens,
//! mean over completions); `token` divides by the tokens per completion. Every completion of a
//! layout has the same number of sampled tokens (fixed K, B), so `token` equals both TRL's
//! sequence-mean ("grpo") and global token-mean ("dapo"/"bnpo") aggregations; it differs from
//! `sum` by a constant factor only, which AdamW cancels except through `grad_clip` and epsilon.
//! Across variants `sum` scales the gradient with the token count (latent: 20·K·B + 64 tokens,
//! baselines: 64).
//!
//! KL (off by default, as in the paper): `kl_coef > 0` adds β · k3(π_θ ‖ π_ref) per token
//! (`exp(r − l) − (r − l) − 1`, r/l the reference and policy log-probs of the sampled token,
//! DeepSeekMath's unbiased estimator) against a frozen reference model (the Stage-1 init),
//! normalised like the policy term.

mod latent;
#[cfg(test)]
mod tests;
mod text;

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use candle_core::Tensor;
use rand::Rng as _;

pub use latent::{LatentPolicy, Learned};
pub use text::TextPolicy;

use super::runner::Objective;
use crate::config::GrpoConfig;
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::model::sampling::Sampler;
use crate::rng::Rng;

/// Sampling used by [`Grpo::validate`] (the evaluation protocol: `[sampling]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValSampling {
    pub temperature: f64,
    pub top_p: f64,
    pub samples: usize,
    /// Fixed seed: every validation draws the same randomness, so before/after compare fairly.
    pub seed: u64,
    /// Clips per generation call (bounds memory).
    pub chunk: usize,
}

/// Group-relative advantages: rewards are `[group][…]` consecutive runs of `group`.
/// Centred per group; divided by the group's (population) std + 1e-6 when `std_norm`.
pub fn group_advantages(rewards: &[f64], group: usize, std_norm: bool) -> Vec<f64> {
    assert!(group > 0 && rewards.len() % group == 0, "rewards are whole groups");
    rewards
        .chunks(group)
        .flat_map(|g| {
            let mean = g.iter().sum::<f64>() / group as f64;
            let std = (g.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / group as f64).sqrt();
            let scale = if std_norm { 1.0 / (std + 1e-6) } else { 1.0 };
            g.iter().map(move |r| (r - mean) * scale)
        })
        .collect()
}

/// Mean, population std, min and max.
fn stats(xs: &[f64]) -> (f64, f64, f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let std = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, std, min, max)
}

/// What the GRPO driver needs of a policy: sample completions, name each one's clip and final
/// action codes (the reward reads only those), and the learner pass.
pub trait Policy {
    type Rollout;

    /// Sample `samples` completions for each clip (consecutive per clip).
    fn rollout(
        &self,
        cfg: &GrpoConfig,
        clips: &[&Clip],
        samples: usize,
        sampler: &mut Sampler,
    ) -> Result<Vec<Self::Rollout>>;

    /// The rollout's clip (an index into the `clips` it was sampled for) and its 64 final codes.
    fn clip_and_codes(r: &Self::Rollout) -> (usize, &[u32]);

    /// The GRPO loss of `rs` with advantages `adv` (one per rollout), and its diagnostics.
    fn policy_loss(
        &self,
        cfg: &GrpoConfig,
        clips: &[&Clip],
        rs: &[Self::Rollout],
        adv: &[f64],
    ) -> Result<(Tensor, BTreeMap<String, f64>)>;

    /// Policy-specific metrics of a training batch's rollouts.
    fn observe(&mut self, _rs: &[Self::Rollout], _m: &mut BTreeMap<String, f64>) {}

    /// Per-rollout quantities averaged over every validation rollout (e.g. text length).
    fn val_sums(&self, _rs: &[Self::Rollout]) -> Vec<(&'static str, f64)> {
        Vec::new()
    }

    /// Tokens of one completion's sequence (for tokens/s).
    fn sequence_len(&self) -> usize;
}

/// The Stage-2 objective: rollouts, R = −ADE, group-centred advantages, one update per batch.
pub struct Grpo<'a, P> {
    pub policy: P,
    pub code_deltas: &'a [Pose2],
    pub train: &'a [Clip],
    pub val: &'a [Clip],
    pub cfg: GrpoConfig,
    pub val_sampling: ValSampling,
}

impl<'a, P: Policy> Grpo<'a, P> {
    pub fn new(
        policy: P,
        code_deltas: &'a [Pose2],
        train: &'a [Clip],
        val: &'a [Clip],
        cfg: GrpoConfig,
        val_sampling: ValSampling,
    ) -> Self {
        Self { policy, code_deltas, train, val, cfg, val_sampling }
    }

    /// Sample `samples` completions for each clip.
    pub fn rollout(&self, clips: &[&Clip], samples: usize, sampler: &mut Sampler) -> Result<Vec<P::Rollout>> {
        self.policy.rollout(&self.cfg, clips, samples, sampler)
    }

    /// R = −ADE of each rollout against its clip's future.
    pub fn rewards(&self, clips: &[&Clip], rs: &[P::Rollout]) -> Result<Vec<f64>> {
        rs.iter()
            .map(|r| {
                let (c, codes) = P::clip_and_codes(r);
                let clip = clips[c];
                let pred = crate::codebook::decode_with(self.code_deltas, &Pose2::IDENTITY, codes)
                    .with_context(|| format!("clip {}", clip.id))?;
                Ok(-crate::geometry::ade(&pred, &clip.future_poses()))
            })
            .collect()
    }

    /// The learner pass: the loss of `rs` with advantages `adv`, and its diagnostics.
    pub fn learn(
        &self,
        clips: &[&Clip],
        rs: &[P::Rollout],
        adv: &[f64],
    ) -> Result<(Tensor, BTreeMap<String, f64>)> {
        self.policy.policy_loss(&self.cfg, clips, rs, adv)
    }
}

impl<P: Policy> Objective for Grpo<'_, P> {
    fn loss(&mut self, batch: &[usize], rng: &mut Rng) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let g = self.cfg.group;
        let clips: Vec<&Clip> = batch.iter().map(|&i| &self.train[i]).collect();
        // The rollout RNG is drawn from the runner's RNG, which checkpoints restore exactly.
        let seed: u64 = rng.random();
        let mut sampler =
            Sampler::new(self.cfg.temperature, self.cfg.top_p, crate::rng::rng_for(seed, "grpo/rollout", 0));
        let t0 = Instant::now();
        let rs = self.rollout(&clips, g, &mut sampler)?;
        let rollout_s = t0.elapsed().as_secs_f64();
        let rewards = self.rewards(&clips, &rs)?;
        let adv = group_advantages(&rewards, g, self.cfg.std_advantage);
        let t1 = Instant::now();
        let (loss, mut m) = self.learn(&clips, &rs, &adv)?;
        let learn_fwd_s = t1.elapsed().as_secs_f64();

        let (rm, rsd, rmin, rmax) = stats(&rewards);
        m.insert("reward_mean".into(), rm);
        m.insert("reward_std".into(), rsd);
        m.insert("reward_min".into(), rmin);
        m.insert("reward_max".into(), rmax);
        // The reward is −ADE for now; ADE is logged on its own so extra reward terms stay apart.
        m.insert("ade".into(), -rm);
        let zero_var = rewards.chunks(g).filter(|grp| grp.iter().all(|r| *r == grp[0])).count();
        m.insert("zero_var_groups".into(), zero_var as f64 / clips.len() as f64);
        let (am, asd, amin, amax) = stats(&adv);
        m.insert("adv_mean".into(), am);
        m.insert("adv_std".into(), asd);
        m.insert("adv_min".into(), amin);
        m.insert("adv_max".into(), amax);
        m.insert("rollout_s".into(), rollout_s);
        m.insert("learn_fwd_s".into(), learn_fwd_s);
        m.insert("completions_per_s".into(), rs.len() as f64 / rollout_s.max(1e-9));
        self.policy.observe(&rs, &mut m);
        Ok((loss, m))
    }

    /// Val ADE (mean over samples and clips), minADE and the policy's own averages under the
    /// evaluation sampling protocol.
    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        let v = self.val_sampling;
        let mut sampler = Sampler::new(v.temperature, v.top_p, crate::rng::rng_for(v.seed, "grpo/val", 0));
        let (mut sum, mut min_sum, mut n, mut rows) = (0f64, 0f64, 0usize, 0usize);
        let mut extra: Vec<(&'static str, f64)> = Vec::new();
        for chunk in self.val.chunks(v.chunk.max(1)) {
            let clips: Vec<&Clip> = chunk.iter().collect();
            let rs = self.rollout(&clips, v.samples, &mut sampler)?;
            for (i, (k, x)) in self.policy.val_sums(&rs).into_iter().enumerate() {
                match extra.get_mut(i) {
                    Some(e) => e.1 += x,
                    None => extra.push((k, x)),
                }
            }
            rows += rs.len();
            let r = self.rewards(&clips, &rs)?;
            for grp in r.chunks(v.samples.max(1)) {
                sum += grp.iter().map(|x| -x).sum::<f64>() / grp.len() as f64;
                min_sum += grp.iter().map(|x| -x).fold(f64::INFINITY, f64::min);
                n += 1;
            }
        }
        ensure!(n > 0, "stage 2: no validation clips");
        let mut m = BTreeMap::from([
            ("ade".to_string(), sum / n as f64),
            ("min_ade".to_string(), min_sum / n as f64),
        ]);
        for (k, x) in extra {
            m.insert(k.to_string(), x / rows.max(1) as f64);
        }
        Ok(m)
    }

    fn tokens_per_clip(&self) -> usize {
        // Each clip is generated G times and re-scored once per completion.
        self.cfg.group * self.policy.sequence_len()
    }
}
