//! Supervised stages (paper §3.3): Stage 0 — non-reasoning SFT on the 64 trajectory tokens
//! (variants `none`, and `lwm0` conditioned on GT LWM_0) — and Stage 1 — the latent-CoT cold
//! start, teacher-forced on [inputs, LWM_0, R^(1..B), a_1:64] with
//! L = CE(proposals) + CE(final) + λ·MSE(LWM_0 and every LWM_{t+1}).
//!
//! Losses are token means: CE(proposals) averages over the B·K·10 proposal tokens and CE(final)
//! over the 64 final tokens, so λ means the same thing for any (K, B). The MSE is the mean over
//! every element of every predicted LWM state.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor, D};

use super::runner::Objective;
use crate::codebook::Codebook;
use crate::config::LwmLoss;
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::lwm::features::{history_window, Window, WindowBatch};
use crate::lwm::targets::{action_conditioned_targets, BlockRequest};
use crate::lwm::LatentWorldModel;
use crate::model::inputs::ego_batch;
use crate::model::sequence::{Layout, LwmRef, TokenRef, Variant, BLOCK};
use crate::model::vla::{TeacherInputs, Vla};
use crate::nn::cross_entropy;
use crate::rng::Rng;
use rand::Rng as _;

/// GT trajectory tokens of every clip (closed-loop encoding from the t0 pose).
pub fn gt_codes(codebook: &Codebook, clips: &[Clip]) -> Vec<Vec<u32>> {
    clips.iter().map(|c| codebook.encode(&Pose2::IDENTITY, &c.future_poses())).collect()
}

/// L_lwm of the squared errors `sq` `(clips, states, M, d)`: their mean, or (the paper) their
/// sum over each clip's states, averaged over the clips.
pub fn lwm_loss(sq: &Tensor, kind: LwmLoss) -> Result<Tensor> {
    Ok(match kind {
        LwmLoss::Mean => sq.mean_all()?,
        LwmLoss::Sum => (sq.sum_all()? / sq.dim(0)? as f64)?,
    })
}

/// Stage-1 knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage1Opts {
    pub lambda: f64,
    pub lwm_loss: LwmLoss,
    /// `train.proposal_ce_weight`.
    pub proposal_ce: f64,
    /// Detach the LWM targets in the MSE (the encoder then learns only through the LWM inputs).
    pub stop_grad_targets: bool,
}

/// L_token: the final tokens' CE plus `w` × the proposal tokens' (when the layout has them).
fn token_loss(ce_final: &Tensor, ce_prop: Option<&Tensor>, w: f64) -> Result<Tensor> {
    Ok(match ce_prop {
        Some(cp) if w > 0.0 => (ce_final + (cp * w)?)?,
        _ => ce_final.clone(),
    })
}

/// Teacher-forced SFT objective for `none`, `lwm0` (Stage 0) and `latent` (Stage 1).
pub struct Sft<'a> {
    pub vla: &'a Vla,
    pub lwm: Option<&'a LatentWorldModel>,
    pub codebook: &'a Codebook,
    pub layout: Layout,
    pub train: &'a [Clip],
    pub val: &'a [Clip],
    pub train_codes: Vec<Vec<u32>>,
    pub val_codes: Vec<Vec<u32>>,
    /// Stage 1: `bank[clip][branch]` = the frozen teacher's first K·10 sampled codes.
    pub bank: Option<Vec<Vec<Vec<u32>>>>,
    pub stage1: Stage1Opts,
    pub val_batch: usize,
    /// Validation also reports the ADE of greedy plans on the first this many val clips.
    pub val_ade_clips: usize,
    /// `train.token_noise`: input final tokens replaced by random codes with this probability.
    pub token_noise: f64,
}

/// Per-batch loss parts.
struct Parts {
    loss: Tensor,
    /// The diagnostic regression head's plain ADE (m), when the VLA has one.
    reg_ade: Option<f64>,
    ce_final: f64,
    ce_prop: Option<f64>,
    mse_lwm0: Option<f64>,
    mse_lwm: Option<f64>,
    acc_final: f64,
}

