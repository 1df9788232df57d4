//! Reading eval.json files and merging `--shard i/n` pieces back into one evaluation.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::config::LwmSource;
use crate::eval::evaluate::{ClipMetrics, Evaluation};
use crate::model::sequence::Variant;

/// The `model` block of a model planner's eval.json.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ModelInfo {
    pub run: PathBuf,
    #[serde(default)]
    pub step: u64,
    pub stage: String,
    pub variant: Variant,
    pub rl: bool,
    #[serde(default)]
    pub lwm: Option<LwmSource>,
    #[serde(default)]
    pub k: usize,
    #[serde(default)]
    pub b: usize,
    #[serde(default)]
    pub m: usize,
    #[serde(default)]
    pub run_seed: u64,
    #[serde(default)]
    pub temperature: Option<f64>,
    #[serde(default)]
    pub top_p: Option<f64>,
    /// Optimiser steps along the run's chain (Stage 0 + 1 + 2 as it applies).
    #[serde(default)]
    pub train_steps: Option<u64>,
    /// Text rows: the rationales the run was taught.
    #[serde(default)]
    pub rationale: Option<crate::config::RationaleSource>,
    /// A usage ablation (`eval --ablate`).
    #[serde(default)]
    pub ablation: Option<crate::eval::model::Ablation>,
}

/// The `privileged` block of a privileged reference planner's eval.json.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct PrivilegedInfo {
    pub run: PathBuf,
    /// The checkpoint evaluated: its training steps.
    #[serde(default)]
    pub step: u64,
    pub inputs: crate::model::privileged::PrivilegedInputs,
    #[serde(default)]
    pub run_seed: u64,
}

/// Batch-1 latency of a model row.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct LatencyInfo {
    pub clips: usize,
    pub median_s: f64,
    pub p90_s: f64,
}

/// The `cost` block (App. C): every field optional so older files still read.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
pub struct CostInfo {
    pub reasoning_tokens: Option<usize>,
    pub reasoning_formula: Option<String>,
    pub sampled_tokens: Option<usize>,
    pub decoder_calls: Option<usize>,
    pub eval_seconds: Option<f64>,
    pub threads: Option<usize>,
    pub latency: Option<LatencyInfo>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
struct ShardInfo {
    index: usize,
    count: usize,
}

/// One eval.json.
#[derive(Debug, Clone)]
pub struct EvalInput {
    pub path: PathBuf,
    pub data: PathBuf,
    pub split: String,
    pub planner: String,
    pub samples: usize,
    pub seed: u64,
    pub ego_box: crate::eval::EgoBoxUse,
    pub model: Option<ModelInfo>,
    pub privileged: Option<PrivilegedInfo>,
    shard: Option<ShardInfo>,
    pub cost: Option<CostInfo>,
    /// The evaluation's config as written (JSON of [`crate::config::Config`]).
    pub config: serde_json::Value,
    /// The interactive subset's threshold (m): the file's, else its config's, else the default.
    pub interactive_threshold_m: f64,
    pub clips: Vec<ClipMetrics>,
    /// Per clip: its index in the split (the merge order; files without it: the row order).
    pub index: Vec<usize>,
}

/// The per-clip extras [`crate::eval::text::TextEval::of`] reads.
const TEXT_EXTRAS: [&str; 5] =
    ["text_tokens", "text_ended", "consistency", "gt_text_tokens", "gt_consistency"];

fn field<T: serde::de::DeserializeOwned>(v: &serde_json::Value, key: &str, path: &Path) -> Result<Option<T>> {
    match v.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(x) => serde_json::from_value(x.clone())
            .map(Some)
            .with_context(|| format!("{}: field `{key}`", path.display())),
    }
}

fn required<T: serde::de::DeserializeOwned>(v: &serde_json::Value, key: &str, path: &Path) -> Result<T> {
    field(v, key, path)?.with_context(|| format!("{}: field `{key}`: missing", path.display()))
}

