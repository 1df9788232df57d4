//! The text tokenizer of the Text-CoT baseline, through the HF `tokenizers` crate: a small
//! byte-level BPE fitted on the training rationales (`lcdrive text-tokenizer fit`), or any local
//! `tokenizer.json` (e.g. Qwen3's) named by `text.tokenizer`.
//!
//! Byte-level pre-tokenisation (GPT-2 / Qwen style, no prefix space) makes every string encodable
//! and `decode(encode(s)) == s` exact, whatever the training text held. Texts are encoded without
//! the tokenizer's own special tokens: the VLA brackets them with its [TXT] … [/TXT].

use std::path::Path;

use anyhow::{bail, Context, Result};
use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{DecoderWrapper, NormalizerWrapper, PostProcessorWrapper, PreTokenizerWrapper};
use tokenizers::{Tokenizer, TokenizerImpl};

use crate::config::RationaleSource;
use crate::data::Clip;

/// File name of the tokenizer inside a text run directory (runs are self-contained).
pub const RUN_TOKENIZER: &str = "tokenizer.json";

pub struct TextTokenizer {
    inner: Tokenizer,
    /// Ids are `0..size` (model vocabulary and added tokens).
    size: usize,
}

fn err(e: tokenizers::Error) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

impl TextTokenizer {
    fn wrap(inner: Tokenizer) -> Self {
        let size = inner.get_vocab(true).values().map(|&i| i as usize + 1).max().unwrap_or(0);
        Self { inner, size }
    }

    /// Fit a byte-level BPE of `vocab_size` tokens (the 256 byte symbols included) on `texts`,
    /// merging only pairs seen at least `min_frequency` times.
    pub fn fit<S: AsRef<str> + Sync>(texts: &[S], vocab_size: usize, min_frequency: u64) -> Result<Self> {
        if vocab_size < 256 {
            bail!("text tokenizer: vocab_size {vocab_size} < 256 (the byte alphabet alone has 256 symbols)");
        }
        let mut tk: TokenizerImpl<
            BPE,
            NormalizerWrapper,
            PreTokenizerWrapper,
            PostProcessorWrapper,
            DecoderWrapper,
        > = TokenizerImpl::new(BPE::default());
        // add_prefix_space = false keeps the round trip exact; use_regex splits words GPT-2 style.
        let bl = ByteLevel::new(false, true, true);
        tk.with_pre_tokenizer(Some(bl));
        tk.with_decoder(Some(bl));
        let mut trainer = BpeTrainerBuilder::new()
            .vocab_size(vocab_size)
            .min_frequency(min_frequency)
            .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
            .show_progress(false)
            .build();
        tk.train(&mut trainer, texts.iter().map(|s| s.as_ref())).map_err(err)?;
        Ok(Self::wrap(Tokenizer::from(tk)))
    }

    pub fn load(path: &Path) -> Result<Self> {
        if !path.is_file() {
            bail!(
                "text tokenizer {}: no such file (fit one with `lcdrive text-tokenizer fit`)",
                path.display()
            );
        }
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_json(&text)
            .with_context(|| format!("text tokenizer {}: not a usable tokenizer.json", path.display()))
    }

    /// From the text of a `tokenizer.json`.
    pub fn from_json(json: &str) -> Result<Self> {
        let t = Self::wrap(json.parse::<Tokenizer>().map_err(err)?);
        if t.size == 0 {
            bail!("empty vocabulary");
        }
        Ok(t)
    }

    pub fn to_json(&self) -> Result<String> {
        self.inner.to_string(false).map_err(err)
    }

    /// Write atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::fsutil::atomic_write(path, self.to_json()?.as_bytes())
    }

    /// Number of text ids (one past the largest id).
    pub fn vocab_size(&self) -> usize {
        self.size
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self.inner.encode(text, false).map_err(err)?.get_ids().to_vec())
    }

    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        if let Some(&bad) = ids.iter().find(|&&i| i as usize >= self.size) {
            bail!("text tokenizer: id {bad} outside the vocabulary of {}", self.size);
        }
        self.inner.decode(ids, false).map_err(err)
    }
}

/// The tokenizer a text run was trained with (its own copy, `RUN/tokenizer.json`).
pub fn load_run_tokenizer(run: &Path) -> Result<TextTokenizer> {
    TextTokenizer::load(&run.join(RUN_TOKENIZER)).with_context(|| format!("text run {}", run.display()))
}