impl<'a> Sft<'a> {
    fn device(&self) -> &Device {
        self.vla.device()
    }

    /// GT LWM inputs for `clips` in `layout.lwm_heads` order: `(Bc, states, M, d_lwm)`.
    fn lwm_inputs(&self, clips: &[&Clip], bank: &[&Vec<Vec<u32>>]) -> Result<Tensor> {
        let lwm = self.lwm.context("the lwm0/latent variants need the latent world model (--lwm-dir)")?;
        let dev = self.device();
        let ws: Vec<Window> = clips.iter().map(|c| history_window(c, lwm.cfg.agents)).collect();
        let refs: Vec<&Window> = ws.iter().collect();
        let lwm0 = lwm.encode(&WindowBatch::new(&refs, dev)?)?.unsqueeze(1)?; // (Bc, 1, M, d)
        let branch_states: Vec<(usize, usize)> = self
            .layout
            .lwm_heads
            .iter()
            .filter_map(|(_, r)| match r {
                LwmRef::Branch { b, t } => Some((*b, *t)),
                LwmRef::Zero => None,
            })
            .collect();
        if branch_states.is_empty() {
            return Ok(lwm0);
        }
        let deltas: Vec<Vec<Vec<Pose2>>> = bank
            .iter()
            .map(|bk| {
                branch_states
                    .iter()
                    .map(|&(b, t)| {
                        bk[b][..(t + 1) * BLOCK].iter().map(|&c| self.codebook.deltas[c as usize]).collect()
                    })
                    .collect()
            })
            .collect();
        let mut reqs = Vec::with_capacity(clips.len() * branch_states.len());
        for (ci, clip) in clips.iter().enumerate() {
            for (si, &(_, t)) in branch_states.iter().enumerate() {
                reqs.push(BlockRequest::of_proposal(clip, t, &deltas[ci][si], lwm.cfg.target_anchor));
            }
        }
        let tg = action_conditioned_targets(lwm, &reqs, dev)?;
        let (_, m, d) = tg.dims3()?;
        let tg = tg.reshape((clips.len(), branch_states.len(), m, d))?;
        Ok(Tensor::cat(&[lwm0, tg], 1)?)
    }

    fn parts(&self, clips: &[&Clip], codes: &[&Vec<u32>], bank: &[&Vec<Vec<u32>>]) -> Result<Parts> {
        self.parts_fed(clips, codes, codes, bank)
    }

