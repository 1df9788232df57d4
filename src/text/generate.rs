//! Text-CoT generation with the KV cache: the prefix (images, ego, [TXT]) is computed once per
//! clip and forked into the samples; each row then samples text tokens until it samples [/TXT]
//! (or reaches `max_len`, where [/TXT] is forced), then [TRAJ] is fed and the 64 action tokens are
//! sampled — text and actions with the same sampler (temperature / top-p).
//!
//! Rows finish their text at different steps but all advance one token per decoder call, each
//! through its own sequence (position p of a row is its p-th token), so one call serves every
//! row whatever its phase; a row that is done feeds padding its outputs never see. Every step
//! draws one text and one action sample for every row and each row keeps the one its phase
//! needs: with `Sampler::per_row` a row's tokens then depend only on its own stream.

use anyhow::{ensure, Result};
use candle_core::{Tensor, D};

use super::tokenizer::TextTokenizer;
use crate::data::Clip;
use crate::model::sampling::Sampler;
use crate::model::sequence::{reasoning_tokens, Variant, TRAJ_LEN};
use crate::model::vla::Vla;

/// What a text generation call needs besides the model.
pub struct TextGenInputs<'a> {
    pub clips: &'a [&'a Clip],
    /// `(C · images_per_clip, 3, H, W)` and `(C, ego_tokens, F)`.
    pub images: &'a Tensor,
    pub ego: &'a Tensor,
    pub samples: usize,
    /// [/TXT] is forced after this many text tokens (`text.max_len`).
    pub max_len: usize,
}

/// One sampled completion.
#[derive(Debug, Clone, PartialEq)]
pub struct TextRollout {
    /// Row of the clip in the call's `clips`, and the sample index.
    pub clip: usize,
    pub sample: usize,
    /// Sampled text (tokenizer ids) and their log-probs; `text` decoded.
    pub text: Vec<u32>,
    pub text_logp: Vec<f32>,
    pub decoded: String,
    /// The model sampled [/TXT] (with `end_logp`); false: it was forced at `max_len`.
    pub ended: bool,
    pub end_logp: Option<f32>,
    /// The 64 final codes and their log-probs.
    pub codes: Vec<u32>,
    pub logp: Vec<f32>,
    /// Decoder forward calls this completion needs on its own: the prefix, then one per fed
    /// token ([/TXT] and [TRAJ] included).
    pub decoder_calls: usize,
}

