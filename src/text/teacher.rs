//! Teacher forcing of text-CoT sequences whose texts differ in length. Each row gets its own
//! text layout (`LayoutSpec { variant: Text, text_len: n_r }`); the rows are right-padded to the
//! longest and run through the decoder in one pass. The decoder is causal, so a row's padding
//! (after its last action token) cannot change any of its predictions.

use anyhow::{ensure, Result};
use candle_core::{Tensor, D};

use crate::model::sequence::{Layout, TokenRef, Variant, TRAJ_LEN};
use crate::model::vla::Vla;

/// One row: the text (tokenizer ids), whether it ended with a real [/TXT] (otherwise the [/TXT]
/// was forced at the length limit and is not a target), and the 64 action codes.
#[derive(Debug, Clone, Copy)]
pub struct TextSeq<'a> {
    pub text: &'a [u32],
    pub ended: bool,
    pub codes: &'a [u32],
}

/// Hidden states at the prediction positions of a batch of rows.
pub struct TextForward {
    /// `(T, d)`: one row per text target, rows in order (each row's text tokens, then its
    /// [/TXT] when it ended).
    pub text_hidden: Tensor,
    /// The text class each of those rows predicts (`vocab.text` = [/TXT]), and its batch row.
    pub text_targets: Vec<u32>,
    pub text_row: Vec<usize>,
    /// `(N, 64, d)`: the positions predicting a_1 … a_64.
    pub final_hidden: Tensor,
    /// Positions per row (its layout length).
    pub lengths: Vec<usize>,
}

/// The text layout of a row with `n` text tokens.
pub fn layout(vla: &Vla, n: usize) -> Layout {
    vla.spec.layout_spec(Variant::Text, n).build(&vla.spec.vocab())
}

/// Teacher-forced pass from prefix embeddings `(N, prefix_len, d)` (images then ego; rows that
/// share a clip may share them by `index_select`).
pub fn teacher_forward(vla: &Vla, prefix: &Tensor, rows: &[TextSeq]) -> Result<TextForward> {
    let dev = vla.device();
    let (n, p, d) = prefix.dims3()?;
    ensure!(n == rows.len() && n > 0, "text teacher forcing: {n} prefixes for {} rows", rows.len());
    let vocab = vla.spec.vocab();
    ensure!(vocab.text > 0, "text teacher forcing: the model has no text vocabulary");
    let end = vocab.text as u32;
    let layouts: Vec<Layout> = rows.iter().map(|r| layout(vla, r.text.len())).collect();
    let lmax = layouts.iter().map(|l| l.len()).max().unwrap_or(0);
    let mut ids = Vec::with_capacity(n * (lmax - p));
    let (mut text_idx, mut text_targets, mut text_row, mut final_idx) = (vec![], vec![], vec![], vec![]);
    for (ri, (r, l)) in rows.iter().zip(&layouts).enumerate() {
        ensure!(l.prefix_len == p, "text teacher forcing: prefix of {p} tokens, layout {}", l.prefix_len);
        ensure!(r.codes.len() == TRAJ_LEN, "text teacher forcing: row {ri} has {} codes", r.codes.len());
        let class = |i: usize| if i < r.text.len() { r.text[i] } else { end };
        let row_ids = vla.discrete_ids(l, |k| match k {
            TokenRef::Text { i } => class(*i),
            TokenRef::Final { i } => r.codes[*i],
            TokenRef::Proposal { .. } => unreachable!("text layouts have no proposals"),
        });
        ids.extend(&row_ids);
        // Pad with [/TXT] ids: after the row's end, never attended to by its own positions.
        ids.extend(std::iter::repeat_n(vocab.txt_end(), lmax - l.len()));
        for (pos, k) in &l.predictions {
            let flat = (ri * lmax + pos) as u32;
            match k {
                TokenRef::Text { i } if *i < r.text.len() || r.ended => {
                    text_idx.push(flat);
                    text_targets.push(class(*i));
                    text_row.push(ri);
                }
                TokenRef::Final { .. } => final_idx.push(flat),
                _ => {}
            }
        }
    }
    let discrete = Tensor::from_vec(ids, (n, lmax - p), dev)?;
    let seq = Tensor::cat(&[prefix.clone(), vla.decoder.embed(&discrete)?], 1)?;
    let h = vla.decoder.forward_embeds(&seq, 0, None)?.reshape((n * lmax, d))?;
    let text_hidden = if text_idx.is_empty() {
        Tensor::zeros((0, d), h.dtype(), dev)?
    } else {
        h.index_select(&Tensor::new(text_idx, dev)?, 0)?
    };
    let final_hidden = h.index_select(&Tensor::new(final_idx, dev)?, 0)?.reshape((n, TRAJ_LEN, d))?;
    Ok(TextForward {
        text_hidden,
        text_targets,
        text_row,
        final_hidden,
        lengths: layouts.iter().map(|l| l.len()).collect(),
    })
}

/// Log-probabilities of the targets: `(T,)` for the text targets and `(N, 64)` for the codes,
/// under logits divided by `temperature` (1 for SFT; the sampling temperature for GRPO), with the
/// full log-softmax over the text classes and over the codes (for entropies and accuracy).
pub struct TargetLogp {
    pub text: Option<Tensor>,
    pub text_lsm: Option<Tensor>,
    pub codes: Tensor,
    pub codes_lsm: Tensor,
}

pub fn target_logp(vla: &Vla, f: &TextForward, codes: &[&[u32]], temperature: f64) -> Result<TargetLogp> {
    let dev = vla.device();
    let scale = |t: Tensor| -> Result<Tensor> {
        Ok(if temperature > 0.0 && temperature != 1.0 { (t / temperature)? } else { t })
    };
    let (text, text_lsm) = if f.text_targets.is_empty() {
        (None, None)
    } else {
        let lsm = candle_nn::ops::log_softmax(&scale(vla.text_logits(&f.text_hidden)?)?, D::Minus1)?;
        let tgt = Tensor::new(f.text_targets.clone(), dev)?.unsqueeze(1)?;
        (Some(lsm.gather(&tgt, 1)?.squeeze(1)?), Some(lsm))
    };
    let lsm = candle_nn::ops::log_softmax(&scale(vla.action_logits(&f.final_hidden)?)?, D::Minus1)?;
    let n = codes.len();
    let flat: Vec<u32> = codes.iter().flat_map(|c| c.iter().copied()).collect();
    let tgt = Tensor::from_vec(flat, (n, TRAJ_LEN, 1), dev)?;
    let c = lsm.gather(&tgt, D::Minus1)?.squeeze(D::Minus1)?;
    Ok(TargetLogp { text, text_lsm, codes: c, codes_lsm: lsm })
}
