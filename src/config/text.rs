//! `[text]`: the Text-CoT baseline.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// The Text-CoT baseline (`text` variant): its tokenizer, the rationale length, the loss weight.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TextConfig {
    /// The `tokenizer.json` the text variant speaks: `lcdrive text-tokenizer fit` output, or any
    /// HF tokenizer (e.g. Qwen3's). Needed to train a text run (which then keeps its own copy).
    pub tokenizer: Option<std::path::PathBuf>,
    /// `text-tokenizer fit`: BPE vocabulary, the 256 byte symbols included (tokens).
    pub vocab_size: usize,
    /// `text-tokenizer fit`: the minimum count of a pair to be merged.
    pub min_frequency: u64,
    /// Longest text in tokens: longer training rationales are cut (and not taught to stop);
    /// generation forces [/TXT] there.
    pub max_len: usize,
    /// w in the Stage-0 text loss CE(final) + w·CE(text).
    pub loss_weight: f64,
    /// What a text run is taught to write: the dataset's rationales, or a description of what
    /// each clip shows at t0 (`text::observable`).
    pub rationale: RationaleSource,
}

impl Default for TextConfig {
    fn default() -> Self {
        Self {
            tokenizer: None,
            vocab_size: 512,
            min_frequency: 2,
            max_len: 128,
            loss_weight: 1.0,
            rationale: RationaleSource::Scripted,
        }
    }
}

/// The rationales of the Text-CoT baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RationaleSource {
    /// The clip's own `rationale` (the synthesiser's scenario templates: they name the coming
    /// event, the expert's manoeuvre and the driver's desired speed).
    Scripted,
    /// Only what is observable at t0: the ego's motion, the road users seen at t0, and a
    /// decision derived from those by fixed rules.
    Observable,
}

impl TextConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let x = self;
        check(x.vocab_size >= 256, "text.vocab_size", "must be >= 256 (the byte alphabet)")?;
        check(x.max_len > 0, "text.max_len", "must be > 0")?;
        check(x.loss_weight >= 0.0 && x.loss_weight.is_finite(), "text.loss_weight", "must be >= 0")
    }
}