    /// [`Self::parts`] with the final-action tokens fed as inputs taken from `fed` (targets
    /// stay `codes`).
    fn parts_fed(
        &self,
        clips: &[&Clip],
        codes: &[&Vec<u32>],
        fed: &[&Vec<u32>],
        bank: &[&Vec<Vec<u32>>],
    ) -> Result<Parts> {
        let dev = self.device();
        let layout = &self.layout;
        let images = self.vla.vision_batch(clips)?;
        let ego = ego_batch(clips, &self.vla.spec.vla, dev)?;
        let mut ids = Vec::new();
        for (ci, code) in fed.iter().enumerate() {
            ids.extend(self.vla.discrete_ids(layout, |r| match r {
                TokenRef::Final { i } => code[*i],
                TokenRef::Proposal { b, t, j } => bank[ci][*b][t * BLOCK + j],
                TokenRef::Text { .. } => unreachable!("text layouts are trained by the text-CoT objective"),
            }));
        }
        let n_disc = ids.len() / clips.len();
        let discrete = Tensor::from_vec(ids, (clips.len(), n_disc), dev)?;
        let lwm_in = if layout.spec.variant.uses_lwm() { Some(self.lwm_inputs(clips, bank)?) } else { None };
        let out = self.vla.teacher_forward(&TeacherInputs {
            layout,
            images: &images,
            ego: &ego,
            discrete: &discrete,
            lwm: lwm_in.as_ref(),
        })?;
        // Token CE, split into proposal and final positions.
        let logits = self.vla.action_logits(&out.hidden)?.contiguous()?; // (Bc, P, codes)
        let (bc, p, k) = logits.dims3()?;
        let mut targets = Vec::with_capacity(bc * p);
        for (ci, code) in codes.iter().enumerate() {
            for (_, r) in &layout.predictions {
                targets.push(match r {
                    TokenRef::Final { i } => code[*i],
                    TokenRef::Proposal { b, t, j } => bank[ci][*b][t * BLOCK + j],
                    TokenRef::Text { .. } => unreachable!(),
                });
            }
        }
        let is_final: Vec<bool> =
            layout.predictions.iter().map(|(_, r)| matches!(r, TokenRef::Final { .. })).collect();
        let targets = &targets;
        let is_final = &is_final;
        // The mean CE over the final or the proposal positions (one fused node each), and the
        // final positions' logits.
        let group = |want: bool| -> Result<Option<(Tensor, Tensor)>> {
            let pos: Vec<usize> = (0..p).filter(|&i| is_final[i] == want).collect();
            if pos.is_empty() {
                return Ok(None);
            }
            let idx = Tensor::new(pos.iter().map(|&i| i as u32).collect::<Vec<_>>(), dev)?;
            let rows = logits.index_select(&idx, 1)?.reshape(((), k))?;
            let tgt: Vec<u32> =
                (0..bc).flat_map(|ci| pos.iter().map(move |&i| targets[ci * p + i])).collect();
            let ce = cross_entropy(&rows, &Tensor::new(tgt, dev)?)?;
            Ok(Some((ce, rows)))
        };
        let (ce_final, final_logits) = group(true)?.expect("every layout ends with 64 final tokens");
        let ce_prop = group(false)?.map(|(ce, _)| ce);
        // Accuracy of the final tokens (argmax), for the log.
        let pred: Vec<u32> = final_logits.argmax(D::Minus1)?.to_vec1()?;
        let want = (0..bc).flat_map(|ci| (0..p).filter(|&i| is_final[i]).map(move |i| targets[ci * p + i]));
        let (hit, tot) = (pred.iter().zip(want).filter(|(a, b)| **a == *b).count(), pred.len());
        let mut loss = token_loss(&ce_final, ce_prop.as_ref(), self.stage1.proposal_ce)?;
        // The regression head on the state at [TRAJ] (the first prediction position): beside the
        // token loss, or (diagnostic) instead of it, the CE still logged.
        let mut reg_ade = None;
        if let Some(h) = self.vla.regression(&out.hidden.narrow(1, 0, 1)?.squeeze(1)?)? {
            use crate::model::privileged::{
                loss as reg_loss, poses_from_head, targets, PrivilegedBatch, PrivilegedInputs,
            };
            let base = PrivilegedBatch::new(clips, PrivilegedInputs::Ego, 0, false, dev)?.base;
            let (l, ade, _) = reg_loss(&poses_from_head(&h, &base)?, &targets(clips, dev)?, 1.0)?;
            let v = &self.vla.spec.vla;
            let l = (l * v.regression_weight)?;
            loss = if v.regression_only { l } else { (loss + l)? };
            reg_ade = Some(ade);
        }
        let (mut mse_lwm0, mut mse_lwm) = (None, None);
        if let (Some(pred), Some(tgt)) = (&out.lwm_pred, &lwm_in) {
            if layout.spec.variant == Variant::Latent {
                let tgt = if self.stage1.stop_grad_targets { tgt.detach() } else { tgt.clone() };
                let sq = (pred - &tgt)?.sqr()?; // (Bc, S, M, d)
                let mse = lwm_loss(&sq, self.stage1.lwm_loss)?;
                mse_lwm0 = Some(sq.narrow(1, 0, 1)?.mean_all()?.to_scalar::<f32>()? as f64);
                let s = sq.dim(1)?;
                if s > 1 {
                    mse_lwm = Some(sq.narrow(1, 1, s - 1)?.mean_all()?.to_scalar::<f32>()? as f64);
                }
                loss = (loss + (mse * self.stage1.lambda)?)?;
            }
        }
        Ok(Parts {
            ce_final: ce_final.to_scalar::<f32>()? as f64,
            ce_prop: ce_prop.map(|t| t.to_scalar::<f32>().map(|v| v as f64)).transpose()?,
            mse_lwm0,
            mse_lwm,
            acc_final: hit as f64 / tot.max(1) as f64,
            loss,
            reg_ade,
        })
    }