impl EvalInput {
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let raw_clips: Vec<serde_json::Value> = required(&v, "clips", path)?;
        let mut clips = Vec::with_capacity(raw_clips.len());
        let mut index = Vec::with_capacity(raw_clips.len());
        for (i, c) in raw_clips.into_iter().enumerate() {
            let at = |what: &str| format!("{}: clips[{i}]: {what}", path.display());
            index.push(field::<usize>(&c, "index", path).with_context(|| at("index"))?.unwrap_or(i));
            let mut c = c;
            // The report needs the metrics and the text rows' counts, not the trajectories (viz
            // reads those itself).
            if let Some(ex) = c.get_mut("extras").and_then(|e| e.as_object_mut()) {
                ex.retain(|k, _| TEXT_EXTRAS.contains(&k.as_str()));
            }
            clips.push(serde_json::from_value::<ClipMetrics>(c).with_context(|| at("metrics"))?);
        }
        Ok(EvalInput {
            path: path.to_path_buf(),
            data: field(&v, "data", path)?.unwrap_or_default(),
            split: field(&v, "split", path)?.unwrap_or_default(),
            planner: required(&v, "planner", path)?,
            samples: required(&v, "samples", path)?,
            seed: required(&v, "seed", path)?,
            ego_box: required(&v, "ego_box", path)?,
            model: field(&v, "model", path)?,
            privileged: field(&v, "privileged", path)?,
            shard: field(&v, "shard", path)?,
            cost: field(&v, "cost", path)?,
            config: v.get("config").cloned().unwrap_or(serde_json::Value::Null),
            interactive_threshold_m: v
                .pointer("/interactive/threshold_m")
                .or_else(|| v.pointer("/config/eval/interactive_threshold_m"))
                .and_then(serde_json::Value::as_f64)
                .unwrap_or(crate::config::EvalConfig::default().interactive_threshold_m),
            clips,
            index,
        })
    }
}

/// One evaluation of one model (or reference planner), shards merged.
#[derive(Debug, Clone)]
pub struct Member {
    /// The eval.json files it came from.
    pub files: Vec<PathBuf>,
    pub data: PathBuf,
    pub split: String,
    pub planner: String,
    pub model: Option<ModelInfo>,
    /// Privileged reference planners: which run and inputs.
    pub privileged: Option<PrivilegedInfo>,
    pub cost: Option<CostInfo>,
    pub config: serde_json::Value,
    /// Summaries recomputed from the per-clip rows (App.-B analysis included).
    pub eval: Evaluation,
    /// Text-CoT rows: token statistics and consistency, recomputed from the rows.
    pub text: Option<crate::eval::text::TextEval>,
}

impl Member {
    /// The training seed (model and privileged rows) or the evaluation seed (reference planners).
    pub fn run_seed(&self) -> u64 {
        match (&self.model, &self.privileged) {
            (Some(m), _) => m.run_seed,
            (None, Some(p)) => p.run_seed,
            (None, None) => self.eval.seed,
        }
    }
}

