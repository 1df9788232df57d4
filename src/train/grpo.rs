//! Stage 2: GRPO on latent-CoT rollouts (paper §3.3 "Stage 2", App. A.3), and on the baselines.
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

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor, D};
use rand::Rng as _;

use super::runner::Objective;
use crate::config::{GrpoConfig, GrpoNorm};
use crate::data::Clip;
use crate::geometry::{integrate, Pose2};
use crate::lwm::LatentWorldModel;
use crate::model::generate::{generate, GenInputs, Rollout};
use crate::model::inputs::{ego_batch, image_batch};
use crate::model::sampling::Sampler;
use crate::model::sequence::{Layout, LwmRef, TokenRef, Variant};
use crate::model::vla::Vla;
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

/// Trajectory of `codes` integrated from the identity pose with the codebook's Δ-poses.
pub fn decode(codes: &[u32], code_deltas: &[Pose2]) -> Result<Vec<Pose2>> {
    let ds = codes
        .iter()
        .map(|&c| {
            code_deltas
                .get(c as usize)
                .copied()
                .with_context(|| format!("code {c} is outside the codebook (k = {})", code_deltas.len()))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(integrate(&Pose2::IDENTITY, &ds))
}

/// ADE (m): mean XY distance over corresponding steps.
pub fn ade(pred: &[Pose2], gt: &[Pose2]) -> f64 {
    let n = pred.len().min(gt.len()).max(1);
    pred.iter().zip(gt).map(|(p, g)| (p.x - g.x).hypot(p.y - g.y)).sum::<f64>() / n as f64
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

fn stats(xs: &[f64]) -> (f64, f64, f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let std = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, std, min, max)
}

/// What the learner pass returns.
pub struct Learned {
    /// Scalar loss with a graph.
    pub loss: Tensor,
    /// f_phi's outputs at the LWM heads (which the loss must not use).
    pub lwm_pred: Option<Tensor>,
    pub metrics: BTreeMap<String, f64>,
}

/// The Stage-2 objective.
pub struct Grpo<'a> {
    pub vla: &'a Vla,
    /// The LWM encoder (rollouts with `lwm = "gt"`); frozen.
    pub lwm: Option<&'a LatentWorldModel>,
    /// Frozen reference policy for the optional KL term.
    pub reference: Option<&'a Vla>,
    pub code_deltas: &'a [Pose2],
    pub train: &'a [Clip],
    pub val: &'a [Clip],
    pub cfg: GrpoConfig,
    pub val_sampling: ValSampling,
    pub layout: Layout,
}

impl<'a> Grpo<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        vla: &'a Vla,
        variant: Variant,
        lwm: Option<&'a LatentWorldModel>,
        reference: Option<&'a Vla>,
        code_deltas: &'a [Pose2],
        train: &'a [Clip],
        val: &'a [Clip],
        cfg: GrpoConfig,
        val_sampling: ValSampling,
    ) -> Result<Self> {
        ensure!(variant != Variant::Text, "stage 2: the text variant is not trained with GRPO");
        ensure!(
            code_deltas.len() == vla.spec.codes,
            "stage 2: codebook has {} codes, the model {}",
            code_deltas.len(),
            vla.spec.codes
        );
        ensure!(cfg.kl_coef <= 0.0 || reference.is_some(), "key `grpo.kl_coef`: > 0 needs a reference model");
        let layout = vla.spec.layout_spec(variant, 0).build(&vla.spec.vocab());
        Ok(Self { vla, lwm, reference, code_deltas, train, val, cfg, val_sampling, layout })
    }

    fn dev(&self) -> &Device {
        self.vla.device()
    }

    /// Sampled discrete tokens per completion.
    pub fn tokens_per_completion(&self) -> usize {
        self.layout.predictions.len()
    }

    /// Sample `samples` completions for each clip.
    pub fn rollout(&self, clips: &[&Clip], samples: usize, sampler: &mut Sampler) -> Result<Vec<Rollout>> {
        let images = image_batch(clips, self.dev())?;
        let ego = ego_batch(clips, self.vla.spec.vla.ego_tokens, self.dev())?;
        generate(
            self.vla,
            &GenInputs {
                layout: &self.layout,
                clips,
                images: &images,
                ego: &ego,
                samples,
                source: self.cfg.lwm,
                lwm: self.lwm,
                code_deltas: self.code_deltas,
            },
            sampler,
        )
    }

    /// R = −ADE of each rollout against its clip's future.
    pub fn rewards(&self, clips: &[&Clip], rs: &[Rollout]) -> Result<Vec<f64>> {
        rs.iter()
            .map(|r| {
                let clip = clips[r.clip];
                let pred = decode(&r.codes, self.code_deltas).with_context(|| format!("clip {}", clip.id))?;
                Ok(-ade(&pred, &clip.future_poses()))
            })
            .collect()
    }

    /// Teacher-forced inputs rebuilding the rollouts: discrete ids and the fed LWM vectors.
    fn teacher_batch(&self, rs: &[Rollout]) -> Result<(Tensor, Option<Tensor>)> {
        let layout = &self.layout;
        let mut ids = Vec::new();
        for r in rs {
            ids.extend(self.vla.discrete_ids(layout, |k| match k {
                TokenRef::Final { i } => r.codes[*i],
                TokenRef::Proposal { b, t, j } => r.proposals[*b][*t][*j],
                TokenRef::Text { .. } => unreachable!("no text tokens in GRPO layouts"),
            }));
        }
        let nd = ids.len() / rs.len();
        let discrete = Tensor::from_vec(ids, (rs.len(), nd), self.dev())?;
        let lwm = if layout.lwm_heads.is_empty() {
            None
        } else {
            let mut v = Vec::new();
            for r in rs {
                for (_, st) in &layout.lwm_heads {
                    v.extend_from_slice(match st {
                        LwmRef::Zero => &r.lwm0,
                        LwmRef::Branch { b, t } => &r.lwm[*b][*t],
                    });
                }
            }
            let (m, d) = (self.vla.spec.m, self.vla.spec.d_lwm);
            Some(Tensor::from_vec(v, (rs.len(), layout.lwm_heads.len(), m, d), self.dev())?)
        };
        Ok((discrete, lwm))
    }

    /// Sampled ids `(N, P)` in `layout.predictions` order, and the rollout's log-probs.
    fn sampled(&self, rs: &[Rollout]) -> (Vec<u32>, Vec<f32>) {
        let mut ids = Vec::with_capacity(rs.len() * self.tokens_per_completion());
        let mut lps = Vec::with_capacity(ids.capacity());
        for r in rs {
            for (_, k) in &self.layout.predictions {
                let (id, lp) = match k {
                    TokenRef::Final { i } => (r.codes[*i], r.logp[*i]),
                    TokenRef::Proposal { b, t, j } => (r.proposals[*b][*t][*j], r.proposal_logp[*b][*t][*j]),
                    TokenRef::Text { .. } => unreachable!("no text tokens in GRPO layouts"),
                };
                ids.push(id);
                lps.push(lp);
            }
        }
        (ids, lps)
    }

    /// Log-probs `(N, P)` of the sampled tokens under `vla` (temperature-scaled), plus the
    /// hidden states, f_phi outputs and the full log-softmax.
    fn score(
        &self,
        vla: &Vla,
        clips: &[&Clip],
        rs: &[Rollout],
        ids: &Tensor,
        probe: Option<&Tensor>,
    ) -> Result<Scored> {
        // One ViT pass per clip, shared by its group through a (differentiable) index_select.
        let images = image_batch(clips, self.dev())?;
        let ego = ego_batch(clips, vla.spec.vla.ego_tokens, self.dev())?;
        let rows = Tensor::new(rs.iter().map(|r| r.clip as u32).collect::<Vec<_>>(), self.dev())?;
        let prefix = vla.embed_prefix(&images, &ego)?.index_select(&rows, 0)?;
        let (discrete, lwm) = self.teacher_batch(rs)?;
        let out = vla.teacher_forward_from_prefix(&self.layout, &prefix, &discrete, lwm.as_ref())?;
        // `probe` (zeros, a Var in tests) exposes d loss / d hidden: candle keeps only Vars' grads.
        let hidden = match probe {
            Some(p) => (out.hidden + p)?,
            None => out.hidden,
        };
        let mut logits = vla.action_logits(&hidden)?;
        if self.cfg.temperature > 0.0 && self.cfg.temperature != 1.0 {
            logits = (logits / self.cfg.temperature)?;
        }
        let lsm = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let logp = lsm.gather(&ids.unsqueeze(D::Minus1)?, D::Minus1)?.squeeze(D::Minus1)?;
        Ok(Scored { logp, lsm, lwm_pred: out.lwm_pred })
    }

    /// The learner pass: the GRPO loss of `rs` with advantages `adv` (one per rollout).
    pub fn learn(&self, clips: &[&Clip], rs: &[Rollout], adv: &[f64]) -> Result<Learned> {
        self.learn_probed(clips, rs, adv, None)
    }

    /// [`Self::learn`] with `probe` added to the hidden states at the prediction positions.
    pub fn learn_probed(
        &self,
        clips: &[&Clip],
        rs: &[Rollout],
        adv: &[f64],
        probe: Option<&Tensor>,
    ) -> Result<Learned> {
        let n = rs.len();
        let p = self.tokens_per_completion();
        let (ids, rollout_lp) = self.sampled(rs);
        let ids = Tensor::from_vec(ids, (n, p), self.dev())?;
        let s = self.score(self.vla, clips, rs, &ids, probe)?;
        // Per-token weight A_j / (N · norm): the loss is −Σ w ⊙ log π.
        let norm = match self.cfg.normalize {
            GrpoNorm::Sum => n as f64,
            GrpoNorm::Token => (n * p) as f64,
        };
        let w: Vec<f32> = adv.iter().flat_map(|a| std::iter::repeat_n((a / norm) as f32, p)).collect();
        let w = Tensor::from_vec(w, (n, p), self.dev())?;
        let mut loss = (&s.logp * &w)?.sum_all()?.neg()?;
        let mut metrics = BTreeMap::new();
        if let (Some(reference), true) = (self.reference, self.cfg.kl_coef > 0.0) {
            let r = self.score(reference, clips, rs, &ids, None)?.logp.detach();
            let d = (r - &s.logp)?;
            let k3 = ((d.exp()? - &d)? - 1.0)?;
            // Logged per token; in the loss normalised like the policy term.
            metrics.insert("kl".into(), k3.mean_all()?.to_scalar::<f32>()? as f64);
            loss = (loss + ((k3.sum_all()? / norm)? * self.cfg.kl_coef)?)?;
        }

        // Diagnostics, no graph: mean log-prob and entropy per token kind, rollout mismatch.
        let lp: Vec<f32> = s.logp.detach().flatten_all()?.to_vec1()?;
        let lsm = s.lsm.detach();
        let ent: Vec<f32> = (lsm.exp()? * &lsm)?.sum(D::Minus1)?.neg()?.flatten_all()?.to_vec1()?;
        let mut sums = [[0f64; 3]; 2]; // [proposal, final] × [logp, entropy, count]
        let mut mismatch = 0f64;
        for row in 0..n {
            for (pi, (_, k)) in self.layout.predictions.iter().enumerate() {
                let i = row * p + pi;
                let kind = usize::from(matches!(k, TokenRef::Final { .. }));
                sums[kind][0] += lp[i] as f64;
                sums[kind][1] += ent[i] as f64;
                sums[kind][2] += 1.0;
                mismatch = mismatch.max((lp[i] - rollout_lp[i]).abs() as f64);
            }
        }
        for (kind, name) in [(0, "proposal"), (1, "final")] {
            if sums[kind][2] > 0.0 {
                metrics.insert(format!("logp_{name}"), sums[kind][0] / sums[kind][2]);
                metrics.insert(format!("entropy_{name}"), sums[kind][1] / sums[kind][2]);
            }
        }
        metrics.insert("logp_mismatch".into(), mismatch);
        Ok(Learned { loss, lwm_pred: s.lwm_pred, metrics })
    }
}

