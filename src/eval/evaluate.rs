//! The evaluator: sample a planner on every clip of a split, score each sample, average per clip
//! and per scenario, write `eval.json`.
//!
//! Aggregation (paper §4.1: "metrics are computed for each sample, and the average over all
//! samples is taken to be the overall score of the clip"): a clip's ADE/FDE/Corner are the mean
//! over its samples, minADE the minimum; a clip's OffRoad/Coll value is the *fraction* of its
//! samples that go off-road / collide (not "any sample", which would reward low-diversity
//! planners), and the reported rates are the mean of those fractions over clips, in %. With
//! deterministic planners (all samples equal) this is exactly the percentage of clips. OffRoad
//! averages only over clips with a map; the others are counted in `no_map_clips`.
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::export::Export;
use super::metrics::{ClipTruth, SampleMetrics, WINDOW_2_5, WINDOW_5_0};
use super::model::{Cost, ModelPlanner, ModelRow};
use super::planner::{Plan, Planner};
use super::predictions::{FilePlanner, PredictionsSource};
use super::reasoning::{self, Reasoning, ReasoningSummary};
use crate::config::LwmSource;
use crate::config::{Config, EgoBox, EgoBoxRule, EvalConfig};
use crate::data::clip::{Clip, Scenario, FUT};
use crate::data::Split;
use crate::eval::planner::PlannerKind;

/// One clip's row in eval.json. Rows are self-contained (a sharded evaluation's files merge by
/// concatenating rows, see [`merge`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ClipMetrics {
    /// Position of the clip in its split (after `--limit`): its RNG stream and its merge order.
    #[serde(default)]
    pub index: usize,
    pub id: String,
    pub scenario: String,
    pub samples: usize,
    pub ade: f64,
    pub min_ade: f64,
    /// ADE of the samples' pose-wise mean trajectory: what the policy's spread costs `ade` (the
    /// mean of the samples' ADEs, the paper's protocol) shows as their difference.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_plan_ade: Option<f64>,
    pub fde: f64,
    pub corner_dist: f64,
    /// Fractions of samples in [0, 1]; `null` without a map.
    pub offroad_2_5: Option<f64>,
    pub offroad_5_0: Option<f64>,
    pub coll_2_5: f64,
    pub coll_5_0: f64,
    pub sample_ade: Vec<f64>,
    /// The clip's agent dependence (m, see `Clip::agent_dependence`); `null` when unknown.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent_dependence: Option<f64>,
    /// App.-B reasoning analysis (latent-CoT planners), mean over the samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reasoning: Option<Reasoning>,
    #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub extras: serde_json::Map<String, serde_json::Value>,
    /// The clip's own ego box differs from `[ego]` (by more than 1 mm).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub ego_box_differs: bool,
}

/// Which ego box the metrics put on the poses, and how many clips' own boxes differ from `[ego]`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct EgoBoxUse {
    pub rule: EgoBoxRule,
    /// The `[ego]` box: the metrics' box for every clip when `rule` is `config`.
    pub config: EgoBox,
    /// Clips whose own `ego_dims` differ from `[ego]`.
    pub clips_differing: usize,
}

impl EgoBoxUse {
    /// One sentence for the tables' notes, over `clips` clips.
    pub fn describe(&self, clips: usize) -> String {
        let (k, c) = (self.clips_differing, self.config);
        match (self.rule, k) {
            (EgoBoxRule::Clip, 0) => format!("ego box: each clip's own, all equal to `[ego]` ({c})"),
            (EgoBoxRule::Clip, _) => {
                format!("ego box: each clip's own; {k} of {clips} clips differ from `[ego]` ({c})")
            }
            (EgoBoxRule::Config, _) => format!(
                "ego box: `[ego]` ({c}) for every clip (`eval.ego_box = \"config\"`); {k} of {clips} \
                 clips' own boxes differ from it"
            ),
        }
    }
}

impl ClipMetrics {
    pub fn from_samples(clip: &Clip, has_map: bool, s: &[SampleMetrics]) -> Self {
        let n = s.len() as f64;
        let mean = |f: &dyn Fn(&SampleMetrics) -> f64| s.iter().map(f).sum::<f64>() / n;
        let frac = |f: &dyn Fn(&SampleMetrics) -> bool| s.iter().filter(|m| f(m)).count() as f64 / n;
        ClipMetrics {
            index: 0,
            id: clip.id.clone(),
            scenario: clip.scenario.name().to_string(),
            samples: s.len(),
            ade: mean(&|m| m.ade),
            min_ade: s.iter().map(|m| m.ade).fold(f64::INFINITY, f64::min),
            mean_plan_ade: None,
            fde: mean(&|m| m.fde),
            corner_dist: mean(&|m| m.corner_dist),
            offroad_2_5: has_map.then(|| frac(&|m| m.offroad_within(WINDOW_2_5))),
            offroad_5_0: has_map.then(|| frac(&|m| m.offroad_within(WINDOW_5_0))),
            coll_2_5: frac(&|m| m.coll_within(WINDOW_2_5)),
            coll_5_0: frac(&|m| m.coll_within(WINDOW_5_0)),
            sample_ade: s.iter().map(|m| m.ade).collect(),
            agent_dependence: clip.agent_dependence.map(f64::from),
            reasoning: None,
            extras: Default::default(),
            ego_box_differs: false,
        }
    }
}