    fn record(p: &Parts) -> BTreeMap<String, f64> {
        let mut m =
            BTreeMap::from([("ce_final".to_string(), p.ce_final), ("acc_final".to_string(), p.acc_final)]);
        if let Some(v) = p.ce_prop {
            m.insert("ce_prop".into(), v);
        }
        if let Some(v) = p.mse_lwm0 {
            m.insert("mse_lwm0".into(), v);
        }
        if let Some(v) = p.mse_lwm {
            m.insert("mse_lwm".into(), v);
        }
        if let Some(v) = p.reg_ade {
            m.insert("reg_ade".into(), v);
        }
        m
    }

    fn rows<'b>(
        &'b self,
        clips: &'b [Clip],
        codes: &'b [Vec<u32>],
        idx: &[usize],
    ) -> (Vec<&'b Clip>, Vec<&'b Vec<u32>>, Vec<&'b Vec<Vec<u32>>>) {
        static EMPTY: Vec<Vec<u32>> = Vec::new();
        let bank: Vec<&Vec<Vec<u32>>> = idx
            .iter()
            .map(|&i| {
                self.bank.as_ref().filter(|_| std::ptr::eq(clips, self.train)).map_or(&EMPTY, |b| &b[i])
            })
            .collect();
        (idx.iter().map(|&i| &clips[i]).collect(), idx.iter().map(|&i| &codes[i]).collect(), bank)
    }
}

/// Mean ADE over the first `n` val clips of the plans `decode` returns for each chunk of
/// `batch` clips (`(row in the chunk, 64 codes)`, given the chunk's images and ego tokens).
fn greedy_ade_of(
    vla: &Vla,
    val: &[Clip],
    n: usize,
    batch: usize,
    codebook: &Codebook,
    mut decode: impl FnMut(&[&Clip], &Tensor, &Tensor) -> Result<Vec<(usize, Vec<u32>)>>,
) -> Result<f64> {
    let clips: Vec<&Clip> = val.iter().take(n).collect();
    anyhow::ensure!(!clips.is_empty(), "validation ADE: no validation clips");
    let mut sum = 0.0;
    for chunk in clips.chunks(batch.max(1)) {
        let dev = vla.device();
        let (images, ego) = (vla.vision_batch(chunk)?, ego_batch(chunk, &vla.spec.vla, dev)?);
        for (row, codes) in decode(chunk, &images, &ego)? {
            let clip = chunk[row];
            let plan = crate::codebook::decode_with(&codebook.deltas, &Pose2::IDENTITY, &codes)
                .with_context(|| format!("validation ADE, clip {}", clip.id))?;
            sum += crate::geometry::ade(&plan, &clip.future_poses());
        }
    }
    Ok(sum / clips.len() as f64)
}

impl<'a> Sft<'a> {
    /// Mean ADE of the greedy plan (LWM from f_phi, as deployed) over the first
    /// `val_ade_clips` val clips: what the model would drive now, cheaply.
    fn greedy_ade(&self) -> Result<f64> {
        let mut sampler = crate::model::sampling::Sampler::greedy();
        greedy_ade_of(
            self.vla,
            self.val,
            self.val_ade_clips,
            self.val_batch,
            self.codebook,
            |chunk, images, ego| {
                let inputs = crate::model::generate::GenInputs {
                    layout: &self.layout,
                    clips: chunk,
                    images,
                    ego,
                    samples: 1,
                    source: crate::config::LwmSource::Pred,
                    lwm: self.lwm,
                    code_deltas: &self.codebook.deltas,
                    rewrite: None,
                };
                let rollouts = crate::model::generate::generate(self.vla, &inputs, &mut sampler)?;
                Ok(rollouts.into_iter().map(|r| (r.clip, r.codes)).collect())
            },
        )
    }
}

