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
use super::planner::{Plan, Planner};
use crate::config::{Config, EgoConfig, EvalConfig};
use crate::data::clip::{Clip, Scenario, FUT};

/// One clip's row in eval.json.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ClipMetrics {
    pub id: String,
    pub scenario: String,
    pub samples: usize,
    pub ade: f64,
    pub min_ade: f64,
    pub fde: f64,
    pub corner_dist: f64,
    /// Fractions of samples in [0, 1]; `null` without a map.
    pub offroad_2_5: Option<f64>,
    pub offroad_5_0: Option<f64>,
    pub coll_2_5: f64,
    pub coll_5_0: f64,
    pub sample_ade: Vec<f64>,
    #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub extras: serde_json::Map<String, serde_json::Value>,
}

impl ClipMetrics {
    pub fn from_samples(clip: &Clip, has_map: bool, s: &[SampleMetrics]) -> Self {
        let n = s.len() as f64;
        let mean = |f: &dyn Fn(&SampleMetrics) -> f64| s.iter().map(f).sum::<f64>() / n;
        let frac = |f: &dyn Fn(&SampleMetrics) -> bool| s.iter().filter(|m| f(m)).count() as f64 / n;
        ClipMetrics {
            id: clip.id.clone(),
            scenario: clip.scenario.name().to_string(),
            samples: s.len(),
            ade: mean(&|m| m.ade),
            min_ade: s.iter().map(|m| m.ade).fold(f64::INFINITY, f64::min),
            fde: mean(&|m| m.fde),
            corner_dist: mean(&|m| m.corner_dist),
            offroad_2_5: has_map.then(|| frac(&|m| m.offroad_within(WINDOW_2_5))),
            offroad_5_0: has_map.then(|| frac(&|m| m.offroad_within(WINDOW_5_0))),
            coll_2_5: frac(&|m| m.coll_within(WINDOW_2_5)),
            coll_5_0: frac(&|m| m.coll_within(WINDOW_5_0)),
            sample_ade: s.iter().map(|m| m.ade).collect(),
            extras: Default::default(),
        }
    }
}

/// Metrics over a set of clips. Rates are in %.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct Summary {
    pub clips: usize,
    pub ade: f64,
    pub min_ade: f64,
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
    pub ego: EgoConfig,
    pub overall: Summary,
    /// In the paper's Table 2 row order; scenarios without clips are left out.
    pub per_scenario: Vec<ScenarioSummary>,
    pub clips: Vec<ClipMetrics>,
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

/// Evaluate `planner` on `clips`. Clip i's RNG is `rng_for(seed, "eval", i)`. When `export` is
/// given, every clip, its plan and its per-sample metrics are added to it (the cross-check input).
pub fn evaluate(
    clips: &[Clip],
    planner: &dyn Planner,
    ego: &EgoConfig,
    cfg: &EvalConfig,
    seed: u64,
    mut export: Option<&mut Export>,
) -> Result<Evaluation> {
    let name = planner.name();
    let mut rows = Vec::with_capacity(clips.len());
    for (b, chunk) in clips.chunks(cfg.batch_size).enumerate() {
        let base = b * cfg.batch_size;
        let mut rngs: Vec<_> =
            (0..chunk.len()).map(|j| crate::rng::rng_for(seed, "eval", (base + j) as u64)).collect();
        let refs: Vec<&Clip> = chunk.iter().collect();
        let plans = planner.plan_batch(&refs, cfg.samples, &mut rngs)?;
        if plans.len() != chunk.len() {
            bail!("planner {name}: {} plans for {} clips", plans.len(), chunk.len());
        }
        for (p, c) in plans.iter().zip(chunk) {
            check_plan(p, cfg.samples, &name, c)?;
        }
        let scored: Vec<(bool, Vec<SampleMetrics>)> = chunk
            .par_iter()
            .zip(plans.par_iter())
            .map(|(c, p)| {
                let t = ClipTruth::new(c, ego);
                (t.has_map(), p.trajectories.iter().map(|tr| t.sample(tr)).collect())
            })
            .collect();
        for ((c, p), (has_map, s)) in chunk.iter().zip(plans).zip(scored) {
            let mut row = ClipMetrics::from_samples(c, has_map, &s);
            if let Some(e) = export.as_deref_mut() {
                e.push(c, &p, &s, ego);
            }
            row.extras = p.extras;
            rows.push(row);
        }
    }
    let per_scenario = Scenario::ALL
        .iter()
        .filter_map(|sc| {
            let sel: Vec<&ClipMetrics> = rows.iter().filter(|r| r.scenario == sc.name()).collect();
            (!sel.is_empty())
                .then(|| ScenarioSummary { scenario: sc.name().to_string(), summary: Summary::of(sel) })
        })
        .collect();
    Ok(Evaluation {
        planner: name,
        samples: cfg.samples,
        seed,
        ego: *ego,
        overall: Summary::of(&rows),
        per_scenario,
        clips: rows,
    })
}

