//! Stage 2 (GRPO) on the Text-CoT baseline: the same objective as [`crate::train::grpo`] — G
//! completions per clip, R = −ADE of the decoded trajectory, group-centred advantages, one update
//! per rollout batch (ratio ≡ 1) — with the *sampled text* in the loss next to the action tokens:
//!
//! ```text
//! L = −(1/N) Σ_j A_j [ Σ_i log π(w_i^{(j)}) + log π([/TXT]^{(j)}) + Σ_t log π(a_t^{(j)}) ]
//! ```
//!
//! where the [/TXT] term is present only when the model sampled it (a [/TXT] forced at
//! `text.max_len` was not a decision of the policy). Completions have different lengths here:
//! `normalize = "sum"` is the formula above (longer texts weigh more), `"token"` divides by the
//! batch's total token count instead of N (TRL's "dapo" global token mean). Optional k3 KL
//! against the frozen init, per token, normalised the same way.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use candle_core::{Tensor, D};
use rand::Rng as _;

use super::generate::{generate_text, TextGenInputs, TextRollout};
use super::teacher::{target_logp, teacher_forward, TextSeq};
use super::tokenizer::TextTokenizer;
use crate::config::{GrpoConfig, GrpoNorm};
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::model::inputs::{ego_batch, image_batch};
use crate::model::sampling::Sampler;
use crate::model::vla::Vla;
use crate::rng::Rng;
use crate::train::grpo::{ade, decode, group_advantages, ValSampling};
use crate::train::runner::Objective;

pub struct TextGrpo<'a> {
    pub vla: &'a Vla,
    pub tok: &'a TextTokenizer,
    /// Frozen reference policy for the optional KL term.
    pub reference: Option<&'a Vla>,
    pub code_deltas: &'a [Pose2],
    pub train: &'a [Clip],
    pub val: &'a [Clip],
    pub cfg: GrpoConfig,
    pub val_sampling: ValSampling,
    /// `text.max_len`.
    pub max_len: usize,
    /// Mean text length of the last rollout batch (for tokens/s).
    pub mean_text: usize,
}

fn stats(xs: &[f64]) -> (f64, f64, f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let std = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, std, min, max)
}

impl<'a> TextGrpo<'a> {
    pub fn rollout(
        &self,
        clips: &[&Clip],
        samples: usize,
        sampler: &mut Sampler,
    ) -> Result<Vec<TextRollout>> {
        let dev = self.vla.device();
        let images = image_batch(clips, dev)?;
        let ego = ego_batch(clips, self.vla.spec.vla.ego_tokens, dev)?;
        let x = TextGenInputs { clips, images: &images, ego: &ego, samples, max_len: self.max_len };
        generate_text(self.vla, &x, self.tok, sampler)
    }

    pub fn rewards(&self, clips: &[&Clip], rs: &[TextRollout]) -> Result<Vec<f64>> {
        rs.iter()
            .map(|r| {
                let clip = clips[r.clip];
                let pred = decode(&r.codes, self.code_deltas).with_context(|| format!("clip {}", clip.id))?;
                Ok(-ade(&pred, &clip.future_poses()))
            })
            .collect()
    }

    /// Log-probs of every sampled token of `rs` under `vla` (temperature-scaled): text targets
    /// `(T,)` (in teacher order) and codes `(N, 64)`.
    fn score(&self, vla: &Vla, clips: &[&Clip], rs: &[TextRollout]) -> Result<super::teacher::TargetLogp> {
        let dev = self.vla.device();
        let images = image_batch(clips, dev)?;
        let ego = ego_batch(clips, vla.spec.vla.ego_tokens, dev)?;
        // One ViT pass per clip, shared by its group.
        let rows = Tensor::new(rs.iter().map(|r| r.clip as u32).collect::<Vec<_>>(), dev)?;
        let prefix = vla.embed_prefix(&images, &ego)?.index_select(&rows, 0)?;
        let seqs: Vec<TextSeq> =
            rs.iter().map(|r| TextSeq { text: &r.text, ended: r.ended, codes: &r.codes }).collect();
        let f = teacher_forward(vla, &prefix, &seqs)?;
        let codes: Vec<&[u32]> = rs.iter().map(|r| r.codes.as_slice()).collect();
        target_logp(vla, &f, &codes, self.cfg.temperature)
    }

