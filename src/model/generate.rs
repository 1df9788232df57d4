//! Latent-CoT generation with the KV cache (paper §3.2), walking the token layout of
//! [`super::sequence`]: the shared prefix (images, ego, [LWM0], LWM_0) is computed once per clip
//! and the cache is forked into the samples; then, in layout order, each branch's K blocks of 10
//! sampled proposal tokens, each followed by M LWM tokens (predicted by f_phi, or — `--lwm gt` —
//! encoded from GT boxes re-centred along the sampled block); then [TRAJ] and the 64 final
//! tokens. All rows of a call advance in lockstep, one decoder step per token.

use std::ops::Range;

use anyhow::{bail, ensure, Context, Result};
use candle_core::Tensor;

use super::sampling::Sampler;
use super::sequence::{Layout, LwmRef, Slot, TokenRef, Variant, BLOCK, TRAJ_LEN};
use super::vla::Vla;
use crate::config::LwmSource;
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::lwm::features::{history_window, Window, WindowBatch};
use crate::lwm::targets::{block_windows, BlockRequest};
use crate::lwm::LatentWorldModel;

/// One sampled completion.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// Row of the clip in the call's `clips`, and the sample index.
    pub clip: usize,
    pub sample: usize,
    /// `[B][K][10]` proposal codes and their log-probs.
    pub proposals: Vec<Vec<[u32; BLOCK]>>,
    pub proposal_logp: Vec<Vec<[f32; BLOCK]>>,
    /// The 64 final codes and their log-probs.
    pub codes: Vec<u32>,
    pub logp: Vec<f32>,
    /// LWM vectors fed to the model, `M · d_lwm` each: LWM_0 and `[B][K]` LWM_{t+1}.
    pub lwm0: Vec<f32>,
    pub lwm: Vec<Vec<Vec<f32>>>,
    /// Decoder forward calls made for this completion's batch (cost accounting).
    pub decoder_calls: usize,
}

/// An evaluation-time rewrite of the reasoning the final action reads (the usage ablations).
/// The reasoning is generated as usual; then, before [TRAJ], it is fed again from the fork,
/// rewritten, and the final tokens are sampled after the rewritten reasoning with the draws they
/// would have had without it (fed tokens draw nothing), so only what the action reads differs.
#[derive(Debug, Clone, Copy)]
pub enum Rewrite<'a> {
    /// Every LWM_{t+1} replaced by the completion's own LWM_0.
    Lwm0,
    /// Every LWM_{t+1} encoded from another clip's GT boxes (`donors[c]` for clip c of the call)
    /// along the completion's own proposal blocks. Needs `LwmSource::Gt`.
    OtherClip(&'a [&'a Clip]),
    /// Branch b's proposal blocks replaced by branch (b + 1) mod B's (B = 2: the two swapped);
    /// every LWM state stays in place, so each now follows a proposal it does not describe.
    RotateProposals,
    /// The proposal blocks replaced by `blocks[row]` (`[B][K]`, one per completion); the LWM
    /// states are computed along them as in generation.
    Proposals(&'a [Vec<Vec<[u32; BLOCK]>>]),
}

/// What the rewritten pass feeds: every completion's proposal blocks, and its LWM states.
struct Forced<'a> {
    proposals: Vec<Vec<Vec<[u32; BLOCK]>>>,
    lwm: ForcedLwm<'a>,
}

enum ForcedLwm<'a> {
    /// As in generation (f_phi, or the GT encoder along the fed proposals).
    Computed,
    /// `[row][b][t]`, `M · d_lwm` each.
    Fixed(Vec<Vec<Vec<Vec<f32>>>>),
    /// The GT encoder over `donors[clip]` along the fed proposals.
    Donors(&'a [&'a Clip]),
}

/// What a generation call needs besides the model.
pub struct GenInputs<'a> {
    pub layout: &'a Layout,
    pub clips: &'a [&'a Clip],
    /// `(C · images_per_clip, 3, H, W)` and `(C, ego_tokens, F)`.
    pub images: &'a Tensor,
    pub ego: &'a Tensor,
    pub samples: usize,
    pub source: LwmSource,
    /// The latent world model (needed for `Gt` and for LWM_0 of `lwm0`/`latent` with `Gt`).
    pub lwm: Option<&'a LatentWorldModel>,
    /// Δ-pose of each motion code (the codebook), to integrate proposals for `Gt` targets.
    pub code_deltas: &'a [Pose2],
    /// A usage ablation of the latent reasoning (evaluation only); `None` in training and RL.
    pub rewrite: Option<Rewrite<'a>>,
}

fn rows_of(t: &Tensor) -> Result<Vec<Vec<f32>>> {
    let n = t.dim(0)?;
    Ok(t.reshape((n, t.elem_count() / n))?.to_vec2::<f32>()?)
}

/// The decoder calls of a generation, as ranges of `layout`'s slots in order. The slots after
/// the last range (the final code) are sampled but never fed: no prediction reads their hidden
/// state.
///
/// The shared part ([`Layout::shared_len`]) is fed once per clip: its slots go in one call up to
/// each position f_phi reads, an LWM state's M vectors in a call of their own, and its last slot,
/// which predicts the first sampled token, alone; then the cache is forked into the samples.
/// After the fork every input depends on the previous call's output, so each token and each LWM
/// state is a call of its own.
fn decoder_calls(layout: &Layout) -> Vec<Range<usize>> {
    let slots = &layout.slots;
    let fork = layout.shared_len().saturating_sub(1);
    let is_lwm = |p: usize| matches!(slots[p], Slot::Lwm(..));
    let is_head = |p: usize| layout.lwm_heads.iter().any(|(q, _)| *q == p);
    let mut calls: Vec<Range<usize>> = Vec::new();
    let mut p = 0;
    while p + 1 < slots.len() {
        let end = match slots[p] {
            Slot::Image(_) | Slot::Ego(_) => layout.prefix_len,
            Slot::Lwm(..) => p + layout.spec.m,
            Slot::Special(_) | Slot::Token(_) => p + 1,
        };
        let joins = end <= fork
            && !is_lwm(p)
            && calls.last().is_some_and(|c| !is_lwm(c.start) && !is_head(c.end - 1));
        match calls.last_mut() {
            Some(c) if joins => c.end = end,
            _ => calls.push(p..end),
        }
        p = end;
    }
    calls
}