struct Scored {
    logp: Tensor,
    lsm: Tensor,
    lwm_pred: Option<Tensor>,
}

impl Objective for Grpo<'_> {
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
        let mut out = self.learn(&clips, &rs, &adv)?;
        let learn_fwd_s = t1.elapsed().as_secs_f64();

        let m = &mut out.metrics;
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
        Ok((out.loss, out.metrics))
    }

    /// Val ADE (mean over samples and clips) and minADE under the evaluation sampling protocol.
    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        let v = self.val_sampling;
        let mut sampler = Sampler::new(v.temperature, v.top_p, crate::rng::rng_for(v.seed, "grpo/val", 0));
        let (mut sum, mut min_sum, mut n) = (0f64, 0f64, 0usize);
        for chunk in self.val.chunks(v.chunk.max(1)) {
            let clips: Vec<&Clip> = chunk.iter().collect();
            let rs = self.rollout(&clips, v.samples, &mut sampler)?;
            let r = self.rewards(&clips, &rs)?;
            for grp in r.chunks(v.samples.max(1)) {
                sum += grp.iter().map(|x| -x).sum::<f64>() / grp.len() as f64;
                min_sum += grp.iter().map(|x| -x).fold(f64::INFINITY, f64::min);
                n += 1;
            }
        }
        ensure!(n > 0, "stage 2: no validation clips");
        Ok(BTreeMap::from([("ade".to_string(), sum / n as f64), ("min_ade".to_string(), min_sum / n as f64)]))
    }

    fn tokens_per_clip(&self) -> usize {
        // Each clip is generated G times and re-scored once per completion.
        self.cfg.group * self.layout.len()
    }
}

#[cfg(test)]
mod tests;
