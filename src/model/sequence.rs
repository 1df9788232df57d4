//! Token layouts (ARCHITECTURE.md "Token layout"), built in one place so training, generation,
//! GRPO and the cost accounting agree on where every token sits.
//!
//! ```text
//! [img …] [ego …] REASON [TRAJ] a_1 … a_64
//! none   : REASON = ∅
//! lwm0   : REASON = [LWM0] lwm0_1 … lwm0_M
//! latent : REASON = [LWM0] lwm0_1 … lwm0_M { [BR_i] A_0 (10) lwm_1 (M) … A_{K-1} lwm_K (M) } i = 1..B
//! text   : REASON = [TXT] w_1 … w_n [/TXT]
//! ```
//! The logits at position p predict the discrete token at p + 1; the LWM head f_phi reads the
//! hidden state at [LWM0] (→ LWM_0) and after the last token of each A_t (→ LWM_{t+1}). [TRAJ],
//! [BR_i], [LWM0] and [TXT] are fixed by the format and inserted, never sampled. [/TXT] is
//! predicted (it is where a generated text stops): it is the slot `Text { i: n }`, and text
//! tokens are numbered in "text classes" `0..=vocab.text` (class `vocab.text` is [/TXT]), the
//! columns of `Vla::text_logits`.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

/// Steps per action-proposal block (1.0 s at 10 Hz).
pub const BLOCK: usize = 10;
/// Final trajectory tokens (6.4 s at 10 Hz).
pub const TRAJ_LEN: usize = 64;

/// What the REASON part holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
#[value(rename_all = "lower")]
pub enum Variant {
    None,
    Lwm0,
    Latent,
    Text,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::None => "none",
            Variant::Lwm0 => "lwm0",
            Variant::Latent => "latent",
            Variant::Text => "text",
        }
    }

    pub fn uses_lwm(self) -> bool {
        matches!(self, Variant::Lwm0 | Variant::Latent)
    }
}

/// The discrete vocabulary: motion codes first, then the special tokens, then text tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Vocab {
    pub codes: usize,
    /// Branch markers [BR_1] … [BR_max_branches].
    pub max_branches: usize,
    /// Text vocabulary size (0 unless the text variant is used).
    pub text: usize,
}

impl Vocab {
    pub fn traj(&self) -> u32 {
        self.codes as u32
    }
    pub fn lwm0(&self) -> u32 {
        self.codes as u32 + 1
    }
    pub fn txt(&self) -> u32 {
        self.codes as u32 + 2
    }
    pub fn txt_end(&self) -> u32 {
        self.codes as u32 + 3
    }
    /// [BR_i] for branch `i` (0-based).
    pub fn branch(&self, i: usize) -> u32 {
        assert!(i < self.max_branches, "branch {i} ≥ max_branches {}", self.max_branches);
        (self.codes + 4 + i) as u32
    }
    pub fn text_offset(&self) -> usize {
        self.codes + 4 + self.max_branches
    }
    pub fn size(&self) -> usize {
        self.text_offset() + self.text
    }
    /// Decoder id of text class `c` (`0..text` a text token, `text` = [/TXT]).
    pub fn text_id(&self, c: u32) -> u32 {
        if c as usize >= self.text {
            self.txt_end()
        } else {
            self.text_offset() as u32 + c
        }
    }
}

/// Which LWM state a slot holds: LWM_0, or LWM^{(b)}_{t+1} after proposal block t of branch b.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LwmRef {
    Zero,
    Branch { b: usize, t: usize },
}

/// Which discrete token a prediction targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TokenRef {
    /// Step `j` (0..10) of proposal block `t` (0..K) of branch `b` (0..B).
    Proposal { b: usize, t: usize, j: usize },
    /// Final trajectory step `i` (0..64).
    Final { i: usize },
    /// Text token `i` (0..n), or [/TXT] when `i == n` (the layout's `text_len`).
    Text { i: usize },
}

/// One input position.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    Image(usize),
    Ego(usize),
    /// A fixed special token id.
    Special(u32),
    /// A sampled / teacher-forced discrete token.
    Token(TokenRef),
    /// LWM vector `m` (0..M) of a state.
    Lwm(LwmRef, usize),
}