/// `v[b][t]`, growing `v` as the walk reaches a new branch or block.
fn at<T: Default>(v: &mut Vec<Vec<T>>, b: usize, t: usize) -> &mut T {
    if v.len() <= b {
        v.resize_with(b + 1, Vec::new);
    }
    if v[b].len() <= t {
        v[b].resize_with(t + 1, T::default);
    }
    &mut v[b][t]
}

/// What a slot (or the M slots of an LWM state, or the image/ego prefix) holds once taken.
enum Input {
    Prefix,
    Ids(Vec<u32>),
    /// `(rows, M, d_lwm)`.
    Lwm(Tensor),
}

/// The state of one generation call as it walks the layout.
struct Walk<'a, 'g> {
    vla: &'a Vla,
    x: &'a GenInputs<'g>,
    sampler: &'a mut Sampler,
    samples: usize,
    /// Before the cache is forked a batch row is a clip; after it row `r` is completion `r`
    /// (sample `r % samples` of clip `r / samples`).
    forked: bool,
    out: Vec<Rollout>,
    /// Set for the rewritten pass: what it feeds instead of sampling and computing.
    forced: Option<Forced<'g>>,
}

impl<'g> Walk<'_, 'g> {
    fn rows(&self) -> usize {
        if self.forked {
            self.out.len()
        } else {
            self.x.clips.len()
        }
    }

    /// The batch row holding completion `r`'s inputs.
    fn row_of(&self, r: usize) -> usize {
        if self.forked {
            r
        } else {
            r / self.samples
        }
    }

    /// Takes the slot at `p`: samples a token from `last` (the hidden state before it), computes
    /// an LWM state, or reads a fixed input, and records it in the rollouts. Returns the input and
    /// the next slot.
    fn take(&mut self, p: usize, last: Option<&Tensor>) -> Result<(Input, usize)> {
        let layout = self.x.layout;
        match layout.slots[p] {
            Slot::Image(_) | Slot::Ego(_) => {
                ensure!(p == 0 && !self.forked, "generate: the image/ego prefix must open the layout");
                Ok((Input::Prefix, layout.prefix_len))
            }
            Slot::Special(id) => Ok((Input::Ids(vec![id; self.rows()]), p + 1)),
            Slot::Lwm(state, _) => {
                let last = last.context("generate: an LWM state with no hidden state before it")?;
                let v = match (&self.forced, state) {
                    (Some(f), LwmRef::Branch { b, t }) => match &f.lwm {
                        ForcedLwm::Computed => self.lwm_state(state, last, None)?,
                        ForcedLwm::Fixed(v) => {
                            let rows: Vec<f32> = v.iter().flat_map(|r| r[b][t].iter().copied()).collect();
                            let (m, n) = (layout.spec.m, self.out.len());
                            Tensor::from_vec(rows, (n, m, self.vla.spec.d_lwm), self.vla.device())?
                        }
                        ForcedLwm::Donors(d) => self.lwm_state(state, last, Some(d))?,
                    },
                    _ => self.lwm_state(state, last, None)?,
                };
                let rows = rows_of(&v)?;
                for r in 0..self.out.len() {
                    let row = rows[self.row_of(r)].clone();
                    match state {
                        LwmRef::Zero => self.out[r].lwm0 = row,
                        LwmRef::Branch { b, t } => *at(&mut self.out[r].lwm, b, t) = row,
                    }
                }
                Ok((Input::Lwm(v), p + layout.spec.m))
            }
            Slot::Token(token) => {
                ensure!(self.forked, "generate: a sampled token inside the shared prefix");
                let last = last.context("generate: a token with no hidden state before it")?;
                let (ids, lps) = match (&self.forced, token) {
                    // A fed proposal token was not sampled: it has no log-prob.
                    (Some(f), TokenRef::Proposal { b, t, j }) => {
                        (f.proposals.iter().map(|r| r[b][t][j]).collect(), vec![f32::NAN; self.out.len()])
                    }
                    _ => self.sampler.sample(&self.vla.action_logits(last)?)?,
                };
                for (r, o) in self.out.iter_mut().enumerate() {
                    match token {
                        TokenRef::Proposal { b, t, j } => {
                            at(&mut o.proposals, b, t)[j] = ids[r];
                            at(&mut o.proposal_logp, b, t)[j] = lps[r];
                        }
                        TokenRef::Final { .. } => {
                            o.codes.push(ids[r]);
                            o.logp.push(lps[r]);
                        }
                        TokenRef::Text { .. } => {
                            bail!("generate: text tokens are generated by the text-CoT path")
                        }
                    }
                }
                Ok((Input::Ids(ids), p + 1))
            }
        }
    }

    /// The M vectors of `state`, `(rows, M, d_lwm)`: f_phi at `last` (the hidden state at the
    /// state's head position), or with `Gt` the encoder over GT boxes — the history window for
    /// LWM_0, and for LWM_{t+1} the window re-centred along the row's sampled block t — of
    /// clip `donors[c]` instead of clip c where given.
    fn lwm_state(&self, state: LwmRef, last: &Tensor, donors: Option<&[&Clip]>) -> Result<Tensor> {
        let x = self.x;
        if x.source == LwmSource::Pred && donors.is_none() {
            return Ok(self.vla.lwm_head(last)?);
        }
        let lwm = x.lwm.expect("checked by generate");
        let clips = donors.unwrap_or(x.clips);
        let clip = |row: usize| if self.forked { clips[row / self.samples] } else { clips[row] };
        let ws: Vec<Window> = match state {
            LwmRef::Zero => (0..self.rows()).map(|row| history_window(clip(row), lwm.cfg.agents)).collect(),
            LwmRef::Branch { b, t } => {
                ensure!(self.forked, "generate: LWM state of block {t} inside the shared prefix");
                // The row's proposal up to block t (earlier blocks anchor it for "proposal").
                let deltas: Vec<Vec<Pose2>> = self
                    .out
                    .iter()
                    .map(|o| {
                        o.proposals[b][..=t]
                            .iter()
                            .flatten()
                            .map(|&code| x.code_deltas[code as usize])
                            .collect()
                    })
                    .collect();
                let anchor = lwm.cfg.target_anchor;
                let reqs: Vec<BlockRequest> = (0..self.rows())
                    .map(|row| BlockRequest::of_proposal(clip(row), t, &deltas[row], anchor))
                    .collect();
                block_windows(&reqs, lwm.cfg.agents)?
            }
        };
        let refs: Vec<&Window> = ws.iter().collect();
        Ok(lwm.encode(&WindowBatch::new(&refs, self.vla.device())?)?)
    }

    /// What the rewritten pass feeds, from the generated reasoning in `self.out`.
    fn forced(&self, rw: Rewrite<'g>) -> Result<Forced<'g>> {
        let (b, k) = (self.x.layout.spec.b, self.x.layout.spec.k);
        let own = || self.out.iter().map(|o| o.proposals.clone()).collect::<Vec<_>>();
        Ok(match rw {
            Rewrite::Lwm0 => Forced {
                proposals: own(),
                lwm: ForcedLwm::Fixed(self.out.iter().map(|o| vec![vec![o.lwm0.clone(); k]; b]).collect()),
            },
            Rewrite::OtherClip(donors) => {
                ensure!(self.x.source == LwmSource::Gt, "generate: LWM tokens of another clip need --lwm gt");
                ensure!(
                    donors.len() == self.x.clips.len(),
                    "generate: {} donor clips for {} clips",
                    donors.len(),
                    self.x.clips.len()
                );
                Forced { proposals: own(), lwm: ForcedLwm::Donors(donors) }
            }
            Rewrite::RotateProposals => {
                ensure!(b >= 2, "generate: swapping proposals needs two branches or more (B = {b})");
                let rotated =
                    self.out.iter().map(|o| (0..b).map(|i| o.proposals[(i + 1) % b].clone()).collect());
                Forced {
                    proposals: rotated.collect(),
                    lwm: ForcedLwm::Fixed(self.out.iter().map(|o| o.lwm.clone()).collect()),
                }
            }
            Rewrite::Proposals(blocks) => {
                ensure!(
                    blocks.len() == self.out.len()
                        && blocks.iter().all(|r| r.len() == b && r.iter().all(|x| x.len() == k)),
                    "generate: replacement proposals must be [{}][{b}][{k}] blocks",
                    self.out.len()
                );
                Forced { proposals: blocks.to_vec(), lwm: ForcedLwm::Computed }
            }
        })
    }

    /// The decoder input embeddings `(rows, T, d)` of a taken input.
    fn embed(&self, input: Input) -> Result<Tensor> {
        Ok(match input {
            Input::Prefix => self.vla.embed_prefix(self.x.images, self.x.ego)?,
            Input::Ids(ids) => {
                let rows = ids.len();
                self.vla.decoder.embed(&Tensor::new(ids, self.vla.device())?.reshape((rows, 1))?)?
            }
            Input::Lwm(v) => self.vla.embed_lwm(&v.unsqueeze(1)?)?,
        })
    }
}