/// Metrics over a set of clips. Rates are in %.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct Summary {
    pub clips: usize,
    pub ade: f64,
    pub min_ade: f64,
    /// Mean of the clips' `mean_plan_ade`; `null` when a clip lacks it (older eval.json files).
    #[serde(default)]
    pub mean_plan_ade: Option<f64>,
    pub fde: f64,
    pub corner_dist: f64,
    /// `null` when no clip has a map.
    pub offroad_2_5: Option<f64>,
    pub offroad_5_0: Option<f64>,
    /// Clips OffRoad is averaged over (those with a map).
    pub offroad_clips: usize,
    /// Clips without a map, excluded from OffRoad.
    pub no_map_clips: usize,
    pub coll_2_5: f64,
    pub coll_5_0: f64,
}

impl Summary {
    pub fn of<'a>(rows: impl IntoIterator<Item = &'a ClipMetrics>) -> Summary {
        let rows: Vec<&ClipMetrics> = rows.into_iter().collect();
        let n = rows.len().max(1) as f64;
        let mean = |f: &dyn Fn(&ClipMetrics) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
        let mapped: Vec<&&ClipMetrics> = rows.iter().filter(|r| r.offroad_2_5.is_some()).collect();
        let off = |f: &dyn Fn(&ClipMetrics) -> Option<f64>| {
            (!mapped.is_empty())
                .then(|| 100.0 * mapped.iter().filter_map(|r| f(r)).sum::<f64>() / mapped.len() as f64)
        };
        Summary {
            clips: rows.len(),
            ade: mean(&|r| r.ade),
            min_ade: mean(&|r| r.min_ade),
            mean_plan_ade: rows
                .iter()
                .map(|r| r.mean_plan_ade)
                .sum::<Option<f64>>()
                .filter(|_| !rows.is_empty())
                .map(|t| t / n),
            fde: mean(&|r| r.fde),
            corner_dist: mean(&|r| r.corner_dist),
            offroad_2_5: off(&|r| r.offroad_2_5),
            offroad_5_0: off(&|r| r.offroad_5_0),
            offroad_clips: mapped.len(),
            no_map_clips: rows.len() - mapped.len(),
            coll_2_5: 100.0 * mean(&|r| r.coll_2_5),
            coll_5_0: 100.0 * mean(&|r| r.coll_5_0),
        }
    }
}

/// [`Summary`] over the interactive clips: those whose agent dependence exceeds the threshold.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct InteractiveSummary {
    /// `eval.interactive_threshold_m` (m).
    pub threshold_m: f64,
    /// Clips whose agent dependence is unknown: in neither subset, counted here.
    pub unknown_clips: usize,
    #[serde(flatten)]
    pub summary: Summary,
}

impl InteractiveSummary {
    pub fn of(rows: &[ClipMetrics], threshold_m: f64) -> Self {
        InteractiveSummary {
            threshold_m,
            unknown_clips: rows.iter().filter(|r| r.agent_dependence.is_none()).count(),
            summary: Summary::of(rows.iter().filter(|r| r.agent_dependence.is_some_and(|d| d > threshold_m))),
        }
    }