impl<'a> Objective for Sft<'a> {
    fn loss(&mut self, batch: &[usize], rng: &mut Rng) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let (clips, codes, bank) = self.rows(self.train, &self.train_codes, batch);
        let p = if self.token_noise > 0.0 {
            let noisy = noisy_codes(&codes, self.token_noise, self.codebook.k(), rng);
            let fed: Vec<&Vec<u32>> = noisy.iter().collect();
            self.parts_fed(&clips, &codes, &fed, &bank)?
        } else {
            self.parts(&clips, &codes, &bank)?
        };
        let m = Self::record(&p);
        Ok((p.loss, m))
    }

    /// Validation loss. Stage 1 validates with proposals taken from the val clip's own GT tokens
    /// (the first K·10 codes for every branch): the val split has no proposal bank.
    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        let n = self.val.len();
        let mut sums: BTreeMap<String, f64> = BTreeMap::new();
        let mut batches = 0usize;
        let b = self.layout.spec.b;
        let gt_bank: Vec<Vec<Vec<u32>>> = self.val_codes.iter().map(|c| vec![c.clone(); b.max(1)]).collect();
        for start in (0..n).step_by(self.val_batch.max(1)) {
            let idx: Vec<usize> = (start..(start + self.val_batch).min(n)).collect();
            let clips: Vec<&Clip> = idx.iter().map(|&i| &self.val[i]).collect();
            let codes: Vec<&Vec<u32>> = idx.iter().map(|&i| &self.val_codes[i]).collect();
            let bank: Vec<&Vec<Vec<u32>>> = idx.iter().map(|&i| &gt_bank[i]).collect();
            let p = self.parts(&clips, &codes, &bank)?;
            *sums.entry("loss".into()).or_default() += p.loss.to_scalar::<f32>()? as f64;
            for (k, v) in Self::record(&p) {
                *sums.entry(k).or_default() += v;
            }
            batches += 1;
        }
        let mut m: BTreeMap<String, f64> =
            sums.into_iter().map(|(k, v)| (k, v / batches.max(1) as f64)).collect();
        if self.val_ade_clips > 0 {
            m.insert("ade".into(), self.greedy_ade()?);
        }
        Ok(m)
    }

    fn tokens_per_clip(&self) -> usize {
        self.layout.len()
    }
}

/// Stage-0 SFT of the Text-CoT baseline: teacher-forced on [inputs, [TXT] rationale [/TXT],
/// [TRAJ] a_1:64] with L = CE(final) + w·CE(text). CE(text) is the mean over the text tokens
/// and the [/TXT] of rationales that ended within `text.max_len` (a cut one is not taught to
/// stop); CE(final) the mean over the 64 action tokens, as in [`Sft`].
pub struct TextSft<'a> {
    pub vla: &'a Vla,
    pub train: &'a [Clip],
    pub val: &'a [Clip],
    pub train_codes: Vec<Vec<u32>>,
    pub val_codes: Vec<Vec<u32>>,
    pub train_text: Vec<crate::text::TextRow>,
    pub val_text: Vec<crate::text::TextRow>,
    /// w (`text.loss_weight`).
    pub text_weight: f64,
    pub val_batch: usize,
    /// Validation also writes a greedy rationale and plan for the first this many val clips and
    /// logs the plan's ADE (the learning curve, as [`Sft`]'s); 0: off.
    pub val_ade_clips: usize,
    pub codebook: &'a Codebook,
    pub tokenizer: &'a crate::text::tokenizer::TextTokenizer,
    /// [/TXT] is forced after this many text tokens (`text.max_len`).
    pub max_len: usize,
    /// As [`Sft`]'s, so every row trains its action tokens the same way.
    pub token_noise: f64,
}

/// Each code replaced by a uniformly drawn one with probability `p` (the fed inputs of
/// `train.token_noise`; the targets stay the ground truth).
fn noisy_codes(codes: &[&Vec<u32>], p: f64, k: usize, rng: &mut Rng) -> Vec<Vec<u32>> {
    codes
        .iter()
        .map(|c| {
            c.iter().map(|&x| if rng.random_bool(p) { rng.random_range(0..k as u32) } else { x }).collect()
        })
        .collect()
}