/// Group files that are pieces of one evaluation (same planner, model run, LWM source, split,
/// data, seed and samples) and merge each group. A group is one unsharded file or a complete
/// set of shards `0/n … n-1/n`; anything else is an error naming the files.
pub fn merge_shards(inputs: Vec<EvalInput>) -> Result<Vec<Member>> {
    type Key = (String, String, String, String, String, u64, usize);
    let mut groups: BTreeMap<Key, Vec<EvalInput>> = BTreeMap::new();
    for e in inputs {
        let (run, lwm) = match (&e.model, &e.privileged) {
            (Some(m), _) => (m.run.display().to_string(), format!("{:?} {:?}", m.lwm, m.ablation)),
            (None, Some(p)) => (p.run.display().to_string(), String::new()),
            (None, None) => (String::new(), String::new()),
        };
        let key =
            (e.planner.clone(), run, lwm, e.split.clone(), e.data.display().to_string(), e.seed, e.samples);
        groups.entry(key).or_default().push(e);
    }
    let mut out = Vec::new();
    for (_, mut g) in groups {
        let names =
            |g: &[EvalInput]| g.iter().map(|e| e.path.display().to_string()).collect::<Vec<_>>().join(", ");
        let counts: Vec<Option<usize>> = g.iter().map(|e| e.shard.map(|s| s.count)).collect();
        if g.len() > 1 || counts[0].is_some_and(|n| n > 1) {
            let n = counts[0].unwrap_or(0);
            if counts.iter().any(|c| *c != Some(n)) {
                bail!("evaluations of the same row mix shard counts or unsharded files: {}", names(&g));
            }
            g.sort_by_key(|e| e.shard.map(|s| s.index));
            let idx: Vec<usize> = g.iter().map(|e| e.shard.map(|s| s.index).unwrap_or(0)).collect();
            if idx != (0..n).collect::<Vec<_>>() {
                bail!(
                    "shards of one evaluation: have {idx:?} of 0..{n} (missing or duplicated): {}",
                    names(&g)
                );
            }
        }
        let first = &g[0];
        let mut rows: Vec<ClipMetrics> = Vec::new();
        for e in &g {
            for (c, i) in e.clips.iter().zip(&e.index) {
                rows.push(ClipMetrics { index: *i, ..c.clone() });
            }
        }
        rows.sort_by_key(|r| r.index);
        if rows.windows(2).any(|w| w[0].index == w[1].index) {
            bail!("evaluation pieces overlap (a clip index appears twice): {}", names(&g));
        }
        let cost = merge_costs(g.iter().filter_map(|e| e.cost.clone()).collect());
        out.push(Member {
            files: g.iter().map(|e| e.path.clone()).collect(),
            data: first.data.clone(),
            split: first.split.clone(),
            planner: first.planner.clone(),
            model: first.model.clone(),
            privileged: first.privileged.clone(),
            cost,
            config: first.config.clone(),
            text: crate::eval::text::TextEval::of(&rows).with_context(|| names(&g))?,
            eval: Evaluation::from_rows(
                first.planner.clone(),
                first.samples,
                first.seed,
                first.ego_box,
                first.interactive_threshold_m,
                rows,
            )
            .with_context(|| names(&g))?,
        });
    }
    Ok(out)
}

/// Shards share the per-completion counts; the latency comes from the shard that timed it and
/// evaluation seconds add up (CPU-process seconds, shards may have run side by side).
fn merge_costs(cs: Vec<CostInfo>) -> Option<CostInfo> {
    let mut it = cs.into_iter();
    let mut c = it.next()?;
    for o in it {
        c.eval_seconds = match (c.eval_seconds, o.eval_seconds) {
            (Some(a), Some(b)) => Some(a + b),
            (a, b) => a.or(b),
        };
        if c.latency.is_none() {
            c.latency = o.latency;
        }
    }
    Some(c)
}

/// What the job records per step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepTime {
    pub name: String,
    pub group: String,
    /// Wall seconds of the run that produced the artefact (kept across reruns that skip it).
    pub seconds: f64,
    /// `ran`, `done earlier`, `unavailable: …`, `skipped: needs …`.
    pub status: String,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    pub steps: Vec<StepTime>,
    /// Wall seconds of the invocations that did the work (the steps run side by side, so this is
    /// less than the sum of the steps' times). 0 in files written before it was recorded.
    #[serde(default)]
    pub wall_seconds: f64,
}

impl Timings {
    pub fn read(p: &Path) -> Result<Self> {
        let t = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        serde_json::from_str(&t).with_context(|| format!("parsing {}", p.display()))
    }
    pub fn write(&self, p: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        // Unchanged timings keep their mtime, so a rerun that skips everything also skips the report.
        if std::fs::read_to_string(p).ok().as_deref() == Some(text.as_str()) {
            return Ok(());
        }
        crate::fsutil::atomic_write(p, text.as_bytes())
    }
}