    /// The learner pass: the GRPO loss of `rs` with advantages `adv` (one per rollout).
    pub fn learn(
        &self,
        clips: &[&Clip],
        rs: &[TextRollout],
        adv: &[f64],
    ) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let dev = self.vla.device();
        let n = rs.len();
        let s = self.score(self.vla, clips, rs)?;
        let text_per_row: Vec<usize> = rs.iter().map(|r| r.text.len() + r.ended as usize).collect();
        let total: usize = text_per_row.iter().sum::<usize>() + n * crate::model::sequence::TRAJ_LEN;
        let norm = match self.cfg.normalize {
            GrpoNorm::Sum => n as f64,
            GrpoNorm::Token => total as f64,
        };
        // Per-token weights A_j / norm; text targets are row-major (teacher order).
        let wt: Vec<f32> = text_per_row
            .iter()
            .zip(adv)
            .flat_map(|(&k, a)| std::iter::repeat_n((a / norm) as f32, k))
            .collect();
        let wa: Vec<f32> = adv
            .iter()
            .flat_map(|a| std::iter::repeat_n((a / norm) as f32, crate::model::sequence::TRAJ_LEN))
            .collect();
        let wa = Tensor::from_vec(wa, (n, crate::model::sequence::TRAJ_LEN), dev)?;
        let mut weighted = (&s.codes * &wa)?.sum_all()?;
        let wt_t = Tensor::from_vec(wt, text_per_row.iter().sum::<usize>(), dev)?;
        if let Some(t) = &s.text {
            weighted = (weighted + (t * &wt_t)?.sum_all()?)?;
        }
        let mut loss = weighted.neg()?;
        let mut m = BTreeMap::new();
        if let (Some(reference), true) = (self.reference, self.cfg.kl_coef > 0.0) {
            let r = self.score(reference, clips, rs)?;
            let k3 = |pol: &Tensor, refr: &Tensor| -> Result<Tensor> {
                let d = (refr.detach() - pol)?;
                Ok(((d.exp()? - &d)? - 1.0)?)
            };
            let mut kl = k3(&s.codes, &r.codes)?.sum_all()?;
            if let (Some(pt), Some(rt)) = (&s.text, &r.text) {
                kl = (kl + k3(pt, rt)?.sum_all()?)?;
            }
            m.insert("kl".into(), kl.to_scalar::<f32>()? as f64 / total as f64);
            loss = (loss + ((kl / norm)? * self.cfg.kl_coef)?)?;
        }
        // Diagnostics: mean log-prob per token kind and the rollout mismatch.
        let lp_codes: Vec<Vec<f32>> = s.codes.detach().to_vec2()?;
        let mut mismatch = 0f64;
        for (r, row) in rs.iter().zip(&lp_codes) {
            for (a, b) in row.iter().zip(&r.logp) {
                mismatch = mismatch.max((a - b).abs() as f64);
            }
        }
        let mean_final = lp_codes.iter().flatten().map(|&x| x as f64).sum::<f64>() / (n * 64) as f64;
        m.insert("logp_final".into(), mean_final);
        if let Some(t) = &s.text {
            let lt: Vec<f32> = t.detach().to_vec1()?;
            let want = rs.iter().flat_map(|r| r.text_logp.iter().copied().chain(r.end_logp));
            for (a, b) in lt.iter().zip(want) {
                mismatch = mismatch.max((a - b).abs() as f64);
            }
            m.insert("logp_text".into(), lt.iter().map(|&x| x as f64).sum::<f64>() / lt.len().max(1) as f64);
            let ent: Vec<f32> = {
                let lsm = s.text_lsm.as_ref().expect("text lsm with text").detach();
                (lsm.exp()? * &lsm)?.sum(D::Minus1)?.neg()?.to_vec1()?
            };
            m.insert(
                "entropy_text".into(),
                ent.iter().map(|&x| x as f64).sum::<f64>() / ent.len().max(1) as f64,
            );
        }
        m.insert("logp_mismatch".into(), mismatch);
        Ok((loss, m))
    }
}

