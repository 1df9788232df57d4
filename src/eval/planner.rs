//! The planner interface the evaluator drives, and the reference baselines that need no model.
use anyhow::{bail, Result};

use crate::codebook::Codebook;
use crate::data::clip::{Clip, DT, FUT, T0};
use crate::geometry::Pose2;
use crate::rng::Rng;

/// What a planner returns for one clip.
#[derive(Debug, Clone, Default)]
pub struct Plan {
    /// `samples` trajectories of 64 poses (t0+0.1 … t0+6.4 s) in rig(t0).
    pub trajectories: Vec<Vec<Pose2>>,
    /// Latent-CoT planners: `[sample][branch]` proposal rollouts (the K blocks integrated from
    /// t0, 10·K poses); the evaluator runs the App.-B reasoning analysis on them. Empty otherwise.
    pub proposals: Vec<Vec<Vec<Pose2>>>,
    /// Anything else worth keeping in the per-clip rows of eval.json (codes, proposals, …).
    pub extras: serde_json::Map<String, serde_json::Value>,
}

/// A policy under evaluation. It gets each clip with its own seeded RNG (derived from the run
/// seed and the clip's index, so results do not depend on batching) and returns `samples`
/// trajectories. Model planners override `plan_batch` to run several clips at once.
pub trait Planner: Sync {
    /// The row label in the tables.
    fn name(&self) -> String;

    fn plan(&self, clip: &Clip, samples: usize, rng: &mut Rng) -> Result<Plan>;

    fn plan_batch(&self, clips: &[&Clip], samples: usize, rngs: &mut [Rng]) -> Result<Vec<Plan>> {
        clips.iter().zip(rngs.iter_mut()).map(|(c, r)| self.plan(c, samples, r)).collect()
    }
}

fn repeat(traj: Vec<Pose2>, samples: usize) -> Vec<Vec<Pose2>> {
    vec![traj; samples]
}

/// The planners `lcdrive eval --planner` names: three references that need no model, a
/// trained run, and predictions made elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlannerKind {
    /// The expert trajectory itself.
    Gt,
    /// The expert trajectory through the codebook (needs `--codebook`).
    CodebookGt,
    /// Straight ahead at the t0 speed.
    ConstantVelocity,
    /// A trained run (needs `--run`).
    Model,
    /// Trajectories another program wrote (needs `--predictions`, a safetensors file; docs/evaluation.md).
    File,
}

impl PlannerKind {
    /// The reference planners, in the order the main job evaluates them.
    pub const REFERENCES: [PlannerKind; 3] =
        [PlannerKind::Gt, PlannerKind::CodebookGt, PlannerKind::ConstantVelocity];

    /// The name on the command line (and in eval.json).
    pub fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self).expect("every planner has a name").get_name().to_string()
    }
}

/// The expert trajectory itself: ADE 0 and the dataset's own Coll/OffRoad rates.
pub struct GroundTruth;

impl Planner for GroundTruth {
    fn name(&self) -> String {
        PlannerKind::Gt.name()
    }
    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
        Ok(Plan { trajectories: repeat(clip.future_poses(), samples), ..Default::default() })
    }
}

/// GT through the codebook (closed-loop encode, decode): the tokenizer floor of every model.
pub struct CodebookGt(pub Codebook);

impl Planner for CodebookGt {
    fn name(&self) -> String {
        format!("{} (k={})", PlannerKind::CodebookGt.name(), self.0.k())
    }
    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
        let codes = self.0.encode(&Pose2::IDENTITY, &clip.future_poses());
        let traj = self.0.decode(&Pose2::IDENTITY, &codes)?;
        let mut extras = serde_json::Map::new();
        extras.insert("codes".into(), serde_json::json!(codes));
        Ok(Plan { trajectories: repeat(traj, samples), extras, ..Default::default() })
    }
}

/// Straight ahead at the t0 speed (the ego-history speed feature).
pub struct ConstantVelocity;

impl Planner for ConstantVelocity {
    fn name(&self) -> String {
        PlannerKind::ConstantVelocity.name()
    }
    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
        let v = clip.ego_hist[T0][3] as f64;
        let traj = (1..=FUT).map(|i| Pose2::new(v * DT * i as f64, 0.0, 0.0)).collect();
        Ok(Plan { trajectories: repeat(traj, samples), ..Default::default() })
    }
}

/// A reference planner (every kind but `Model`, which [`super::model::ModelPlanner`] loads, and
/// `File`, which [`super::predictions::FilePlanner`] reads).
pub fn reference(kind: PlannerKind, codebook: Option<Codebook>) -> Result<Box<dyn Planner>> {
    Ok(match (kind, codebook) {
        (PlannerKind::Gt, _) => Box::new(GroundTruth),
        (PlannerKind::ConstantVelocity, _) => Box::new(ConstantVelocity),
        (PlannerKind::CodebookGt, Some(cb)) => Box::new(CodebookGt(cb)),
        (PlannerKind::CodebookGt, None) => bail!("planner `codebook-gt` needs a codebook"),
        (PlannerKind::Model, _) => bail!("planner `model` is a trained run, not a reference planner"),
        (PlannerKind::File, _) => bail!("planner `file` reads a predictions file, not a reference planner"),
    })
}