/// Sample `samples` completions per clip. Rows are clip-major: row `c · samples + s`.
///
/// Walks `x.layout` slot by slot in the calls of [`decoder_calls`]: fixed tokens are fed, LWM
/// states computed (f_phi, or the GT encoder) and fed, discrete tokens sampled from the hidden
/// state before them (one sampler draw per token, every row at once) and fed.
pub fn generate(vla: &Vla, x: &GenInputs, sampler: &mut Sampler) -> Result<Vec<Rollout>> {
    let layout = x.layout;
    if layout.spec.variant == Variant::Text {
        bail!("generate: the text layout is generated by the text-CoT path");
    }
    let dev = vla.device().clone();
    let c = x.clips.len();
    let s = x.samples.max(1);
    let n = c * s;
    if layout.spec.variant.uses_lwm() && x.source == LwmSource::Gt && x.lwm.is_none() {
        bail!("generate: --lwm gt needs the latent world model");
    }
    if x.rewrite.is_some() && (layout.spec.variant != Variant::Latent || x.lwm.is_none()) {
        bail!("generate: a reasoning rewrite needs the latent layout and the latent world model");
    }
    let calls = decoder_calls(layout);
    let shared = layout.shared_len();
    // The rewritten pass replays the calls from the fork up to [TRAJ].
    let replay = calls.iter().position(|c| c.start == shared).unwrap_or(calls.len());
    let traj = calls.iter().position(|c| c.start == layout.traj_pos);
    let out = (0..n)
        .map(|r| Rollout {
            clip: r / s,
            sample: r % s,
            proposals: Vec::new(),
            proposal_logp: Vec::new(),
            codes: Vec::with_capacity(TRAJ_LEN),
            logp: Vec::with_capacity(TRAJ_LEN),
            lwm0: Vec::new(),
            lwm: Vec::new(),
            decoder_calls: calls.len(),
        })
        .collect();
    let mut w = Walk { vla, x, sampler, samples: s, forked: false, out, forced: None };
    let mut cache = vla.decoder.new_cache(c, layout.len())?;
    // The hidden state at the last fed position, one row per batch row, and at the fork.
    let mut last: Option<Tensor> = None;
    let mut at_fork: Option<Tensor> = None;
    let mut i = 0;
    while i < calls.len() {
        let call = &calls[i];
        if let (Some(rw), None, Some(true)) = (x.rewrite, &w.forced, traj.map(|t| t == i)) {
            w.forced = Some(w.forced(rw)?);
            cache.truncate(shared)?;
            last = at_fork.clone();
            let extra = i - replay;
            for o in &mut w.out {
                o.decoder_calls += extra;
            }
            i = replay;
            continue;
        }
        let mut embs = Vec::new();
        let mut p = call.start;
        while p < call.end {
            let (input, next) = w.take(p, last.as_ref())?;
            embs.push(w.embed(input)?);
            p = next;
        }
        let emb = if embs.len() == 1 { embs.remove(0) } else { Tensor::cat(&embs, 1)? };
        let t = emb.dim(1)?;
        let h = vla.decoder.forward_embeds(&emb, cache.len(), Some(&mut cache))?;
        let mut h = h.narrow(1, t - 1, 1)?.squeeze(1)?;
        if call.end == shared {
            // Fork into the samples: row r → rows r·S … r·S + S − 1.
            cache = cache.fork(s)?;
            let rep: Vec<u32> = (0..n).map(|r| (r / s) as u32).collect();
            h = h.index_select(&Tensor::new(rep, &dev)?, 0)?;
            w.forked = true;
            at_fork = Some(h.clone());
        }
        last = Some(h);
        i += 1;
    }
    let mut p = calls.last().map_or(0, |c| c.end);
    while p < layout.len() {
        p = w.take(p, last.as_ref())?.1;
    }
    Ok(w.out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::LwmConfig;
    use crate::config::VlaConfig;
    use crate::data::fixtures::toy_clip;
    use crate::model::inputs::{ego_batch, image_batch};
    use crate::model::sequence::{LwmRef, TokenRef};
    use crate::model::vla::{TeacherInputs, VlaSpec};
    use candle_core::{DType, Device, D};
    use candle_nn::VarMap;

    pub(crate) struct Tiny {
        pub varmap: VarMap,
        pub vla: Vla,
        pub lwm: LatentWorldModel,
        pub deltas: Vec<Pose2>,
        pub clips: Vec<Clip>,
    }

    pub(crate) fn tiny() -> Tiny {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = crate::nn::params::seeded_varbuilder(&varmap, 3, &dev);
        let lcfg =
            LwmConfig { d_lwm: 16, agents: 4, queries: 2, mlp_blocks: 1, heads: 2, ..LwmConfig::default() };
        let mut decoder = crate::model::tests::tiny_decoder_cfg();
        decoder.max_position_embeddings = 256;
        let spec = VlaSpec {
            vla: VlaConfig {
                image_merge: 2,
                ego_tokens: 4,
                k: 2,
                b: 2,
                lwm_head_hidden: 24,
                max_branches: 3,
                route_command: false,
                cameras: true,
                regression_weight: 0.0,
                regression_only: false,
            },
            decoder,
            vit: crate::model::tests::tiny_vit_cfg(),
            codes: 16,
            d_lwm: lcfg.d_lwm,
            m: lcfg.queries,
            images_per_clip: 2,
            image_hw: (16, 16),
            text_vocab: 0,
            dtype: DType::F32,
        };
        let vla = Vla::new(&spec, vb.clone()).unwrap();
        let lwm = LatentWorldModel::new(&lcfg, vb.pp(crate::lwm::PREFIX)).unwrap();
        let deltas = (0..16)
            .map(|i| Pose2::new(0.1 * i as f64, 0.01 * (i as f64 - 8.0), 0.002 * (i as f64 - 8.0)))
            .collect();
        let clips =
            vec![toy_clip("a", 6.0, 0.0, Some((1, 16, 16))), toy_clip("b", 3.0, 0.1, Some((1, 16, 16)))];
        Tiny { varmap, vla, lwm, deltas, clips }
    }

    #[test]
    fn cached_vit_features_give_the_pixels_path_bit_for_bit() {
        use crate::model::vla::FeatureCache;
        let mut t = tiny();
        let dev = Device::Cpu;
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let ego = ego_batch(&clips, &t.vla.spec.vla, &dev).unwrap();
        let pixels = t.vla.vision_batch(&clips).unwrap();
        assert_eq!(pixels.rank(), 4, "no cache: pixels");
        let want: Vec<f32> =
            t.vla.embed_prefix(&pixels, &ego).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        // Built one clip at a time, looked up both at once (and in the other order).
        let cache = FeatureCache::build(&t.vla.vit, &clips, 2, 1, &dev).unwrap();
        assert_eq!(cache.len(), 2);
        t.vla.set_feature_cache(cache);
        let feats = t.vla.vision_batch(&clips).unwrap();
        assert_eq!(feats.rank(), 3, "cache hit: features");
        let got: Vec<f32> =
            t.vla.embed_prefix(&feats, &ego).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got, want);
        let rev = vec![clips[1], clips[0]];
        let a: Vec<f32> = t
            .vla
            .embed_images(&t.vla.vision_batch(&rev).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let b: Vec<f32> = t
            .vla
            .embed_images(&image_batch(&rev, &dev).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a, b);
        // A clip with the same id but frames rendered anew misses the cache: the ViT runs on them.
        let mut redrawn = t.clips[0].clone();
        redrawn.cameras.as_mut().unwrap().pixels[5] ^= 0x40;
        let x = t.vla.vision_batch(&[&redrawn, clips[1]]).unwrap();
        assert_eq!(x.rank(), 4, "a changed frame must not be served cached features");
    }

    #[test]
    fn cameras_off_leaves_the_image_tokens_out() {
        let mut t = tiny();
        let mut spec = t.vla.spec.clone();
        spec.vla.cameras = false;
        t.vla =
            Vla::new(&spec, crate::nn::params::seeded_varbuilder(&VarMap::new(), 3, &Device::Cpu)).unwrap();
        let layout = spec.layout_spec(Variant::None, 0).build(&spec.vocab());
        assert_eq!(layout.spec.image_tokens, 0);
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let ego = ego_batch(&clips, &spec.vla, &Device::Cpu).unwrap();
        let prefix = t.vla.embed_prefix(&t.vla.vision_batch(&clips).unwrap(), &ego).unwrap();
        assert_eq!(prefix.dims(), &[2, spec.vla.ego_tokens, t.vla.d_model()]);
    }

    fn rollouts(
        t: &Tiny,
        variant: Variant,
        source: LwmSource,
        samples: usize,
        sampler: &mut Sampler,
    ) -> (Layout, Vec<Rollout>) {
        rollouts_with(t, variant, source, samples, sampler, None)
    }

    fn rollouts_with(
        t: &Tiny,
        variant: Variant,
        source: LwmSource,
        samples: usize,
        sampler: &mut Sampler,
        rewrite: Option<Rewrite>,
    ) -> (Layout, Vec<Rollout>) {
        let dev = Device::Cpu;
        let layout = t.vla.spec.layout_spec(variant, 0).build(&t.vla.spec.vocab());
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let images = image_batch(&clips, &dev).unwrap();
        let ego = ego_batch(&clips, &crate::config::VlaConfig::default(), &dev).unwrap();
        let r = generate(
            &t.vla,
            &GenInputs {
                layout: &layout,
                clips: &clips,
                images: &images,
                ego: &ego,
                samples,
                source,
                lwm: Some(&t.lwm),
                code_deltas: &t.deltas,
                rewrite,
            },
            sampler,
        )
        .unwrap();
        (layout, r)
    }

    /// Each row's log-prob of its final codes in one teacher-forced pass over the sequence it
    /// fed (its proposals and LWM vectors as recorded).
    fn final_logp_teacher_forced(t: &Tiny, layout: &Layout, rs: &[Rollout]) -> Vec<Vec<f32>> {
        let dev = Device::Cpu;
        let clips: Vec<&Clip> = rs.iter().map(|r| &t.clips[r.clip]).collect();
        let images = image_batch(&clips, &dev).unwrap();
        let ego = ego_batch(&clips, &crate::config::VlaConfig::default(), &dev).unwrap();
        let mut ids = Vec::new();
        let mut v = Vec::new();
        for r in rs {
            ids.extend(t.vla.discrete_ids(layout, |k| match k {
                TokenRef::Final { i } => r.codes[*i],
                TokenRef::Proposal { b, t, j } => r.proposals[*b][*t][*j],
                TokenRef::Text { .. } => unreachable!(),
            }));
            for (_, st) in &layout.lwm_heads {
                v.extend(match st {
                    LwmRef::Zero => r.lwm0.clone(),
                    LwmRef::Branch { b, t } => r.lwm[*b][*t].clone(),
                });
            }
        }
        let n = rs.len();
        let nd = ids.len() / n;
        let discrete = Tensor::from_vec(ids, (n, nd), &dev).unwrap();
        let lwm = Tensor::from_vec(v, (n, layout.lwm_heads.len(), 2, 16), &dev).unwrap();
        let out = t
            .vla
            .teacher_forward(&TeacherInputs {
                layout,
                images: &images,
                ego: &ego,
                discrete: &discrete,
                lwm: Some(&lwm),
            })
            .unwrap();
        let lsm = candle_nn::ops::log_softmax(&t.vla.action_logits(&out.hidden).unwrap(), D::Minus1).unwrap();
        let lsm: Vec<Vec<Vec<f32>>> = lsm.to_vec3().unwrap();
        rs.iter()
            .enumerate()
            .map(|(ri, r)| {
                layout
                    .predictions
                    .iter()
                    .enumerate()
                    .filter_map(|(pi, (_, k))| match k {
                        TokenRef::Final { i } => Some(lsm[ri][pi][r.codes[*i] as usize]),
                        _ => None,
                    })
                    .collect()
            })
            .collect()
    }

    /// GT LWM_{t+1} of `clip` along `block` (what generation feeds after that block).
    fn gt_state(t: &Tiny, clip: &Clip, block: usize, codes: &[u32; BLOCK]) -> Vec<f32> {
        let deltas: Vec<Pose2> = codes.iter().map(|&c| t.deltas[c as usize]).collect();
        let ws = block_windows(&[BlockRequest { clip, block, deltas: &deltas, earlier: None }], 4).unwrap();
        let b = WindowBatch::new(&[&ws[0]], &Device::Cpu).unwrap();
        t.lwm.encode(&b).unwrap().flatten_all().unwrap().to_vec1().unwrap()
    }

    /// Each usage ablation feeds exactly what it says (and nothing else changes): the proposals
    /// are the sampled ones (rotated, or replaced), the LWM states LWM_0, another clip's, the
    /// sampled ones left in place, or the GT encoding along the replacement; the final codes
    /// are sampled after that reasoning (a teacher-forced pass over it gives their log-probs)
    /// with the unablated run's draws (replacing the proposals by the sampled ones changes
    /// nothing).
    #[test]
    fn rewrites_feed_what_they_say() {
        let t = tiny();
        let streams = || {
            let rngs = (0..4).map(|i| crate::rng::rng_for(7, "rewrite", i)).collect();
            Sampler::per_row(1.0, 1.0, rngs)
        };
        let run =
            |rw: Option<Rewrite>| rollouts_with(&t, Variant::Latent, LwmSource::Gt, 2, &mut streams(), rw);
        let (layout, base) = run(None);
        // The replay adds one call per fed reasoning slot after the fork: [BR2] and B·K·(10 + 1).
        let replayed = 1 + 2 * 2 * (BLOCK + 1);
        let check_final = |rs: &[Rollout], what: &str| {
            let tf = final_logp_teacher_forced(&t, &layout, rs);
            for (r, tf) in rs.iter().zip(&tf) {
                let err = r.logp.iter().zip(tf).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(
                    err < 1e-4,
                    "{what}: the final codes were not sampled after the fed reasoning ({err})"
                );
                assert_eq!(r.decoder_calls, base[0].decoder_calls + replayed, "{what}");
            }
        };
        let same = |a: &Rollout, b: &Rollout| a.proposals == b.proposals && a.lwm == b.lwm;

        let blocks: Vec<Vec<Vec<[u32; BLOCK]>>> = base.iter().map(|r| r.proposals.clone()).collect();
        let (_, again) = run(Some(Rewrite::Proposals(&blocks)));
        check_final(&again, "own proposals");
        for (a, b) in again.iter().zip(&base) {
            assert!(
                same(a, b) && a.codes == b.codes && a.logp == b.logp,
                "feeding the sampled reasoning again"
            );
            assert!(
                a.proposal_logp.iter().flatten().flatten().all(|x| x.is_nan()),
                "fed tokens have no log-prob"
            );
        }

        let (_, l0) = run(Some(Rewrite::Lwm0));
        check_final(&l0, "lwm0");
        for (a, b) in l0.iter().zip(&base) {
            assert_eq!((&a.proposals, &a.lwm0), (&b.proposals, &b.lwm0));
            assert!(a.lwm.iter().flatten().all(|v| *v == b.lwm0), "every LWM_t+1 is LWM_0");
            assert_ne!(a.lwm, b.lwm);
        }
        assert!(l0.iter().zip(&base).any(|(a, b)| a.codes != b.codes), "the action reads the LWM states");

        let donors: Vec<&Clip> = vec![&t.clips[1], &t.clips[0]];
        let (_, other) = run(Some(Rewrite::OtherClip(&donors)));
        check_final(&other, "other clip");
        for (a, b) in other.iter().zip(&base) {
            assert_eq!(a.proposals, b.proposals);
            for (bi, blocks) in a.proposals.iter().enumerate() {
                for (ti, codes) in blocks.iter().enumerate() {
                    assert_eq!(a.lwm[bi][ti], gt_state(&t, donors[a.clip], ti, codes), "donor's boxes");
                    assert_eq!(b.lwm[bi][ti], gt_state(&t, &t.clips[b.clip], ti, codes), "own boxes");
                }
            }
            assert_ne!(a.lwm, b.lwm);
        }

        let (_, swapped) = run(Some(Rewrite::RotateProposals));
        check_final(&swapped, "swap");
        for (a, b) in swapped.iter().zip(&base) {
            assert_eq!(
                (a.proposals[0].clone(), a.proposals[1].clone()),
                (b.proposals[1].clone(), b.proposals[0].clone())
            );
            assert_eq!(a.lwm, b.lwm, "the LWM states stay where they were");
        }

        // Another clip's proposals: the LWM states follow them.
        let foreign: Vec<Vec<Vec<[u32; BLOCK]>>> =
            (0..4).map(|r| base[(r + 2) % 4].proposals.clone()).collect();
        let (_, taught) = run(Some(Rewrite::Proposals(&foreign)));
        check_final(&taught, "replaced proposals");
        for (r, a) in taught.iter().enumerate() {
            assert_eq!(a.proposals, foreign[r]);
            assert_eq!(a.lwm[1][1], gt_state(&t, &t.clips[a.clip], 1, &foreign[r][1][1]));
        }
        let short = vec![foreign[0][..1].to_vec(); 4];
        let e = generate_err(&t, LwmSource::Gt, Rewrite::Proposals(&short));
        assert!(e.contains("[4][2][2]"), "{e}");
        let e = generate_err(&t, LwmSource::Pred, Rewrite::OtherClip(&donors));
        assert!(e.contains("--lwm gt"), "{e}");
    }

    fn generate_err(t: &Tiny, source: LwmSource, rw: Rewrite) -> String {
        let dev = Device::Cpu;
        let layout = t.vla.spec.layout_spec(Variant::Latent, 0).build(&t.vla.spec.vocab());
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let x = GenInputs {
            layout: &layout,
            clips: &clips,
            images: &image_batch(&clips, &dev).unwrap(),
            ego: &ego_batch(&clips, &crate::config::VlaConfig::default(), &dev).unwrap(),
            samples: 2,
            source,
            lwm: Some(&t.lwm),
            code_deltas: &t.deltas,
            rewrite: Some(rw),
        };
        format!("{:#}", generate(&t.vla, &x, &mut Sampler::greedy()).unwrap_err())
    }

    /// The cached step-by-step generation and one teacher-forced pass over the generated sequence
    /// must agree on every log-prob and every predicted LWM vector: the layout, the pooling and
    /// the KV cache all have to line up for that.
    #[test]
    fn generation_matches_teacher_forcing() {
        let t = tiny();
        let dev = Device::Cpu;
        for variant in [Variant::None, Variant::Lwm0, Variant::Latent] {
            let (layout, rs) = rollouts(
                &t,
                variant,
                LwmSource::Pred,
                3,
                &mut Sampler::new(1.0, 1.0, crate::rng::rng_for(1, "t", 0)),
            );
            assert_eq!(rs.len(), 6);
            // Rows of one clip share the prefix but sample differently.
            assert!(rs[0].codes != rs[1].codes || rs[1].codes != rs[2].codes);
            let rows: Vec<&Rollout> = rs.iter().collect();
            let clips: Vec<&Clip> = rows.iter().map(|r| &t.clips[r.clip]).collect();
            let images = image_batch(&clips, &dev).unwrap();
            let ego = ego_batch(&clips, &crate::config::VlaConfig::default(), &dev).unwrap();
            let mut ids = Vec::new();
            for r in &rows {
                ids.extend(t.vla.discrete_ids(&layout, |k| match k {
                    TokenRef::Final { i } => r.codes[*i],
                    TokenRef::Proposal { b, t, j } => r.proposals[*b][*t][*j],
                    TokenRef::Text { .. } => unreachable!(),
                }));
            }
            let nd = ids.len() / rows.len();
            let discrete = Tensor::from_vec(ids, (rows.len(), nd), &dev).unwrap();
            let lwm = if variant.uses_lwm() {
                let mut v = Vec::new();
                for r in &rows {
                    for (_, st) in &layout.lwm_heads {
                        v.extend(match st {
                            LwmRef::Zero => r.lwm0.clone(),
                            LwmRef::Branch { b, t } => r.lwm[*b][*t].clone(),
                        });
                    }
                }
                Some(Tensor::from_vec(v, (rows.len(), layout.lwm_heads.len(), 2, 16), &dev).unwrap())
            } else {
                None
            };
            let out = t
                .vla
                .teacher_forward(&TeacherInputs {
                    layout: &layout,
                    images: &images,
                    ego: &ego,
                    discrete: &discrete,
                    lwm: lwm.as_ref(),
                })
                .unwrap();
            let lsm =
                candle_nn::ops::log_softmax(&t.vla.action_logits(&out.hidden).unwrap(), D::Minus1).unwrap();
            let lsm: Vec<Vec<Vec<f32>>> = lsm.to_vec3().unwrap();
            for (ri, r) in rows.iter().enumerate() {
                for (pi, (_, k)) in layout.predictions.iter().enumerate() {
                    let (tok, lp) = match k {
                        TokenRef::Final { i } => (r.codes[*i], r.logp[*i]),
                        TokenRef::Proposal { b, t, j } => {
                            (r.proposals[*b][*t][*j], r.proposal_logp[*b][*t][*j])
                        }
                        TokenRef::Text { .. } => unreachable!(),
                    };
                    let tf = lsm[ri][pi][tok as usize];
                    assert!(
                        (tf - lp).abs() < 1e-4,
                        "{variant:?} row {ri} {k:?}: cached {lp} vs teacher {tf}"
                    );
                }
            }
            if let Some(pred) = out.lwm_pred {
                let pred: Vec<f32> = pred.flatten_all().unwrap().to_vec1().unwrap();
                let fed: Vec<f32> = lwm.unwrap().flatten_all().unwrap().to_vec1().unwrap();
                let err = pred.iter().zip(&fed).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(err < 1e-4, "{variant:?}: f_phi in teacher forcing vs generation differ by {err}");
            }
            let expect_calls = match variant {
                Variant::None => 2 + 63,
                Variant::Lwm0 => 3 + 63,
                _ => 3 + 2 * 2 * (10 + 1) + 1 + 1 + 63,
            };
            assert_eq!(rs[0].decoder_calls, expect_calls, "{variant:?}");
        }
    }

    #[test]
    fn decoder_calls_follow_the_layout() {
        use crate::model::sequence::{LayoutSpec, Vocab};
        let vocab = Vocab { codes: 16, max_branches: 4, text: 0 };
        let spec =
            |variant| LayoutSpec { variant, image_tokens: 3, ego_tokens: 2, k: 2, b: 2, m: 2, text_len: 0 };
        // [img ego] [TRAJ], then a_1 … a_63 (a_64 is sampled, not fed).
        let l = spec(Variant::None).build(&vocab);
        let calls = decoder_calls(&l);
        assert_eq!(calls[..2], [0..5, 5..6]);
        assert_eq!((calls.len(), calls.last().unwrap().end), (2 + 63, l.len() - 1));
        // [img ego LWM0] LWM_0 [BR1], then one call per token, per LWM state and per marker.
        let l = spec(Variant::Latent).build(&vocab);
        let calls = decoder_calls(&l);
        assert_eq!(calls[..3], [0..6, 6..8, 8..9]);
        for c in &calls[3..] {
            let lwm = matches!(l.slots[c.start], Slot::Lwm(..));
            assert_eq!(c.len(), if lwm { 2 } else { 1 }, "{c:?}");
        }
        assert_eq!(
            (calls.len(), calls.last().unwrap().end),
            (3 + 2 * 2 * (10 + 1) + 1 + 1 + 63, l.len() - 1)
        );
    }

    #[test]
    fn gt_lwm_follows_the_proposals() {
        let t = tiny();
        let (_, pred) = rollouts(&t, Variant::Latent, LwmSource::Pred, 2, &mut Sampler::greedy());
        let (_, gt) = rollouts(&t, Variant::Latent, LwmSource::Gt, 2, &mut Sampler::greedy());
        // GT LWM_0 is the encoder over the history window, not f_phi's guess.
        let w = history_window(&t.clips[0], 4);
        let enc: Vec<f32> = t
            .lwm
            .encode(&WindowBatch::new(&[&w], &Device::Cpu).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(gt[0].lwm0, enc);
        assert_ne!(pred[0].lwm0, gt[0].lwm0);
        assert_eq!(gt[0].proposals.len(), 2);
        assert_eq!(gt[0].proposals[0].len(), 2);
        assert_eq!(gt[0].lwm[1][1].len(), 2 * 16);
    }

    /// A Stage-1-style loss reaches every parameter of the VLA and of the LWM.
    #[test]
    fn every_parameter_gets_a_gradient() {
        let t = tiny();
        let dev = Device::Cpu;
        let layout = t.vla.spec.layout_spec(Variant::Latent, 0).build(&t.vla.spec.vocab());
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let images = image_batch(&clips, &dev).unwrap();
        let ego = ego_batch(&clips, &crate::config::VlaConfig::default(), &dev).unwrap();
        let ids: Vec<u32> = clips
            .iter()
            .enumerate()
            .flat_map(|(c, _)| {
                t.vla.discrete_ids(&layout, |k| match k {
                    TokenRef::Final { i } => ((i + c) % 16) as u32,
                    TokenRef::Proposal { j, .. } => (*j % 16) as u32,
                    TokenRef::Text { .. } => 0,
                })
            })
            .collect();
        let nd = ids.len() / 2;
        let discrete = Tensor::from_vec(ids, (2, nd), &dev).unwrap();
        let ws: Vec<Window> = t.clips.iter().map(|c| history_window(c, 4)).collect();
        let refs: Vec<&Window> = ws.iter().collect();
        let lwm0 = t.lwm.encode(&WindowBatch::new(&refs, &dev).unwrap()).unwrap(); // (2, M, d)
        let states = layout.lwm_heads.len();
        let lwm = lwm0.unsqueeze(1).unwrap().repeat((1, states, 1, 1)).unwrap();
        let out = t
            .vla
            .teacher_forward(&TeacherInputs {
                layout: &layout,
                images: &images,
                ego: &ego,
                discrete: &discrete,
                lwm: Some(&lwm),
            })
            .unwrap();
        let logits = t.vla.action_logits(&out.hidden).unwrap();
        let targets = Tensor::from_vec(
            (0..2 * layout.predictions.len()).map(|i| (i % 16) as u32).collect::<Vec<_>>(),
            2 * layout.predictions.len(),
            &dev,
        )
        .unwrap();
        let ce = crate::model::decoder::cross_entropy(
            &logits.reshape((2 * layout.predictions.len(), 16)).unwrap(),
            &targets,
        )
        .unwrap();
        let mse = (out.lwm_pred.unwrap() - &lwm).unwrap().sqr().unwrap().mean_all().unwrap();
        let loss = (ce + mse).unwrap();
        let grads = loss.backward().unwrap();
        let params = crate::nn::params::sorted_params(&t.varmap);
        assert!(params.len() > 40, "{} params", params.len());
        let mut missing = Vec::new();
        for (name, v) in &params {
            let ok = grads
                .get(v.as_tensor())
                .map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
                .unwrap_or(false);
            if !ok {
                missing.push(name.clone());
            }
        }
        assert!(missing.is_empty(), "no gradient reaches: {missing:?}");
    }

    #[test]
    fn regression_head_gets_a_gradient_through_the_decoder() {
        let t = tiny();
        let dev = Device::Cpu;
        let mut spec = t.vla.spec.clone();
        spec.vla.regression_weight = 1.0;
        let varmap = VarMap::new();
        let vla = Vla::new(&spec, crate::nn::params::seeded_varbuilder(&varmap, 3, &dev)).unwrap();
        let layout = spec.layout_spec(Variant::None, 0).build(&spec.vocab());
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let ids: Vec<u32> = (0..2).flat_map(|c| vla.discrete_ids(&layout, move |_| c as u32)).collect();
        let nd = ids.len() / 2;
        let out = vla
            .teacher_forward(&TeacherInputs {
                layout: &layout,
                images: &image_batch(&clips, &dev).unwrap(),
                ego: &ego_batch(&clips, &spec.vla, &dev).unwrap(),
                discrete: &Tensor::from_vec(ids, (2, nd), &dev).unwrap(),
                lwm: None,
            })
            .unwrap();
        let y = vla.regression(&out.hidden.narrow(1, 0, 1).unwrap().squeeze(1).unwrap()).unwrap().unwrap();
        assert_eq!(y.dims(), &[2, 64, 3]);
        let grads = y.sqr().unwrap().mean_all().unwrap().backward().unwrap();
        // The head, the decoder below [TRAJ] and the inputs' embeddings all learn from it.
        for (name, v) in crate::nn::params::sorted_params(&varmap) {
            let reached = grads
                .get(v.as_tensor())
                .map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
                .unwrap_or(false);
            let expected = name.starts_with("vla.reg_head")
                || name.starts_with("vla.ego_")
                || name.starts_with("vla.img_")
                || name.starts_with("vit.")
                || name.contains("layers.");
            if expected {
                assert!(reached, "no gradient reaches {name}");
            }
        }
    }
}