/// The sizes a layout depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LayoutSpec {
    pub variant: Variant,
    pub image_tokens: usize,
    pub ego_tokens: usize,
    /// Reasoning depth K (proposal blocks per branch).
    pub k: usize,
    /// Branches B.
    pub b: usize,
    /// LWM tokens per state M.
    pub m: usize,
    /// Text tokens (text variant).
    pub text_len: usize,
}

/// A complete layout: the slots in order plus where predictions are read.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub spec: LayoutSpec,
    pub slots: Vec<Slot>,
    /// `(position, target)`: the logits at `position` predict `target` (at `position + 1`).
    pub predictions: Vec<(usize, TokenRef)>,
    /// `(position, state)`: f_phi at `position` predicts the M vectors of `state`, which fill the
    /// following M slots.
    pub lwm_heads: Vec<(usize, LwmRef)>,
    /// Index of the first slot after images and ego (the shared prefix ends here).
    pub prefix_len: usize,
    /// Index of [TRAJ].
    pub traj_pos: usize,
}

impl LayoutSpec {
    pub fn build(&self, vocab: &Vocab) -> Layout {
        let mut slots: Vec<Slot> = Vec::new();
        slots.extend((0..self.image_tokens).map(Slot::Image));
        slots.extend((0..self.ego_tokens).map(Slot::Ego));
        let prefix_len = slots.len();
        let mut lwm_heads = Vec::new();
        let push_lwm = |slots: &mut Vec<Slot>, heads: &mut Vec<(usize, LwmRef)>, r: LwmRef| {
            heads.push((slots.len() - 1, r));
            slots.extend((0..self.m).map(|i| Slot::Lwm(r, i)));
        };
        match self.variant {
            Variant::None => {}
            Variant::Lwm0 | Variant::Latent => {
                slots.push(Slot::Special(vocab.lwm0()));
                push_lwm(&mut slots, &mut lwm_heads, LwmRef::Zero);
                if self.variant == Variant::Latent {
                    for b in 0..self.b {
                        slots.push(Slot::Special(vocab.branch(b)));
                        for t in 0..self.k {
                            slots.extend((0..BLOCK).map(|j| Slot::Token(TokenRef::Proposal { b, t, j })));
                            push_lwm(&mut slots, &mut lwm_heads, LwmRef::Branch { b, t });
                        }
                    }
                }
            }
            Variant::Text => {
                slots.push(Slot::Special(vocab.txt()));
                slots.extend((0..=self.text_len).map(|i| Slot::Token(TokenRef::Text { i })));
            }
        }
        let traj_pos = slots.len();
        slots.push(Slot::Special(vocab.traj()));
        slots.extend((0..TRAJ_LEN).map(|i| Slot::Token(TokenRef::Final { i })));
        let predictions = slots
            .iter()
            .enumerate()
            .filter_map(|(p, s)| match s {
                Slot::Token(r) => Some((p - 1, *r)),
                _ => None,
            })
            .collect();
        Layout { spec: *self, slots, predictions, lwm_heads, prefix_len, traj_pos }
    }

    /// Reasoning positions per clip: everything between the prefix and [TRAJ].
    pub fn reasoning_tokens(&self) -> usize {
        reasoning_tokens(self.variant, self.k, self.b, self.m, self.text_len)
    }

    /// [`Self::reasoning_tokens`] as a formula with this spec's numbers, e.g.
    /// `(10 + 2)·5·2 + (1 + 2 + 2) = 125` for latent CoT.
    pub fn reasoning_formula(&self) -> String {
        let n = self.reasoning_tokens();
        match self.variant {
            Variant::Latent => {
                format!("({BLOCK} + {})·{}·{} + (1 + {} + {}) = {n}", self.m, self.k, self.b, self.m, self.b)
            }
            Variant::Lwm0 => format!("1 + {} = {n}", self.m),
            _ => format!("{n}"),
        }
    }
}

/// Reasoning positions per clip of a `variant` layout with depth `k`, `b` branches, `m` LWM
/// tokens per state and `text_len` text tokens: everything between the prefix and [TRAJ] that
/// [`LayoutSpec::build`] lays out. The sizes a variant does not use are ignored.
///
/// - `none`: 0;
/// - `lwm0`: [LWM0] and LWM_0, 1 + M;
/// - `latent`: that, then per branch [BR_i] and K blocks of 10 codes and M LWM tokens,
///   (10 + M)·K·B + 1 + M + B;
/// - `text`: [TXT], the text and [/TXT], n + 2.
pub fn reasoning_tokens(variant: Variant, k: usize, b: usize, m: usize, text_len: usize) -> usize {
    match variant {
        Variant::None => 0,
        Variant::Lwm0 => 1 + m,
        Variant::Latent => 1 + m + b * (1 + k * (BLOCK + m)),
        Variant::Text => 2 + text_len,
    }
}