/// One clip's rationale as model tokens: `ids` are tokenizer ids; `ended` is false when the
/// rationale was cut at `max_len` (the model is then not taught to stop there).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TextRow {
    pub ids: Vec<u32>,
    pub ended: bool,
}

/// Tokens per clip over a set of texts (paper App. C: mean, 75th percentile, max).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TokenStats {
    pub count: usize,
    pub mean: f64,
    /// Linear interpolation between order statistics (numpy's default).
    pub p75: f64,
    pub max: usize,
}

impl TokenStats {
    pub fn of(lengths: &[usize]) -> Self {
        let mut v: Vec<usize> = lengths.to_vec();
        v.sort_unstable();
        let n = v.len();
        let mean = v.iter().sum::<usize>() as f64 / n.max(1) as f64;
        let p75 = if n == 0 {
            0.0
        } else {
            let r = 0.75 * (n - 1) as f64;
            let (lo, hi) = (r.floor() as usize, r.ceil() as usize);
            v[lo] as f64 + (v[hi] as f64 - v[lo] as f64) * (r - lo as f64)
        };
        Self { count: n, mean, p75, max: v.last().copied().unwrap_or(0) }
    }

    pub fn line(&self) -> String {
        format!("mean {:.1} / p75 {:.1} / max {} tokens over {}", self.mean, self.p75, self.max, self.count)
    }
}