    /// The subset's summary when it has clips.
    pub fn nonempty(&self) -> Option<&Summary> {
        (self.summary.clips > 0).then_some(&self.summary)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ScenarioSummary {
    pub scenario: String,
    #[serde(flatten)]
    pub summary: Summary,
}

/// The result of evaluating one planner on a set of clips.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Evaluation {
    pub planner: String,
    pub samples: usize,
    pub seed: u64,
    pub ego_box: EgoBoxUse,
    pub overall: Summary,
    /// Over the interactive clips (absent in files written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interactive: Option<InteractiveSummary>,
    /// In the paper's Table 2 row order; scenarios without clips are left out.
    pub per_scenario: Vec<ScenarioSummary>,
    /// App.-B reasoning analysis over the clips that have it (latent-CoT planners).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reasoning: Option<ReasoningSummary>,
    pub clips: Vec<ClipMetrics>,
}

impl Evaluation {
    /// Summaries (overall, interactive above `threshold_m`, per scenario, reasoning, the ego-box
    /// count) recomputed from `rows`.
    pub fn from_rows(
        planner: String,
        samples: usize,
        seed: u64,
        ego_box: EgoBoxUse,
        threshold_m: f64,
        rows: Vec<ClipMetrics>,
    ) -> Result<Self> {
        let per_scenario = Scenario::ALL
            .iter()
            .filter_map(|sc| {
                let sel: Vec<&ClipMetrics> = rows.iter().filter(|r| r.scenario == sc.name()).collect();
                (!sel.is_empty())
                    .then(|| ScenarioSummary { scenario: sc.name().to_string(), summary: Summary::of(sel) })
            })
            .collect();
        let reasoning = reasoning::summarise(rows.iter().filter_map(|r| r.reasoning.as_ref()))?;
        Ok(Evaluation {
            planner,
            samples,
            seed,
            ego_box: EgoBoxUse {
                clips_differing: rows.iter().filter(|r| r.ego_box_differs).count(),
                ..ego_box
            },
            overall: Summary::of(&rows),
            interactive: Some(InteractiveSummary::of(&rows, threshold_m)),
            per_scenario,
            reasoning,
            clips: rows,
        })
    }
}

fn check_plan(plan: &Plan, samples: usize, planner: &str, clip: &Clip) -> Result<()> {
    if plan.trajectories.len() != samples {
        bail!(
            "planner {planner}, clip {}: {} trajectories, expected {samples}",
            clip.id,
            plan.trajectories.len()
        );
    }
    for (s, t) in plan.trajectories.iter().enumerate() {
        if t.len() != FUT {
            bail!("planner {planner}, clip {}, sample {s}: {} poses, expected {FUT}", clip.id, t.len());
        }
        if let Some(i) = t.iter().position(|p| !(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite())) {
            bail!("planner {planner}, clip {}, sample {s}: non-finite pose at step {}", clip.id, i + 1);
        }
    }
    Ok(())
}

/// Evaluate `planner` on `clips`. Clip i's RNG is `rng_for(seed, "eval", i)`. `ego` is the
/// `[ego]` box; `cfg.ego_box` says whether the metrics use it or each clip's own. When `export`
/// is given, every clip, its plan and its per-sample metrics are added to it (the cross-check
/// input).
pub fn evaluate(
    clips: &[Clip],
    planner: &dyn Planner,
    ego: &EgoBox,
    cfg: &EvalConfig,
    seed: u64,
    export: Option<&mut Export>,
) -> Result<Evaluation> {
    let index: Vec<usize> = (0..clips.len()).collect();
    evaluate_at(clips, &index, planner, ego, cfg, seed, export)
}

/// [`evaluate`] for clips that sit at positions `index` of their split (a shard): clip j's RNG
/// is `rng_for(seed, "eval", index[j])`, so a shard's rows equal the unsharded run's.
pub fn evaluate_at(
    clips: &[Clip],
    index: &[usize],
    planner: &dyn Planner,
    ego: &EgoBox,
    cfg: &EvalConfig,
    seed: u64,
    mut export: Option<&mut Export>,
) -> Result<Evaluation> {
    if index.len() != clips.len() {
        bail!("evaluate_at: {} indices for {} clips", index.len(), clips.len());
    }
    if cfg.batch_size == 0 || cfg.samples == 0 {
        bail!("eval.batch_size and eval.samples must be at least 1");
    }
    let name = planner.name();
    if let Some(e) = export.as_deref_mut() {
        e.set_planner(&name);
    }
    let pb = indicatif::ProgressBar::new(clips.len() as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} {bar:30} {pos}/{len} clips [{elapsed} < {eta}] {per_sec}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb.set_message(format!("eval {name}"));
    let metrics_box = |c: &Clip| match cfg.ego_box {
        EgoBoxRule::Clip => c.ego_dims,
        EgoBoxRule::Config => *ego,
    };
    let mut rows = Vec::with_capacity(clips.len());
    for (chunk, idx) in clips.chunks(cfg.batch_size).zip(index.chunks(cfg.batch_size)) {
        let mut rngs: Vec<_> = idx.iter().map(|&i| crate::rng::rng_for(seed, "eval", i as u64)).collect();
        let refs: Vec<&Clip> = chunk.iter().collect();
        let plans = planner.plan_batch(&refs, cfg.samples, &mut rngs)?;
        if plans.len() != chunk.len() {
            bail!("planner {name}: {} plans for {} clips", plans.len(), chunk.len());
        }
        for (p, c) in plans.iter().zip(chunk) {
            check_plan(p, cfg.samples, &name, c)?;
        }
        type Scored = (bool, Vec<SampleMetrics>, Option<Reasoning>, f64);
        let scored: Vec<Result<Scored>> = chunk
            .par_iter()
            .zip(plans.par_iter())
            .map(|(c, p)| {
                let t = ClipTruth::new(c, &metrics_box(c));
                let s = p.trajectories.iter().map(|tr| t.sample(tr)).collect();
                let r = clip_reasoning(p, &t.gt).with_context(|| format!("planner {name}, clip {}", c.id))?;
                Ok((t.has_map(), s, r, crate::geometry::ade(&mean_trajectory(&p.trajectories), &t.gt)))
            })
            .collect();
        for (((c, p), &i), sc) in chunk.iter().zip(plans).zip(idx).zip(scored) {
            let (has_map, s, r, mean_plan_ade) = sc?;
            let mut row = ClipMetrics::from_samples(c, has_map, &s);
            row.mean_plan_ade = Some(mean_plan_ade);
            row.ego_box_differs = !c.ego_dims.same_as(ego);
            if let Some(e) = export.as_deref_mut() {
                e.push(c, &p, &s, &metrics_box(c));
            }
            row.index = i;
            row.reasoning = r;
            row.extras = p.extras;
            rows.push(row);
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    let ego_box = EgoBoxUse { rule: cfg.ego_box, config: *ego, clips_differing: 0 };
    Evaluation::from_rows(name, cfg.samples, seed, ego_box, cfg.interactive_threshold_m, rows)
}

/// The pose-wise mean of trajectories of equal length (positions averaged; yaw from the mean
/// heading vector).
pub fn mean_trajectory(ts: &[Vec<crate::geometry::Pose2>]) -> Vec<crate::geometry::Pose2> {
    let n = ts.len().max(1) as f64;
    (0..ts.first().map_or(0, |t| t.len()))
        .map(|i| {
            let (mut x, mut y, mut c, mut s) = (0.0, 0.0, 0.0, 0.0);
            for t in ts {
                x += t[i].x;
                y += t[i].y;
                c += t[i].yaw.cos();
                s += t[i].yaw.sin();
            }
            crate::geometry::Pose2 { x: x / n, y: y / n, yaw: s.atan2(c) }
        })
        .collect()
}

/// The App.-B analysis of a plan with proposals (mean over its samples).
fn clip_reasoning(p: &Plan, gt: &[crate::geometry::Pose2]) -> Result<Option<Reasoning>> {
    if p.proposals.is_empty() {
        return Ok(None);
    }
    if p.proposals.len() != p.trajectories.len() {
        bail!("{} proposal sets for {} samples", p.proposals.len(), p.trajectories.len());
    }
    let per: Vec<Reasoning> = p
        .proposals
        .iter()
        .zip(&p.trajectories)
        .map(|(props, fin)| reasoning::of_sample(props, fin, gt))
        .collect::<Result<_>>()?;
    reasoning::mean(&per)
}

/// What `lcdrive eval` writes: the evaluation plus where it came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalFile {
    pub data: PathBuf,
    pub split: String,
    pub codebook: Option<PathBuf>,
    pub config: Config,
    /// Model planners: which run, stage, variant, LWM source.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelRow>,
    /// Set when this file holds one shard of the split (`--shard i/n`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardSpec>,
    /// Model planners: inference cost and throughput.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost: Option<Cost>,
    /// Text-CoT rows: text token statistics (App. C) and text–trajectory consistency.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<crate::eval::text::TextEval>,
    /// `--planner file` rows: the predictions file (path, sha256, planner name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predictions: Option<PredictionsSource>,
    /// Privileged reference planners: which run, inputs and training seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub privileged: Option<super::privileged::PrivilegedRow>,
    #[serde(flatten)]
    pub eval: Evaluation,
}

/// `--shard index/count`: this process evaluates the clips at positions `index`, `index +
/// count`, … of the split's `split_clips` (after `--limit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    pub index: usize,
    pub count: usize,
    #[serde(default)]
    pub split_clips: usize,
}

impl std::str::FromStr for ShardSpec {
    type Err = anyhow::Error;