impl Layout {
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Slots before the first discrete token: the prefix and the format tokens and LWM_0 after
    /// it, the same for every completion of a clip.
    pub fn shared_len(&self) -> usize {
        self.predictions.first().map_or(self.slots.len(), |(p, _)| p + 1)
    }

    /// A compact human-readable rendering, runs of images/ego collapsed.
    pub fn describe(&self, vocab: &Vocab) -> String {
        let mut out = String::new();
        let mut i = 0;
        while i < self.slots.len() {
            let s = self.slots[i];
            let run = self.slots[i..]
                .iter()
                .take_while(|x| std::mem::discriminant(*x) == std::mem::discriminant(&s))
                .count();
            match s {
                Slot::Image(_) => {
                    write!(out, "[img×{run}] ").unwrap();
                    i += run;
                    continue;
                }
                Slot::Ego(_) => {
                    write!(out, "[ego×{run}] ").unwrap();
                    i += run;
                    continue;
                }
                Slot::Special(t) => {
                    let name = if t == vocab.traj() {
                        "[TRAJ]".to_string()
                    } else if t == vocab.lwm0() {
                        "[LWM0]".to_string()
                    } else if t == vocab.txt() {
                        "[TXT]".to_string()
                    } else if t == vocab.txt_end() {
                        "[/TXT]".to_string()
                    } else {
                        format!("[BR{}]", t as usize - vocab.codes - 4 + 1)
                    };
                    write!(out, "{name} ").unwrap();
                }
                Slot::Token(TokenRef::Proposal { b, t, j }) => {
                    if j == 0 {
                        write!(out, "A{t}^{}(×{BLOCK}) ", b + 1).unwrap();
                    }
                }
                Slot::Token(TokenRef::Final { i: k }) => {
                    if k == 0 {
                        write!(out, "a1…a{TRAJ_LEN} ").unwrap();
                    }
                }
                Slot::Token(TokenRef::Text { i: k }) => {
                    if k == self.spec.text_len {
                        write!(out, "[/TXT] ").unwrap();
                    } else if k == 0 {
                        write!(out, "w1…w{} ", self.spec.text_len).unwrap();
                    }
                }
                Slot::Lwm(r, m) => {
                    if m == 0 {
                        match r {
                            LwmRef::Zero => write!(out, "LWM0(×{}) ", self.spec.m).unwrap(),
                            LwmRef::Branch { b, t } => {
                                write!(out, "LWM{}^{}(×{}) ", t + 1, b + 1, self.spec.m).unwrap()
                            }
                        }
                    }
                }
            }
            i += 1;
        }
        out.trim_end().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const V: Vocab = Vocab { codes: 16, max_branches: 4, text: 0 };

    fn spec(variant: Variant, k: usize, b: usize) -> LayoutSpec {
        LayoutSpec { variant, image_tokens: 3, ego_tokens: 2, k, b, m: 2, text_len: 4 }
    }

    #[test]
    fn latent_layout_small() {
        let s = spec(Variant::Latent, 2, 2);
        let l = s.build(&V);
        let d = l.describe(&V);
        println!("{d}");
        assert_eq!(
            d,
            "[img×3] [ego×2] [LWM0] LWM0(×2) [BR1] A0^1(×10) LWM1^1(×2) A1^1(×10) LWM2^1(×2) \
             [BR2] A0^2(×10) LWM1^2(×2) A1^2(×10) LWM2^2(×2) [TRAJ] a1…a64"
        );
        // 5 prefix + (1 + 2) + 2 × (1 + 2 × 12) + 1 + 64.
        assert_eq!(l.len(), 5 + 3 + 2 * 25 + 1 + 64);
        assert_eq!(s.reasoning_tokens(), l.traj_pos - l.prefix_len);
        // Shared by every completion: the prefix, [LWM0], LWM_0 and [BR1].
        assert_eq!(l.shared_len(), 5 + 3 + 1);
        // Every discrete token is predicted from the position before it.
        assert_eq!(l.predictions.len(), 2 * 2 * BLOCK + TRAJ_LEN);
        for (p, r) in &l.predictions {
            assert_eq!(l.slots[p + 1], Slot::Token(*r));
        }
        // f_phi reads [LWM0] and the last token of each block; the M slots after it hold its output.
        assert_eq!(l.lwm_heads.len(), 1 + 2 * 2);
        for (p, r) in &l.lwm_heads {
            assert_eq!(l.slots[p + 1], Slot::Lwm(*r, 0));
            assert_eq!(l.slots[p + 2], Slot::Lwm(*r, 1));
            match r {
                LwmRef::Zero => assert_eq!(l.slots[*p], Slot::Special(V.lwm0())),
                LwmRef::Branch { b, t } => {
                    assert_eq!(l.slots[*p], Slot::Token(TokenRef::Proposal { b: *b, t: *t, j: BLOCK - 1 }))
                }
            }
        }
        // The first proposal of branch 2 is predicted from [BR2].
        let p = l.predictions.iter().find(|(_, r)| *r == TokenRef::Proposal { b: 1, t: 0, j: 0 }).unwrap().0;
        assert_eq!(l.slots[p], Slot::Special(V.branch(1)));
    }

    #[test]
    fn paper_budget_matches_formula() {
        // K = 5, B = 2, M = 2: (10 + M)·K·B reasoning tokens plus [LWM0], LWM_0 and two [BR_i].
        let s = LayoutSpec {
            variant: Variant::Latent,
            image_tokens: 0,
            ego_tokens: 0,
            k: 5,
            b: 2,
            m: 2,
            text_len: 0,
        };
        assert_eq!(s.reasoning_tokens(), 12 * 5 * 2 + 1 + 2 + 2);
        assert_eq!(s.reasoning_formula(), "(10 + 2)·5·2 + (1 + 2 + 2) = 125");
        let lwm0 = LayoutSpec { variant: Variant::Lwm0, ..s };
        assert_eq!((lwm0.reasoning_tokens(), lwm0.reasoning_formula()), (3, "1 + 2 = 3".to_string()));
    }

    #[test]
    fn baselines() {
        let l = spec(Variant::None, 5, 2).build(&V);
        assert_eq!(l.describe(&V), "[img×3] [ego×2] [TRAJ] a1…a64");
        assert!(l.lwm_heads.is_empty());
        assert_eq!(l.predictions[0], (5, TokenRef::Final { i: 0 }));
        assert_eq!(l.shared_len(), 6);
        let l = spec(Variant::Lwm0, 5, 2).build(&V);
        assert_eq!(l.describe(&V), "[img×3] [ego×2] [LWM0] LWM0(×2) [TRAJ] a1…a64");
        let tv = Vocab { text: 10, ..V };
        let l = spec(Variant::Text, 5, 2).build(&tv);
        let d = l.describe(&tv);
        println!("{d}");
        assert_eq!(d, "[img×3] [ego×2] [TXT] w1…w4 [/TXT] [TRAJ] a1…a64");
        // The 4 words and [/TXT] are predicted (from [TXT], w1 … w4), then the 64 actions.
        assert_eq!(l.predictions.len(), 4 + 1 + TRAJ_LEN);
        assert_eq!(l.predictions[0], (5, TokenRef::Text { i: 0 }));
        assert_eq!(l.predictions[4], (9, TokenRef::Text { i: 4 }));
        assert_eq!(l.slots[5], Slot::Special(tv.txt()));
        assert_eq!(l.slots[11], Slot::Special(tv.traj()));
        assert_eq!(l.traj_pos - l.prefix_len, spec(Variant::Text, 5, 2).reasoning_tokens());
        assert_eq!(tv.size(), 16 + 4 + 4 + 10);
        assert_eq!((tv.text_id(0), tv.text_id(9), tv.text_id(10)), (24, 33, tv.txt_end()));
        // An empty text is [TXT] [/TXT].
        let l = LayoutSpec { text_len: 0, ..spec(Variant::Text, 5, 2) }.build(&tv);
        assert_eq!(l.describe(&tv), "[img×3] [ego×2] [TXT] [/TXT] [TRAJ] a1…a64");
    }
}
