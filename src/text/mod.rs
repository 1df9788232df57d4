//! The Text-CoT baseline (paper §4.1 "Baselines" 4, App. C): the same VLA reasoning in English
//! before the trajectory — `[img …] [ego …] [TXT] w_1 … w_n [/TXT] [TRAJ] a_1 … a_64`.
//!
//! - [`tokenizer`]: the text tokenizer (BPE fitted on the training rationales, or any local
//!   `tokenizer.json`), rationale → tokens, token statistics.
//! - [`teacher`]: teacher forcing over rows whose texts differ in length (right-padded: the
//!   decoder is causal, so padding after a row's end changes nothing before it).
pub mod teacher;
pub mod tokenizer;

pub use tokenizer::{TextRow, TextTokenizer, TokenStats};

#[cfg(test)]
pub(crate) mod tests;
