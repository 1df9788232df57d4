//! The Text-CoT baseline (paper §4.1 "Baselines" 4, App. C): the same VLA reasoning in English
//! before the trajectory — `[img …] [ego …] [TXT] w_1 … w_n [/TXT] [TRAJ] a_1 … a_64`.
//!
//! - [`tokenizer`]: the text tokenizer (BPE fitted on the training rationales, or any local
//!   `tokenizer.json`), rationale → tokens, token statistics.
//! - [`observable`]: rationales that hold only what a clip shows at t0 (the observable-only
//!   Text-CoT row), and the choice between those and the dataset's.
//! - [`consistency`]: rule-based agreement of a rationale's decision words with a trajectory.
//! - [`generate`]: `generate_text` — sampled text then trajectory, KV cache, per-row phases.
//! - [`teacher`]: teacher forcing over rows whose texts differ in length (right-padded: the
//!   decoder is causal, so padding after a row's end changes nothing before it).
pub mod consistency;
pub mod generate;
pub mod observable;
pub mod teacher;
pub mod tokenizer;

pub use generate::{generate_text, TextGenInputs, TextRollout};
pub use observable::rationale;
pub use tokenizer::{TextRow, TextTokenizer, TokenStats};

#[cfg(test)]
pub(crate) mod tests;