impl TextRollout {
    /// Reasoning positions between the prefix and [TRAJ]: [TXT], the text, [/TXT].
    pub fn reasoning_tokens(&self) -> usize {
        reasoning_tokens(Variant::Text, 0, 0, 0, self.text.len())
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Phase {
    Text,
    /// Feed [/TXT] without sampling (the length limit).
    ForceEnd,
    /// [/TXT] was fed: feed [TRAJ].
    AfterEnd,
    Traj,
    Done,
}

/// Sample `samples` completions per clip. Rows are clip-major: row `c · samples + s`.
pub fn generate_text(
    vla: &Vla,
    x: &TextGenInputs,
    tok: &TextTokenizer,
    sampler: &mut Sampler,
) -> Result<Vec<TextRollout>> {
    let dev = vla.device().clone();
    let vocab = vla.spec.vocab();
    ensure!(vocab.text > 0, "generate_text: the model has no text vocabulary (not a text run)");
    ensure!(
        tok.vocab_size() == vocab.text,
        "generate_text: tokenizer has {} ids, the model {}",
        tok.vocab_size(),
        vocab.text
    );
    let c = x.clips.len();
    let s = x.samples.max(1);
    let n = c * s;
    let prefix = vla.embed_prefix(x.images, x.ego)?;
    let p = prefix.dim(1)?;
    // prefix + [TXT], max_len text tokens, [/TXT], [TRAJ], 63 fed codes.
    let capacity = p + 1 + x.max_len + 2 + TRAJ_LEN - 1;
    let max_pos = vla.decoder.config().max_position_embeddings;
    ensure!(
        capacity <= max_pos,
        "generate_text: {capacity} positions (prefix {p} + text.max_len {} + 67) exceed \
         model.decoder.max_position_embeddings = {max_pos}",
        x.max_len
    );
    let ids_emb = |ids: Vec<u32>| -> Result<Tensor> {
        let k = ids.len();
        Ok(vla.decoder.embed(&Tensor::from_vec(ids, (k, 1), &dev)?)?)
    };
    let mut cache = vla.decoder.new_cache(c, capacity)?;
    let first = Tensor::cat(&[prefix, ids_emb(vec![vocab.txt(); c])?], 1)?;
    let h = vla.decoder.forward_embeds(&first, 0, Some(&mut cache))?;
    let mut calls = 1usize;
    let last = h.narrow(1, p, 1)?.squeeze(1)?.contiguous()?;
    let mut cache = cache.fork(s)?;
    let rep: Vec<u32> = (0..n).map(|r| (r / s) as u32).collect();
    let mut last = last.index_select(&Tensor::new(rep, &dev)?, 0)?;

    let start = if x.max_len == 0 { Phase::ForceEnd } else { Phase::Text };
    let mut phase = vec![start; n];
    let mut out: Vec<TextRollout> = (0..n)
        .map(|r| TextRollout {
            clip: r / s,
            sample: r % s,
            text: Vec::new(),
            text_logp: Vec::new(),
            decoded: String::new(),
            ended: false,
            end_logp: None,
            codes: Vec::with_capacity(TRAJ_LEN),
            logp: Vec::with_capacity(TRAJ_LEN),
            decoder_calls: 1,
        })
        .collect();
    let end_class = vocab.text as u32;
    loop {
        let sampling = phase.iter().any(|ph| matches!(ph, Phase::Text | Phase::Traj));
        let (mut tc, mut tl, mut ac, mut al) = (vec![], vec![], vec![], vec![]);
        if sampling {
            let logits = vla.decoder.logits(&last)?; // (n, V)
            let text = Tensor::cat(
                &[
                    logits.narrow(D::Minus1, vocab.text_offset(), vocab.text)?,
                    logits.narrow(D::Minus1, vocab.txt_end() as usize, 1)?,
                ],
                D::Minus1,
            )?;
            (tc, tl) = sampler.sample(&text)?;
            (ac, al) = sampler.sample(&logits.narrow(D::Minus1, 0, vla.spec.codes)?)?;
        }
        let mut feed = Vec::with_capacity(n);
        for (r, o) in out.iter_mut().enumerate() {
            let id = match phase[r] {
                Phase::Text => {
                    if tc[r] == end_class {
                        o.ended = true;
                        o.end_logp = Some(tl[r]);
                        phase[r] = Phase::AfterEnd;
                        vocab.txt_end()
                    } else {
                        o.text.push(tc[r]);
                        o.text_logp.push(tl[r]);
                        if o.text.len() == x.max_len {
                            phase[r] = Phase::ForceEnd;
                        }
                        vocab.text_id(tc[r])
                    }
                }
                Phase::ForceEnd => {
                    phase[r] = Phase::AfterEnd;
                    vocab.txt_end()
                }
                Phase::AfterEnd => {
                    phase[r] = Phase::Traj;
                    vocab.traj()
                }
                Phase::Traj => {
                    o.codes.push(ac[r]);
                    o.logp.push(al[r]);
                    if o.codes.len() == TRAJ_LEN {
                        phase[r] = Phase::Done;
                    }
                    ac[r]
                }
                Phase::Done => vocab.txt_end(),
            };
            feed.push(id);
        }
        if phase.iter().all(|ph| *ph == Phase::Done) {
            break;
        }
        let h = vla.decoder.forward_embeds(&ids_emb(feed)?, cache.len(), Some(&mut cache))?;
        calls += 1;
        last = h.squeeze(1)?.contiguous()?;
    }
    for o in out.iter_mut() {
        o.decoded = tok.decode(&o.text)?;
        // Prefix + [TXT] in one call, then the text, [/TXT], [TRAJ] and 63 codes (the 64th is
        // not fed).
        o.decoder_calls = 1 + o.text.len() + 2 + TRAJ_LEN - 1;
        debug_assert!(o.decoder_calls <= calls);
    }
    Ok(out)
}