struct TextParts {
    loss: Tensor,
    metrics: BTreeMap<String, f64>,
}

impl TextSft<'_> {
    /// Mean ADE of the greedy completions (rationale, then plan) on the first `val_ade_clips`
    /// val clips.
    fn greedy_ade(&self) -> Result<f64> {
        let mut sampler = crate::model::sampling::Sampler::greedy();
        greedy_ade_of(
            self.vla,
            self.val,
            self.val_ade_clips,
            self.val_batch,
            self.codebook,
            |clips, images, ego| {
                let inputs = crate::text::generate::TextGenInputs {
                    clips,
                    images,
                    ego,
                    samples: 1,
                    max_len: self.max_len,
                };
                let rollouts =
                    crate::text::generate::generate_text(self.vla, &inputs, self.tokenizer, &mut sampler)?;
                Ok(rollouts.into_iter().map(|r| (r.clip, r.codes)).collect())
            },
        )
    }

    /// `fed`: the action tokens given as inputs (the targets `codes`, or a noisy copy).
    fn parts(
        &self,
        clips: &[&Clip],
        codes: &[&Vec<u32>],
        fed: &[&Vec<u32>],
        text: &[&crate::text::TextRow],
    ) -> Result<TextParts> {
        use crate::text::teacher::{target_logp, teacher_forward, TextSeq};
        let dev = self.vla.device();
        let images = self.vla.vision_batch(clips)?;
        let ego = ego_batch(clips, &self.vla.spec.vla, dev)?;
        let rows: Vec<TextSeq> =
            text.iter().zip(fed).map(|(t, c)| TextSeq { text: &t.ids, ended: t.ended, codes: c }).collect();
        let f = teacher_forward(self.vla, &self.vla.embed_prefix(&images, &ego)?, &rows)?;
        let code_refs: Vec<&[u32]> = codes.iter().map(|c| c.as_slice()).collect();
        let lp = target_logp(self.vla, &f, &code_refs, 1.0)?;
        let ce_final = lp.codes.mean_all()?.neg()?;
        let mut loss = ce_final.clone();
        let mut metrics = BTreeMap::new();
        if let Some(t) = &lp.text {
            let ce_text = t.mean_all()?.neg()?;
            metrics.insert("ce_text".to_string(), ce_text.to_scalar::<f32>()? as f64);
            loss = (loss + (ce_text * self.text_weight)?)?;
        }
        let pred: Vec<Vec<u32>> = lp.codes_lsm.argmax(D::Minus1)?.to_vec2()?;
        let hit: usize =
            pred.iter().zip(codes).map(|(p, c)| p.iter().zip(c.iter()).filter(|(a, b)| a == b).count()).sum();
        metrics.insert("ce_final".into(), ce_final.to_scalar::<f32>()? as f64);
        metrics
            .insert("acc_final".into(), hit as f64 / (codes.len() * crate::model::sequence::TRAJ_LEN) as f64);
        metrics.insert(
            "text_tokens".into(),
            text.iter().map(|t| t.ids.len()).sum::<usize>() as f64 / text.len().max(1) as f64,
        );
        Ok(TextParts { loss, metrics })
    }
}