/// What `lcdrive eval` writes: the evaluation plus where it came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalFile {
    pub data: PathBuf,
    pub split: String,
    pub codebook: Option<PathBuf>,
    pub config: Config,
    #[serde(flatten)]
    pub eval: Evaluation,
}

/// Options of `lcdrive eval`.
pub struct EvalArgs<'a> {
    pub data: &'a Path,
    pub split: &'a str,
    pub planner: &'a str,
    pub codebook: Option<&'a Path>,
    pub out: &'a Path,
    pub export: Option<&'a Path>,
    pub limit: Option<usize>,
}

/// `lcdrive eval`: evaluate a baseline planner, write OUT/eval.json, return the Markdown tables.
pub fn run(cfg: &Config, a: &EvalArgs) -> Result<String> {
    let codebook = a.codebook.map(crate::codebook::Codebook::load).transpose()?;
    let planner = super::planner::baseline(a.planner, codebook)?;
    let ds = crate::data::Dataset::open(a.data)?;
    let mut clips = ds.load_split(a.split)?;
    if let Some(n) = a.limit {
        clips.truncate(n);
    }
    if clips.is_empty() {
        bail!("{}: split `{}` has no clips", a.data.display(), a.split);
    }
    let mut export = a.export.map(|_| Export::default());
    let ev = evaluate(&clips, planner.as_ref(), &cfg.ego, &cfg.eval, cfg.seed, export.as_mut())?;
    if let (Some(e), Some(p)) = (export, a.export) {
        e.write(p, Some(&ev.overall))?;
    }
    let tables = super::report::tables(&[&ev]);
    let file = EvalFile {
        data: a.data.to_path_buf(),
        split: a.split.to_string(),
        codebook: a.codebook.map(Path::to_path_buf),
        config: cfg.clone(),
        eval: ev,
    };
    let p = a.out.join("eval.json");
    crate::fsutil::atomic_write(&p, serde_json::to_string_pretty(&file)?.as_bytes())
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(format!("{tables}\nwrote {}\n", p.display()))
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
        let cfg = EvalConfig { samples: 6, batch_size: 3 };
        let ego = EgoConfig::default();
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
        let j2 = evaluate(&clips, &Jitter, &ego, &EvalConfig { samples: 6, batch_size: 7 }, 0, None).unwrap();
        assert_eq!(j, j2);
        let j3 = evaluate(&clips, &Jitter, &ego, &cfg, 1, None).unwrap();
        assert_ne!(j.overall.ade, j3.overall.ade);
        let cv = evaluate(&clips, &ConstantVelocity, &ego, &cfg, 0, None).unwrap();
        assert!(cv.overall.ade < 1e-5, "straight toy clips are constant velocity: {}", cv.overall.ade);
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
        let e =
            evaluate(&clips(), &Short, &EgoConfig::default(), &EvalConfig::default(), 0, None).unwrap_err();
        assert!(e.to_string().contains("clip c0") && e.to_string().contains("10 poses"), "{e}");
    }
}