    /// Parse `i/n` (0 ≤ i < n).
    fn from_str(s: &str) -> Result<Self> {
        let bad = || anyhow::anyhow!("`{s}`: expected INDEX/COUNT with 0 ≤ INDEX < COUNT, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) =
            (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(ShardSpec { index, count, split_clips: 0 })
    }
}

/// Merge the files of a sharded evaluation (any order) into one unsharded file: rows sorted by
/// split position, summaries recomputed. Every shard must come from the same planner, data,
/// split, seed and sample count, and together they must hold every clip exactly once. The
/// merged `cost` is the first shard's that measured latency (else the first shard's).
pub fn merge(mut files: Vec<EvalFile>) -> Result<EvalFile> {
    if files.is_empty() {
        bail!("merge: no eval files");
    }
    files.sort_by_key(|f| f.shard.map(|s| s.index));
    let key = |f: &EvalFile| {
        (
            f.eval.planner.clone(),
            f.data.clone(),
            f.split.clone(),
            f.eval.seed,
            f.eval.samples,
            f.shard.map(|s| (s.count, s.split_clips)),
        )
    };
    let k0 = key(&files[0]);
    for f in &files[1..] {
        if key(f) != k0 {
            bail!("merge: shard {:?} of `{}` does not match shard {:?} of `{}` (planner, data, split, seed, samples or shard count differ)", f.shard, f.eval.planner, files[0].shard, files[0].eval.planner);
        }
    }
    let total = files[0].shard.map(|s| s.split_clips);
    let cost = files
        .iter()
        .find(|f| f.cost.as_ref().is_some_and(|c| c.latency.is_some()))
        .or(files.first())
        .and_then(|f| f.cost.clone());
    let mut rows: Vec<ClipMetrics> =
        files.iter_mut().flat_map(|f| std::mem::take(&mut f.eval.clips)).collect();
    rows.sort_by_key(|r| r.index);
    if let Some(w) = rows.windows(2).find(|w| w[0].index == w[1].index) {
        bail!("merge: clip {} (index {}) appears in two shards", w[1].id, w[1].index);
    }
    if let Some(n) = total {
        if rows.len() != n {
            bail!("merge: the shards hold {} of the split's {n} clips (a shard is missing)", rows.len());
        }
    }
    let f0 = files.swap_remove(0);
    let text = crate::eval::text::TextEval::of(&rows)?;
    let threshold = f0.config.eval.interactive_threshold_m;
    let eval = Evaluation::from_rows(
        f0.eval.planner,
        f0.eval.samples,
        f0.eval.seed,
        f0.eval.ego_box,
        threshold,
        rows,
    )?;
    Ok(EvalFile { shard: None, cost, text, eval, ..f0 })
}

/// Options of `lcdrive eval`.
pub struct EvalArgs<'a> {
    pub data: &'a Path,
    pub split: Split,
    pub planner: EvalPlanner<'a>,
    /// The codebook of `codebook-gt` (recorded in eval.json for the other references too).
    pub codebook: Option<&'a Path>,
    pub shard: Option<ShardSpec>,
    /// Model planners: clips timed at batch 1 after the evaluation (0: none).
    pub latency: usize,
    pub out: &'a Path,
    pub export: Option<&'a Path>,
    pub limit: Option<usize>,
    /// A usage ablation of a latent model row (`--ablate`).
    pub ablate: Option<super::model::Ablation>,
}

impl<'a> EvalArgs<'a> {
    /// Evaluate `planner` on `split` of `data` into `out`: no codebook, shard, latency timing,
    /// export or limit (set those fields where they apply).
    pub fn new(data: &'a Path, split: Split, planner: EvalPlanner<'a>, out: &'a Path) -> Self {
        EvalArgs {
            data,
            split,
            planner,
            codebook: None,
            shard: None,
            latency: 0,
            out,
            export: None,
            limit: None,
            ablate: None,
        }
    }
}

/// What `lcdrive eval` evaluates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EvalPlanner<'a> {
    /// A planner that needs no model (`PlannerKind::Model` is refused).
    Reference(PlannerKind),
    /// A trained run, with LWM tokens from f_phi (`pred`) or the GT encoder (`gt`, oracle rows).
    Model { run: &'a Path, lwm: LwmSource },
    /// Trajectories from a predictions file ([`super::predictions`]); its sample count is used.
    File { predictions: &'a Path },
}

/// `lcdrive eval`: evaluate a planner, write OUT/eval.json, return the Markdown tables.
pub fn run(cfg: &Config, a: &EvalArgs) -> Result<String> {
    let (mut model, mut baseline, mut file, mut privileged) = (None, None, None, None);
    match a.planner {
        // A privileged run reads the ground truth itself: no LWM source applies.
        EvalPlanner::Model { run, lwm } if crate::run::privileged::is_privileged_run(run) => {
            if lwm != LwmSource::Pred || a.ablate.is_some() {
                bail!(
                    "{}: a privileged planner has no LWM tokens or reasoning (leave out --lwm and --ablate)",
                    run.display()
                );
            }
            privileged = Some(super::privileged::PrivilegedEval::load(run, &crate::run::device(cfg)?)?)
        }
        EvalPlanner::Model { run, lwm } => {
            let dev = crate::run::device(cfg)?;
            let m = ModelPlanner::load(run, lwm, &cfg.sampling, &dev)?;
            model = Some(match a.ablate {
                Some(ab) => m.with_ablation(ab, &dev)?,
                None => m,
            })
        }
        EvalPlanner::File { predictions } => file = Some(FilePlanner::load(predictions)?),
        EvalPlanner::Reference(kind) => {
            let codebook = a.codebook.map(crate::codebook::Codebook::load).transpose()?;
            baseline = Some(super::planner::reference(kind, codebook)?);
        }
    }
    // A predictions file sets the sample count (the written config says so too).
    let mut cfg = cfg.clone();
    let mut out = String::new();
    if let Some(f) = &file {
        if f.samples() != cfg.eval.samples {
            out.push_str(&format!(
                "{}: {} samples per clip (used instead of eval.samples = {})\n\n",
                f.source.file.display(),
                f.samples(),
                cfg.eval.samples
            ));
        }
        cfg.eval.samples = f.samples();
    }
    let cfg = &cfg;
    let ds = crate::data::Dataset::open_with(a.data, &cfg.data.limits)?;
    let mut clips = ds.load_split(a.split.name())?;
    let split_ids: Vec<String> = match &file {
        Some(_) => clips.iter().map(|c| c.id.clone()).collect(),
        None => Vec::new(),
    };
    if let Some(n) = a.limit {
        clips.truncate(n);
    }
    if clips.is_empty() {
        bail!("{}: split `{}` has no clips", a.data.display(), a.split);
    }
    if let Some(m) = model.as_mut().filter(|m| m.row.ablation == Some(super::model::Ablation::OtherClipLwm)) {
        // Donors come from the whole split, so a shard's rows equal the unsharded run's.
        m.set_donors(&clips)?;
    }
    let split_clips = clips.len();
    let (clips, index): (Vec<Clip>, Vec<usize>) = match a.shard {
        Some(s) => {
            clips.into_iter().enumerate().filter(|(i, _)| i % s.count == s.index).map(|(i, c)| (c, i)).unzip()
        }
        None => clips.into_iter().enumerate().map(|(i, c)| (c, i)).unzip(),
    };
    if clips.is_empty() {
        bail!(
            "--shard {}/{}: no clips (the split has {split_clips})",
            a.shard.unwrap().index,
            a.shard.unwrap().count
        );
    }
    if let Some(m) = &model {
        m.check_clips(&clips, &format!("{} split `{}`", a.data.display(), a.split))?;
    }
    if let Some(f) = &file {
        let ids: Vec<&str> = split_ids.iter().map(String::as_str).collect();
        f.check_clips(&ids, &clips, &format!("split `{}` of {}", a.split, a.data.display()))?;
    }
    let mut export = a.export.map(|_| Export::default());
    let t = std::time::Instant::now();
    let planner: &dyn Planner = match (&model, &baseline, &file, &privileged) {
        (Some(m), _, _, _) => m,
        (_, Some(b), _, _) => b.as_ref(),
        (_, _, Some(f), _) => f,
        (_, _, _, Some(p)) => p,
        _ => unreachable!("one planner is built"),
    };
    let ev = evaluate_at(&clips, &index, planner, &cfg.ego, &cfg.eval, cfg.seed, export.as_mut())?;
    let secs = t.elapsed().as_secs_f64();
    if ev.ego_box.clips_differing > 0 {
        eprintln!("warning: {}", ev.ego_box.describe(ev.overall.clips));
    }
    if let (Some(e), Some(p)) = (export, a.export) {
        e.write(p, Some(&ev.overall))?;
    }
    if let Some(s) = a.shard {
        out.push_str(&format!(
            "shard {}/{}: {} of the split's {split_clips} clips\n\n",
            s.index,
            s.count,
            clips.len()
        ));
    }
    out.push_str(&super::report::tables(&[&ev]));
    if let Some(r) = &ev.reasoning {
        out.push_str("
Reasoning–action analysis (App. B) — ADE (m) over the first H steps, mean over clips of the mean over samples.\n\n");
        out.push_str(&super::reasoning::table(&[(ev.planner.as_str(), r)]));
    }
    let cost = match &model {
        Some(m) => {
            let mut c = Cost::new(m, &ev.clips, secs, &cfg.eval)?;
            c.latency = super::model::measure_latency(m, &clips, a.latency, cfg.seed)?;
            out.push('\n');
            out.push_str(&c.describe());
            Some(c)
        }
        None => None,
    };
    let text = crate::eval::text::TextEval::of(&ev.clips)?;
    if let Some(t) = &text {
        out.push_str(&t.describe());
    }
    let file = EvalFile {
        data: a.data.to_path_buf(),
        split: a.split.name().to_string(),
        codebook: match &model {
            Some(m) => Some(m.info.codebook.clone()),
            None => a.codebook.map(Path::to_path_buf),
        },
        config: cfg.clone(),
        model: model.as_ref().map(|m| m.row.clone()),
        shard: a.shard.map(|s| ShardSpec { split_clips, ..s }),
        cost,
        text,
        predictions: file.as_ref().map(|f| f.source.clone()),
        privileged: privileged.as_ref().map(|p| p.row.clone()),
        eval: ev,
    };
    std::fs::create_dir_all(a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let p = a.out.join("eval.json");
    // Compact: model rows carry every sample's poses (pretty-printing made a 300-clip file 35 MB).
    crate::fsutil::atomic_write(&p, serde_json::to_string(&file)?.as_bytes())
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(format!("{out}\nwrote {}\n", p.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;
    use crate::eval::planner::{ConstantVelocity, GroundTruth};
    use crate::geometry::Pose2;
    use crate::rng::Rng;
    use rand::Rng as _;

    /// GT with one sample in three pushed 3 m left (off the 3-lane road's edge for part of it).
    struct Jitter;
    impl Planner for Jitter {
        fn name(&self) -> String {
            "jitter".into()
        }
        fn plan(&self, clip: &Clip, samples: usize, rng: &mut Rng) -> Result<Plan> {
            let gt = clip.future_poses();
            let trajectories = (0..samples)
                .map(|s| {
                    let dy = if s % 3 == 0 { 4.5 } else { 0.0 } + rng.random::<f64>() * 1e-3;
                    gt.iter().map(|p| Pose2::new(p.x, p.y + dy, p.yaw)).collect()
                })
                .collect();
            Ok(Plan { trajectories, ..Default::default() })
        }
    }

    /// Half the samples 2 m left of the expert, half 2 m right.
    struct Spread;
    impl Planner for Spread {
        fn name(&self) -> String {
            "spread".into()
        }
        fn plan(&self, clip: &Clip, samples: usize, _rng: &mut Rng) -> Result<Plan> {
            let gt = clip.future_poses();
            let side = |s: usize| if s % 2 == 0 { 2.0 } else { -2.0 };
            let trajectories = (0..samples)
                .map(|s| gt.iter().map(|p| Pose2::new(p.x, p.y + side(s), p.yaw)).collect())
                .collect();
            Ok(Plan { trajectories, ..Default::default() })
        }
    }

    #[test]
    fn the_samples_mean_plan_is_scored_beside_the_samples() {
        let cfg = EvalConfig { samples: 6, batch_size: 3, ..Default::default() };
        let e = evaluate(&clips(), &Spread, &EgoBox::default(), &cfg, 0, None).unwrap();
        // Every sample is 2 m off; their mean is the expert's trajectory.
        assert!((e.overall.ade - 2.0).abs() < 1e-9, "{:?}", e.overall);
        assert!(e.overall.mean_plan_ade.unwrap() < 1e-9, "{:?}", e.overall);
        assert!(e.clips.iter().all(|c| c.mean_plan_ade.unwrap() < 1e-9));
        // A row written before the field existed reads as unknown, not as 0.
        let mut j = serde_json::to_value(&e.clips[0]).unwrap();
        j.as_object_mut().unwrap().remove("mean_plan_ade");
        let old: ClipMetrics = serde_json::from_value(j).unwrap();
        assert_eq!(Summary::of([&old]).mean_plan_ade, None);
    }

    /// Foreign data recorded by a 5 × 2 m car passing a parked car 0.1 m away: scored with the
    /// clip's own box the logged drive is collision-free; with NAVSIM's 2.297 m wide `[ego]` box
    /// (`eval.ego_box = "config"`) the same drive "collides", and both say which box they used.
    #[test]
    fn metrics_use_the_clips_own_ego_box() {
        let mut c = toy_clip("small", 10.0, 0.0, None);
        c.ego_dims = EgoBox { length: 5.0, width: 2.0, rear_axle_to_center: 1.3 };
        let parked = [30.0, 1.0 + 0.95 + 0.1, 0.0, 4.5, 1.9, 0.0, 0.0];
        c.agents.push(crate::data::AgentTrack {
            class: crate::data::AgentClass::Vehicle,
            states: vec![parked; crate::data::clip::STEPS],
            valid: vec![true; crate::data::clip::STEPS],
        });
        let ego = EgoBox::default();
        let own_cfg =
            EvalConfig { samples: 1, batch_size: 1, ego_box: EgoBoxRule::Clip, ..Default::default() };
        let own = evaluate(std::slice::from_ref(&c), &GroundTruth, &ego, &own_cfg, 0, None).unwrap();
        assert_eq!((own.overall.coll_2_5, own.overall.coll_5_0), (0.0, 0.0));
        assert_eq!(own.ego_box.clips_differing, 1);
        assert!(own.clips[0].ego_box_differs);
        assert!(
            own.ego_box.describe(1).contains("each clip's own; 1 of 1 clips differ"),
            "{}",
            own.ego_box.describe(1)
        );
        let cfg = EvalConfig { ego_box: EgoBoxRule::Config, ..own_cfg };
        let forced = evaluate(std::slice::from_ref(&c), &GroundTruth, &ego, &cfg, 0, None).unwrap();
        assert_eq!(forced.overall.coll_5_0, 100.0);
        assert!(forced.ego_box.describe(1).contains("for every clip"));
        // A clip recorded with the `[ego]` box does not count as differing.
        let navsim =
            evaluate(&[toy_clip("n", 10.0, 0.0, None)], &GroundTruth, &ego, &own_cfg, 0, None).unwrap();
        assert_eq!(navsim.ego_box.clips_differing, 0);
        assert!(navsim.ego_box.describe(1).contains("all equal to `[ego]`"));
    }

    fn clips() -> Vec<Clip> {
        let mut v: Vec<Clip> =
            (0..7).map(|i| toy_clip(&format!("c{i}"), 4.0 + i as f32, 0.0, None)).collect();
        v[3].map = None;
        v[5].scenario = Scenario::CutIn;
        v
    }

    #[test]
    fn gt_and_sample_fractions() {
        let clips = clips();
        let cfg = EvalConfig { samples: 6, batch_size: 3, ..Default::default() };
        let ego = EgoBox::default();
        let gt = evaluate(&clips, &GroundTruth, &ego, &cfg, 0, None).unwrap();
        assert_eq!(gt.overall.ade, 0.0);
        assert_eq!(gt.overall.offroad_2_5, Some(0.0));
        assert_eq!((gt.overall.offroad_clips, gt.overall.no_map_clips), (6, 1));
        assert_eq!(gt.per_scenario.len(), 2);
        assert_eq!(gt.per_scenario[0].scenario, "Lead Vehicle Following");
        // Two of six samples leave the road (left corners at 4.5 + 1.15 > 5.25) from step 1.
        let j = evaluate(&clips, &Jitter, &ego, &cfg, 0, None).unwrap();
        assert!((j.overall.offroad_2_5.unwrap() - 100.0 / 3.0).abs() < 1e-9, "{:?}", j.overall);
        assert!(j.clips[3].offroad_2_5.is_none());
        assert!((j.overall.ade - 1.5).abs() < 1e-3 && j.overall.min_ade < 1e-3);
        // Same seed ⇒ same result regardless of batching; another seed differs.
        let j2 = evaluate(
            &clips,
            &Jitter,
            &ego,
            &EvalConfig { samples: 6, batch_size: 7, ..Default::default() },
            0,
            None,
        )
        .unwrap();
        assert_eq!(j, j2);
        let j3 = evaluate(&clips, &Jitter, &ego, &cfg, 1, None).unwrap();
        assert_ne!(j.overall.ade, j3.overall.ade);
        let cv = evaluate(&clips, &ConstantVelocity, &ego, &cfg, 0, None).unwrap();
        assert!(cv.overall.ade < 1e-5, "straight toy clips are constant velocity: {}", cv.overall.ade);
    }

    /// The Interactive summary is the Overall one over exactly the clips whose dependence
    /// exceeds the threshold; unknown clips are counted apart. It survives eval.json and the
    /// tables print it.
    #[test]
    fn interactive_subset_is_the_hand_filtered_clips() {
        let mut clips = clips();
        let dep = [None, Some(0.5), Some(1.0), Some(2.0), Some(3.0), Some(5.0), None];
        for (c, d) in clips.iter_mut().zip(dep) {
            c.agent_dependence = d;
        }
        let ego = EgoBox::default();
        for (threshold, ids) in [(1.0, &["c3", "c4", "c5"][..]), (0.4, &["c1", "c2", "c3", "c4", "c5"][..])] {
            let cfg = EvalConfig {
                samples: 6,
                batch_size: 3,
                interactive_threshold_m: threshold,
                ..Default::default()
            };
            let ev = evaluate(&clips, &Jitter, &ego, &cfg, 0, None).unwrap();
            let hand: Vec<&ClipMetrics> = ev.clips.iter().filter(|r| ids.contains(&r.id.as_str())).collect();
            let i = ev.interactive.clone().unwrap();
            assert_eq!(i.summary, Summary::of(hand), "threshold {threshold}");
            assert_eq!((i.summary.clips, i.unknown_clips, i.threshold_m), (ids.len(), 2, threshold));
            // The subset differs from Overall (c3 has no map; Jitter's ADE varies by clip).
            assert_eq!(i.summary.no_map_clips, 1);
            let v = serde_json::to_value(&ev).unwrap();
            assert_eq!(v["interactive"]["clips"], ids.len());
            assert_eq!(
                (v["interactive"]["unknown_clips"].as_u64(), v["interactive"]["threshold_m"].as_f64()),
                (Some(2), Some(threshold))
            );
            assert_eq!(v["clips"][3]["agent_dependence"], 2.0);
            assert!(v["clips"][0].get("agent_dependence").is_none());
            let t = crate::eval::report::tables(&[&ev]);
            let row = format!("| **Interactive** ({}) | {:.3} |", ids.len(), i.summary.ade);
            assert!(t.contains(&row), "{t}");
            assert!(
                t.contains(&format!("| {:.3} | {:.3} | {} |", i.summary.ade, i.summary.coll_5_0, ids.len())),
                "{t}"
            );
            assert!(t.contains("2 clips of unknown dependence are excluded"), "{t}");
        }
        // Older eval.json files (no per-clip dependence, no subset) still read.
        let cfg = EvalConfig { samples: 2, batch_size: 3, ..Default::default() };
        let ev = evaluate(&clips, &Jitter, &ego, &cfg, 0, None).unwrap();
        let mut v = serde_json::to_value(&ev).unwrap();
        v.as_object_mut().unwrap().remove("interactive");
        for c in v["clips"].as_array_mut().unwrap() {
            c.as_object_mut().unwrap().remove("agent_dependence");
        }
        let old: Evaluation = serde_json::from_value(v).unwrap();
        assert!(old.interactive.is_none() && old.clips.iter().all(|c| c.agent_dependence.is_none()));
        assert!(crate::eval::report::tables(&[&old]).contains("| **Interactive** (0) | – |"));
    }

    #[test]
    fn malformed_plans_are_errors_naming_the_clip() {
        struct Short;
        impl Planner for Short {
            fn name(&self) -> String {
                "short".into()
            }
            fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
                Ok(Plan {
                    trajectories: vec![clip.future_poses()[..10].to_vec(); samples],
                    ..Default::default()
                })
            }
        }
        let e = evaluate(&clips(), &Short, &EgoBox::default(), &EvalConfig::default(), 0, None).unwrap_err();
        assert!(e.to_string().contains("clip c0") && e.to_string().contains("10 poses"), "{e}");
    }
}