/// The clips' rationales as [`TextRow`]s. Clips without a rationale get an empty text (counted
/// in the second return value); rationales longer than `max_len` are cut (the third).
pub fn text_rows(
    tok: &TextTokenizer,
    clips: &[Clip],
    max_len: usize,
    src: RationaleSource,
) -> Result<(Vec<TextRow>, usize, usize)> {
    let (mut empty, mut cut) = (0, 0);
    let rows = clips
        .iter()
        .map(|c| {
            let text = super::rationale(c, src).unwrap_or_default();
            empty += text.trim().is_empty() as usize;
            let mut ids = tok.encode(&text).with_context(|| format!("clip {}: field rationale", c.id))?;
            let ended = ids.len() <= max_len;
            if !ended {
                ids.truncate(max_len);
                cut += 1;
            }
            Ok(TextRow { ids, ended })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((rows, empty, cut))
}

/// `lcdrive text-tokenizer fit`: fit on the train split's rationales, write `out`, report the
/// token statistics of both splits.
pub fn run_fit(cfg: &crate::config::Config, data: &Path, out: &Path) -> Result<String> {
    let ds = crate::data::Dataset::open_with(data, &cfg.data.limits)?;
    let train = ds.load_split("train")?;
    let src = cfg.text.rationale;
    let owned: Vec<_> = train.iter().filter_map(|c| super::rationale(c, src)).collect();
    let texts: Vec<&str> = owned.iter().map(|t| t.as_ref()).collect();
    if texts.is_empty() {
        bail!("{}: no clip of the train split has a rationale to fit a tokenizer on", data.display());
    }
    let t = &cfg.text;
    let tok = TextTokenizer::fit(&texts, t.vocab_size, t.min_frequency)?;
    tok.save(out)?;
    let mut s = format!(
        "fitted a byte-level BPE of {} tokens on {} rationales ({} train clips) → {}\n",
        tok.vocab_size(),
        texts.len(),
        train.len(),
        out.display()
    );
    for (split, clips) in [("train", Some(train)), ("val", ds.load_split("val").ok())] {
        let Some(clips) = clips else { continue };
        let (rows, empty, cut) = text_rows(&tok, &clips, usize::MAX, src)?;
        let lens: Vec<usize> = rows.iter().map(|r| r.ids.len()).collect();
        s.push_str(&format!(
            "  {split}: {}; {empty} clips without rationale; {} longer than text.max_len = {}\n",
            TokenStats::of(&lens).line(),
            lens.iter().filter(|&&l| l > t.max_len).count(),
            t.max_len
        ));
        debug_assert_eq!(cut, 0);
        // How far the consistency rules agree with the expert on this data (their own floor).
        let verdicts: Vec<super::consistency::Verdict> = clips
            .iter()
            .filter_map(|c| {
                let t = super::rationale(c, src)?;
                Some(super::consistency::check(&t, &c.future_poses(), super::consistency::t0_speed(c)))
            })
            .collect();
        s.push_str(&format!(
            "  {split}: rationale vs expert trajectory: {}\n",
            super::consistency::ConsistencySummary::of(&verdicts).line()
        ));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXTS: [&str; 6] = [
        "lead vehicle 20 m ahead brakes to a stop, slow down and stop behind it",
        "regular traffic, keep lane near 12 m/s",
        "slower vehicle 31 m ahead, change to the left lane to overtake",
        "green light, slow down and turn right at the intersection",
        "pedestrian crossing the road 14 m ahead, slow down and yield",
        "parked car 25 m ahead sticks 0.7 m into our lane, nudge left around it",
    ];

    #[test]
    fn fit_round_trips_and_compresses() {
        let many: Vec<&str> = TEXTS.iter().cycle().take(60).copied().collect();
        let tok = TextTokenizer::fit(&many, 400, 2).unwrap();
        assert!(tok.vocab_size() > 256 && tok.vocab_size() <= 400, "{}", tok.vocab_size());
        for t in TEXTS {
            let ids = tok.encode(t).unwrap();
            assert_eq!(tok.decode(&ids).unwrap(), t);
            // Merges learnt: far fewer tokens than bytes.
            assert!(ids.len() * 2 < t.len(), "{t}: {} tokens", ids.len());
        }
        // Unseen text, unicode and odd spacing still round-trip (byte-level fallback).
        for t in ["turn left at the café — ü 😀", "  two  spaces\tand a tab\n", ""] {
            assert_eq!(tok.decode(&tok.encode(t).unwrap()).unwrap(), t);
        }
        // Save → load gives the same tokenizer; fitting is deterministic.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("tok.json");
        tok.save(&p).unwrap();
        let back = TextTokenizer::load(&p).unwrap();
        assert_eq!(back.vocab_size(), tok.vocab_size());
        assert_eq!(back.encode(TEXTS[2]).unwrap(), tok.encode(TEXTS[2]).unwrap());
        assert_eq!(TextTokenizer::fit(&many, 400, 2).unwrap().to_json().unwrap(), tok.to_json().unwrap());
        assert!(tok.decode(&[tok.vocab_size() as u32]).is_err());
    }

    #[test]
    fn bad_files_name_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("nope.json");
        let msg = format!("{:#}", TextTokenizer::load(&p).err().unwrap());
        assert!(msg.contains("nope.json"), "{msg}");
        std::fs::write(&p, "{not json").unwrap();
        let msg = format!("{:#}", TextTokenizer::load(&p).err().unwrap());
        assert!(msg.contains("nope.json") && msg.contains("tokenizer.json"), "{msg}");
    }

    #[test]
    fn rows_cut_and_count() {
        let tok = TextTokenizer::fit(&TEXTS, 300, 1).unwrap();
        let mut a = crate::data::fixtures::toy_clip("a", 5.0, 0.0, None);
        a.rationale = Some(TEXTS[0].into());
        let mut b = a.clone();
        b.rationale = None;
        let n = tok.encode(TEXTS[0]).unwrap().len();
        let (rows, empty, cut) = text_rows(&tok, &[a.clone(), b], n, RationaleSource::Scripted).unwrap();
        assert_eq!((empty, cut), (1, 0));
        assert!(rows[0].ended && rows[0].ids.len() == n);
        assert!(rows[1].ended && rows[1].ids.is_empty());
        let (rows, _, cut) = text_rows(&tok, &[a], n - 1, RationaleSource::Scripted).unwrap();
        assert_eq!(cut, 1);
        assert!(!rows[0].ended && rows[0].ids.len() == n - 1);
    }

    #[test]
    fn stats_match_numpy() {
        // numpy: mean 4.2, percentile(75) = 5.0, max 9 for [1, 2, 4, 5, 9].
        let s = TokenStats::of(&[9, 1, 4, 2, 5]);
        assert_eq!((s.count, s.max), (5, 9));
        assert!((s.mean - 4.2).abs() < 1e-12 && (s.p75 - 5.0).abs() < 1e-12);
        // np.percentile([1, 2, 3, 10], 75) = 4.75
        assert!((TokenStats::of(&[1, 2, 3, 10]).p75 - 4.75).abs() < 1e-12);
    }
}