impl Objective for TextSft<'_> {
    fn loss(&mut self, batch: &[usize], rng: &mut Rng) -> Result<(Tensor, BTreeMap<String, f64>)> {
        let clips: Vec<&Clip> = batch.iter().map(|&i| &self.train[i]).collect();
        let codes: Vec<&Vec<u32>> = batch.iter().map(|&i| &self.train_codes[i]).collect();
        let text: Vec<&crate::text::TextRow> = batch.iter().map(|&i| &self.train_text[i]).collect();
        let noisy =
            (self.token_noise > 0.0).then(|| noisy_codes(&codes, self.token_noise, self.codebook.k(), rng));
        let fed: Vec<&Vec<u32>> = noisy.as_ref().map_or_else(|| codes.clone(), |n| n.iter().collect());
        let p = self.parts(&clips, &codes, &fed, &text)?;
        Ok((p.loss, p.metrics))
    }

    fn validate(&mut self) -> Result<BTreeMap<String, f64>> {
        let n = self.val.len();
        let mut sums: BTreeMap<String, f64> = BTreeMap::new();
        let mut batches = 0usize;
        for start in (0..n).step_by(self.val_batch.max(1)) {
            let idx: Vec<usize> = (start..(start + self.val_batch).min(n)).collect();
            let clips: Vec<&Clip> = idx.iter().map(|&i| &self.val[i]).collect();
            let codes: Vec<&Vec<u32>> = idx.iter().map(|&i| &self.val_codes[i]).collect();
            let text: Vec<&crate::text::TextRow> = idx.iter().map(|&i| &self.val_text[i]).collect();
            let p = self.parts(&clips, &codes, &codes, &text)?;
            *sums.entry("loss".into()).or_default() += p.loss.to_scalar::<f32>()? as f64;
            for (k, v) in p.metrics {
                *sums.entry(k).or_default() += v;
            }
            batches += 1;
        }
        let mut m: BTreeMap<String, f64> =
            sums.into_iter().map(|(k, v)| (k, v / batches.max(1) as f64)).collect();
        if self.val_ade_clips > 0 {
            m.insert("ade".into(), self.greedy_ade()?);
        }
        Ok(m)
    }

    fn tokens_per_clip(&self) -> usize {
        let mean_text =
            self.train_text.iter().map(|t| t.ids.len()).sum::<usize>() / self.train_text.len().max(1);
        crate::text::teacher::layout(self.vla, mean_text).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_noise_replaces_inputs_at_its_rate_and_stays_in_the_vocabulary() {
        let codes: Vec<Vec<u32>> = (0..50).map(|i| (0..64).map(|j| (i * 64 + j) % 256).collect()).collect();
        let refs: Vec<&Vec<u32>> = codes.iter().collect();
        let draw = |p, seed| noisy_codes(&refs, p, 256, &mut crate::rng::rng_for(seed, "noise-test", 0));
        assert_eq!(draw(0.0, 1), codes);
        let noisy = draw(0.5, 1);
        assert_eq!(noisy, draw(0.5, 1), "same seed, same inputs");
        let changed = noisy.iter().flatten().zip(codes.iter().flatten()).filter(|(a, b)| a != b).count();
        // p · (1 − 1/k) of 3 200 tokens ≈ 1 594; 6 standard deviations either side.
        assert!((1420..1770).contains(&changed), "{changed} of 3200 changed");
        assert!(noisy.iter().flatten().all(|&c| c < 256));
    }

    /// Two clips, two states of M = 1 × d = 2: squared errors 1, 4 | 0, 1 and 9, 0 | 4, 4. The
    /// mean is 23 / 8; the paper's sum over each clip's states is (6 + 17) / 2 clips.
    #[test]
    fn proposal_ce_weight_scales_only_the_proposal_term() {
        let dev = Device::Cpu;
        let (f, p) = (Tensor::new(2f32, &dev).unwrap(), Tensor::new(3f32, &dev).unwrap());
        let v = |w| super::token_loss(&f, Some(&p), w).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!((v(1.0), v(0.5), v(0.0)), (5.0, 3.5, 2.0));
        assert_eq!(super::token_loss(&f, None, 1.0).unwrap().to_scalar::<f32>().unwrap(), 2.0);
    }

    #[test]
    fn lwm_loss_by_hand() {
        let dev = Device::Cpu;
        let pred = Tensor::from_vec(vec![1f32, 2., 0., 1., 3., 0., 2., 2.], (2, 2, 1, 2), &dev).unwrap();
        let tgt = Tensor::zeros((2, 2, 1, 2), candle_core::DType::F32, &dev).unwrap();
        let sq = (pred - tgt).unwrap().sqr().unwrap();
        let v = |k| lwm_loss(&sq, k).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(v(LwmLoss::Mean), 23.0 / 8.0);
        assert_eq!(v(LwmLoss::Sum), 23.0 / 2.0);
    }
}
