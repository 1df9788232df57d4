//! Text-CoT generation with the KV cache: the prefix (images, ego, [TXT]) is computed once per
//! clip and forked into the samples; each row then samples text tokens until it samples [/TXT]
//! (or reaches `max_len`, where [/TXT] is forced), then [TRAJ] is fed and the 64 action tokens are
//! sampled — text and actions with the same sampler (temperature / top-p).
//!
//! Rows finish their text at different steps but all advance one token per decoder call, each
//! through its own sequence (position p of a row is its p-th token), so one call serves every
//! row whatever its phase; a row that is done feeds padding its outputs never see. Every step
//! draws one text and one action sample for every row and each row keeps the one its slot
//! needs: with `Sampler::per_row` a row's tokens then depend only on its own stream.

use anyhow::{bail, ensure, Result};
use candle_core::{Tensor, D};

use super::teacher::layout;
use super::tokenizer::TextTokenizer;
use crate::data::Clip;
use crate::model::sampling::Sampler;
use crate::model::sequence::{reasoning_tokens, Layout, Slot, TokenRef, Variant, TRAJ_LEN};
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

/// Sample `samples` completions per clip. Rows are clip-major: row `c · samples + s`.
///
/// Every row walks its own text layout ([`super::teacher::layout`]), one slot per decoder call.
/// A row's text length is known only once it samples [/TXT], so it starts on the layout of the
/// longest text (`max_len` tokens, then its [/TXT] slot, which is forced, not sampled) and
/// switches to the layout of its own length when it samples [/TXT] early; both agree on every
/// slot before that one, so the walk goes on at the same position.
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
    // Layouts by text length, built as rows reach them.
    let mut layouts: Vec<Option<Layout>> = vec![None; x.max_len + 1];
    layouts[x.max_len] = Some(layout(vla, x.max_len));
    let longest = layouts[x.max_len].as_ref().expect("just built");
    ensure!(longest.prefix_len == p, "generate_text: prefix of {p} tokens, layout {}", longest.prefix_len);
    // The shared part is the prefix and [TXT]. Every slot of the longest layout is fed but its
    // last code, which is only sampled.
    let shared = longest.shared_len();
    let capacity = longest.len() - 1;
    let max_pos = vla.decoder.config().max_position_embeddings;
    ensure!(
        capacity <= max_pos,
        "generate_text: {capacity} positions (prefix {p} + text.max_len {} + {}) exceed \
         model.decoder.max_position_embeddings = {max_pos}",
        x.max_len,
        capacity - p - x.max_len
    );
    let ids_emb = |ids: Vec<u32>| -> Result<Tensor> {
        let k = ids.len();
        Ok(vla.decoder.embed(&Tensor::from_vec(ids, (k, 1), &dev)?)?)
    };
    // The shared part in one call, then fork into the samples.
    let mut embs = vec![prefix];
    for slot in &longest.slots[p..shared] {
        match *slot {
            Slot::Special(id) => embs.push(ids_emb(vec![id; c])?),
            other => bail!("generate_text: {other:?} in the shared part of a text layout"),
        }
    }
    let mut cache = vla.decoder.new_cache(c, capacity)?;
    let first = if embs.len() == 1 { embs.remove(0) } else { Tensor::cat(&embs, 1)? };
    let h = vla.decoder.forward_embeds(&first, 0, Some(&mut cache))?;
    let mut calls = 1usize;
    let last = h.narrow(1, shared - 1, 1)?.squeeze(1)?.contiguous()?;
    let mut cache = cache.fork(s)?;
    let rep: Vec<u32> = (0..n).map(|r| (r / s) as u32).collect();
    let mut last = last.index_select(&Tensor::new(rep, &dev)?, 0)?;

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
    // The text length of each row's layout, and the position every row is at.
    let mut row_len = vec![x.max_len; n];
    let mut pos = shared;
    loop {
        let slots: Vec<Option<Slot>> =
            row_len.iter().map(|&l| layouts[l].as_ref().expect("built").slots.get(pos).copied()).collect();
        let (mut tc, mut tl, mut ac, mut al) = (vec![], vec![], vec![], vec![]);
        // Every row draws at every step, whether or not its slot samples: a row's draws then
        // follow its own position, never the phases of the rows batched with it.
        if !slots.is_empty() {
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
            let id = match slots[r] {
                Some(Slot::Token(TokenRef::Text { i })) if i < x.max_len => {
                    if tc[r] == end_class {
                        o.ended = true;
                        o.end_logp = Some(tl[r]);
                        row_len[r] = i;
                        layouts[i].get_or_insert_with(|| layout(vla, i));
                    } else {
                        o.text.push(tc[r]);
                        o.text_logp.push(tl[r]);
                    }
                    vocab.text_id(tc[r])
                }
                // [/TXT] at the length limit.
                Some(Slot::Token(TokenRef::Text { .. })) => vocab.text_id(end_class),
                Some(Slot::Special(id)) => id,
                Some(Slot::Token(TokenRef::Final { .. })) => {
                    o.codes.push(ac[r]);
                    o.logp.push(al[r]);
                    ac[r]
                }
                Some(other) => bail!("generate_text: {other:?} in a text layout"),
                // Past the row's last slot: padding its outputs never see.
                None => vocab.txt_end(),
            };
            feed.push(id);
        }
        // Done when every row has taken its last slot.
        if row_len.iter().all(|&l| pos + 1 >= layouts[l].as_ref().expect("built").len()) {
            break;
        }
        let h = vla.decoder.forward_embeds(&ids_emb(feed)?, cache.len(), Some(&mut cache))?;
        calls += 1;
        last = h.squeeze(1)?.contiguous()?;
        pos += 1;
    }
    for (o, &l) in out.iter_mut().zip(&row_len) {
        o.decoded = tok.decode(&o.text)?;
        // The shared part in one call, then one per slot up to the last code (not fed).
        o.decoder_calls = 1 + layouts[l].as_ref().expect("built").len() - 1 - shared;
        debug_assert!(o.decoder_calls <= calls);
    }
    Ok(out)
}
