//! The latent-CoT policy for [`super::Grpo`]. The loss is
//!
//! ```text
//! L = −(1/G) Σ_j A_j Σ_t log π(x_t^{(j)} | context_t^{(j)})
//! ```
//!
//! over every *sampled discrete* token of completion j — proposal and final action tokens. LWM
//! positions carry no term: their vectors are fed back as fixed inputs, exactly those the rollout
//! used (f_phi's predictions, or GT with `lwm = "gt"`), so f_phi receives no gradient in Stage 2.

use std::collections::BTreeMap;

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor, D};

use super::Policy;
use crate::config::{GrpoConfig, GrpoNorm};
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::lwm::LatentWorldModel;
use crate::model::generate::{generate, GenInputs, Rollout};
use crate::model::inputs::ego_batch;
use crate::model::sampling::Sampler;
use crate::model::sequence::{Layout, LwmRef, TokenRef, Variant};
use crate::model::vla::Vla;

/// What the learner pass returns.
pub struct Learned {
    /// Scalar loss with a graph.
    pub loss: Tensor,
    /// f_phi's outputs at the LWM heads (which the loss must not use).
    pub lwm_pred: Option<Tensor>,
    pub metrics: BTreeMap<String, f64>,
}

/// The latent-CoT policy (and the baselines, whose layouts have no reasoning): every sampled
/// discrete token of a completion carries its advantage.
pub struct LatentPolicy<'a> {
    pub vla: &'a Vla,
    /// The LWM encoder (rollouts with `lwm = "gt"`); frozen.
    pub lwm: Option<&'a LatentWorldModel>,
    /// Frozen reference policy for the optional KL term.
    pub reference: Option<&'a Vla>,
    pub code_deltas: &'a [Pose2],
    pub layout: Layout,
}

impl<'a> LatentPolicy<'a> {
    pub fn new(
        vla: &'a Vla,
        variant: Variant,
        lwm: Option<&'a LatentWorldModel>,
        reference: Option<&'a Vla>,
        code_deltas: &'a [Pose2],
        cfg: &GrpoConfig,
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
        Ok(Self { vla, lwm, reference, code_deltas, layout })
    }

    fn dev(&self) -> &Device {
        self.vla.device()
    }

    /// Sampled discrete tokens per completion.
    pub fn tokens_per_completion(&self) -> usize {
        self.layout.predictions.len()
    }

    /// Sample `samples` completions for each clip.
    pub fn rollout(
        &self,
        cfg: &GrpoConfig,
        clips: &[&Clip],
        samples: usize,
        sampler: &mut Sampler,
    ) -> Result<Vec<Rollout>> {
        let images = self.vla.vision_batch(clips)?;
        let ego = ego_batch(clips, &self.vla.spec.vla, self.dev())?;
        generate(
            self.vla,
            &GenInputs {
                layout: &self.layout,
                clips,
                images: &images,
                ego: &ego,
                samples,
                source: cfg.lwm,
                lwm: self.lwm,
                code_deltas: self.code_deltas,
                rewrite: None,
            },
            sampler,
        )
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
        cfg: &GrpoConfig,
        vla: &Vla,
        clips: &[&Clip],
        rs: &[Rollout],
        ids: &Tensor,
        probe: Option<&Tensor>,
    ) -> Result<Scored> {
        // One ViT pass per clip, shared by its group through a (differentiable) index_select.
        let images = vla.vision_batch(clips)?;
        let ego = ego_batch(clips, &vla.spec.vla, self.dev())?;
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
        if cfg.temperature > 0.0 && cfg.temperature != 1.0 {
            logits = (logits / cfg.temperature)?;
        }
        let lsm = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let logp = lsm.gather(&ids.unsqueeze(D::Minus1)?, D::Minus1)?.squeeze(D::Minus1)?;
        Ok(Scored { logp, lsm, lwm_pred: out.lwm_pred })
    }

    /// The learner pass: the GRPO loss of `rs` with advantages `adv` (one per rollout).
    pub fn learn(&self, cfg: &GrpoConfig, clips: &[&Clip], rs: &[Rollout], adv: &[f64]) -> Result<Learned> {
        self.learn_probed(cfg, clips, rs, adv, None)
    }

    /// [`Self::learn`] with `probe` added to the hidden states at the prediction positions.
    pub fn learn_probed(
        &self,
        cfg: &GrpoConfig,
        clips: &[&Clip],
        rs: &[Rollout],
        adv: &[f64],
        probe: Option<&Tensor>,
    ) -> Result<Learned> {
        let n = rs.len();
        let p = self.tokens_per_completion();
        let (ids, rollout_lp) = self.sampled(rs);
        let ids = Tensor::from_vec(ids, (n, p), self.dev())?;
        let s = self.score(cfg, self.vla, clips, rs, &ids, probe)?;
        // Per-token weight A_j / (N · norm): the loss is −Σ w ⊙ log π.
        let norm = match cfg.normalize {
            GrpoNorm::Sum => n as f64,
            GrpoNorm::Token => (n * p) as f64,
        };
        let w: Vec<f32> = adv.iter().flat_map(|a| std::iter::repeat_n((a / norm) as f32, p)).collect();
        let w = Tensor::from_vec(w, (n, p), self.dev())?;
        let mut loss = (&s.logp * &w)?.sum_all()?.neg()?;
        let mut metrics = BTreeMap::new();
        if let (Some(reference), true) = (self.reference, cfg.kl_coef > 0.0) {
            let r = self.score(cfg, reference, clips, rs, &ids, None)?.logp.detach();
            let d = (r - &s.logp)?;
            let k3 = ((d.exp()? - &d)? - 1.0)?;
            // Logged per token; in the loss normalised like the policy term.
            metrics.insert("kl".into(), k3.mean_all()?.to_scalar::<f32>()? as f64);
            loss = (loss + ((k3.sum_all()? / norm)? * cfg.kl_coef)?)?;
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

impl Policy for LatentPolicy<'_> {
    type Rollout = Rollout;

    fn rollout(
        &self,
        cfg: &GrpoConfig,
        clips: &[&Clip],
        samples: usize,
        sampler: &mut Sampler,
    ) -> Result<Vec<Rollout>> {
        LatentPolicy::rollout(self, cfg, clips, samples, sampler)
    }

    fn clip_and_codes(r: &Rollout) -> (usize, &[u32]) {
        (r.clip, &r.codes)
    }

    fn policy_loss(
        &self,
        cfg: &GrpoConfig,
        clips: &[&Clip],
        rs: &[Rollout],
        adv: &[f64],
    ) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let out = self.learn(cfg, clips, rs, adv)?;
        Ok((out.loss, out.metrics))
    }

    fn sequence_len(&self) -> usize {
        self.layout.len()
    }
}
