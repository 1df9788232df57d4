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

/// The expert trajectory itself: ADE 0 and the dataset's own Coll/OffRoad rates.
pub struct GroundTruth;

impl Planner for GroundTruth {
    fn name(&self) -> String {
        "gt".into()
    }
    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
        Ok(Plan { trajectories: repeat(clip.future_poses(), samples), ..Default::default() })
    }
}

/// GT through the codebook (closed-loop encode, decode): the tokenizer floor of every model.
pub struct CodebookGt(pub Codebook);

impl Planner for CodebookGt {
    fn name(&self) -> String {
        format!("codebook-gt (k={})", self.0.k())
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
        "constant-velocity".into()
    }
    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
        let v = clip.ego_hist[T0][3] as f64;
        let traj = (1..=FUT).map(|i| Pose2::new(v * DT * i as f64, 0.0, 0.0)).collect();
        Ok(Plan { trajectories: repeat(traj, samples), ..Default::default() })
    }
}

/// The planner named on the command line.
pub fn baseline(name: &str, codebook: Option<Codebook>) -> Result<Box<dyn Planner>> {
    Ok(match name {
        "gt" => Box::new(GroundTruth),
        "constant-velocity" => Box::new(ConstantVelocity),
        "codebook-gt" => match codebook {
            Some(cb) => Box::new(CodebookGt(cb)),
            None => bail!("planner `codebook-gt` needs --codebook FILE (from `lcdrive codebook fit`)"),
        },
        other => bail!("unknown planner `{other}` (choose gt, codebook-gt or constant-velocity)"),
    })
}