impl Objective for TextGrpo<'_> {
    fn loss(&mut self, batch: &[usize], rng: &mut Rng) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let g = self.cfg.group;
        let clips: Vec<&Clip> = batch.iter().map(|&i| &self.train[i]).collect();
        let seed: u64 = rng.random();
        let mut sampler =
            Sampler::new(self.cfg.temperature, self.cfg.top_p, crate::rng::rng_for(seed, "grpo/rollout", 0));
        let t0 = Instant::now();
        let rs = self.rollout(&clips, g, &mut sampler)?;
        let rollout_s = t0.elapsed().as_secs_f64();
        let rewards = self.rewards(&clips, &rs)?;
        let adv = group_advantages(&rewards, g, self.cfg.std_advantage);
        let (loss, mut m) = self.learn(&clips, &rs, &adv)?;
        let (rm, rsd, rmin, rmax) = stats(&rewards);
        m.insert("reward_mean".into(), rm);
        m.insert("reward_std".into(), rsd);
        m.insert("reward_min".into(), rmin);
        m.insert("reward_max".into(), rmax);
        m.insert("ade".into(), -rm);
        let zero_var = rewards.chunks(g).filter(|grp| grp.iter().all(|r| *r == grp[0])).count();
        m.insert("zero_var_groups".into(), zero_var as f64 / clips.len() as f64);
        let (am, asd, amin, amax) = stats(&adv);
        m.insert("adv_mean".into(), am);
        m.insert("adv_std".into(), asd);
        m.insert("adv_min".into(), amin);
        m.insert("adv_max".into(), amax);
        let lens: Vec<f64> = rs.iter().map(|r| r.text.len() as f64).collect();
        let (tm, _, _, tmax) = stats(&lens);
        m.insert("text_tokens".into(), tm);
        m.insert("text_tokens_max".into(), tmax);
        m.insert("text_ended".into(), rs.iter().filter(|r| r.ended).count() as f64 / rs.len() as f64);
        m.insert("rollout_s".into(), rollout_s);
        m.insert("completions_per_s".into(), rs.len() as f64 / rollout_s.max(1e-9));
        self.mean_text = tm.round() as usize;
        Ok((loss, m))
    }

    /// Val ADE (mean over samples and clips), minADE and text length under the evaluation
    /// sampling protocol.
    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        let v = self.val_sampling;
        let mut sampler = Sampler::new(v.temperature, v.top_p, crate::rng::rng_for(v.seed, "grpo/val", 0));
        let (mut sum, mut min_sum, mut n, mut text, mut rows) = (0f64, 0f64, 0usize, 0usize, 0usize);
        for chunk in self.val.chunks(v.chunk.max(1)) {
            let clips: Vec<&Clip> = chunk.iter().collect();
            let rs = self.rollout(&clips, v.samples, &mut sampler)?;
            text += rs.iter().map(|r| r.text.len()).sum::<usize>();
            rows += rs.len();
            let r = self.rewards(&clips, &rs)?;
            for grp in r.chunks(v.samples.max(1)) {
                sum += grp.iter().map(|x| -x).sum::<f64>() / grp.len() as f64;
                min_sum += grp.iter().map(|x| -x).fold(f64::INFINITY, f64::min);
                n += 1;
            }
        }
        ensure!(n > 0, "stage 2: no validation clips");
        Ok(BTreeMap::from([
            ("ade".to_string(), sum / n as f64),
            ("min_ade".to_string(), min_sum / n as f64),
            ("text_tokens".to_string(), text as f64 / rows.max(1) as f64),
        ]))
    }

    fn tokens_per_clip(&self) -> usize {
        self.cfg.group * super::teacher::layout(self.vla, self.mean_text).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::tests::{tiny, word_tokenizer};

    /// The text GRPO loss reaches every trained parameter, and its gradient on the text tokens
    /// is the advantage-weighted score: with all advantages zero, the loss is exactly zero.
    #[test]
    fn text_grpo_loss_reaches_the_policy() {
        let t = tiny();
        let tok = word_tokenizer();
        let deltas: Vec<Pose2> = (0..16).map(|i| Pose2::new(0.1 * i as f64, 0.0, 0.0)).collect();
        let obj = TextGrpo {
            vla: &t.vla,
            tok: &tok,
            reference: None,
            code_deltas: &deltas,
            train: &t.clips,
            val: &t.clips,
            cfg: GrpoConfig { group: 3, normalize: GrpoNorm::Token, ..GrpoConfig::default() },
            val_sampling: ValSampling { temperature: 0.6, top_p: 0.98, samples: 2, seed: 0, chunk: 2 },
            max_len: 4,
            mean_text: 0,
        };
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let rs = obj.rollout(&clips, 3, &mut Sampler::new(1.0, 1.0, crate::rng::rng_for(4, "t", 0))).unwrap();
        let rewards = obj.rewards(&clips, &rs).unwrap();
        assert!(rewards.iter().all(|r| *r <= 0.0));
        let (loss, m) = obj.learn(&clips, &rs, &vec![0.0; rs.len()]).unwrap();
        assert_eq!(loss.to_scalar::<f32>().unwrap(), 0.0);
        assert!(m["logp_mismatch"] < 1e-4, "{m:?}");
        let adv = group_advantages(&rewards, 3, false);
        let adv: Vec<f64> =
            adv.iter().enumerate().map(|(i, a)| a + if i % 2 == 0 { 0.5 } else { -0.5 }).collect();
        let (loss, _) = obj.learn(&clips, &rs, &adv).unwrap();
        let grads = loss.backward().unwrap();
        let missing: Vec<String> = crate::nn::params::sorted_params(&t.varmap)
            .into_iter()
            .filter(|(n, _)| !n.starts_with("vla.lwm_"))
            .filter(|(_, v)| {
                !grads
                    .get(v.as_tensor())
                    .is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
            })
            .map(|(n, _)| n)
            .collect();
        assert!(missing.is_empty(), "no gradient reaches: {missing:?}");
    }
}
