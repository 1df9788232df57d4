//! The forecasting head that pretrains the agent encoder (App. A.1): from the agent tokens and
//! the LWM tokens it forecasts every encoded agent's (and the ego's) future positions, as a
//! correction to each agent's constant-velocity extrapolation. [`crate::train::lwm`] trains it.
//!
//! Samples are windows ending at t0 + 0, 1, 2, 3 s ([`ANCHORS`]): the first is exactly the LWM_0
//! window (rig(t0)); the others re-centre each frame into the GT ego pose of that frame, as
//! action-conditioned targets do with the GT actions, so the encoder sees both kinds of window.
use std::collections::BTreeMap;

use anyhow::Result;
use candle_core::{Device, Module, Tensor, D};
use candle_nn::VarBuilder;

use crate::nn::Linear;
use serde::{Deserialize, Serialize};

use super::features::{build_window, gt_ego_pose, recentre, Window, WindowBatch, WINDOW};
use super::{LatentWorldModel, PREFIX};
use crate::config::LwmConfig;
use crate::data::clip::{Clip, DT, T0};
use crate::geometry::Pose2;

/// Windows per clip: ending at t0, t0 + 1 s, t0 + 2 s, t0 + 3 s.
pub const ANCHORS: usize = 4;
/// Forecast displacements are predicted in units of this many metres.
pub const DISP_SCALE: f64 = 10.0;
/// Ego input: its pose at each window frame in the reference frame (x, y, sin, cos).
pub const EGO_IN: usize = 4 * WINDOW;

/// One pretraining sample: a window and the futures to forecast, in the window's reference
/// frame (the ego pose at its last frame). Agent targets are displacements from the agent's
/// last observed position in the window.
#[derive(Debug, Clone)]
pub struct ForecastSample {
    pub window: Window,
    pub ego_in: Vec<f32>,
    /// `[N, H, 2]` metres, and its mask `[N, H]`.
    pub target: Vec<f32>,
    pub target_valid: Vec<f32>,
    /// Constant-velocity prediction of the same displacements `[N, H, 2]`.
    pub cv: Vec<f32>,
    /// Ego future positions `[H, 2]` and their constant-velocity prediction.
    pub ego_target: Vec<f32>,
    pub ego_cv: Vec<f32>,
}

/// The sample of `clip` for window `anchor` (0 … ANCHORS−1), `n` agents, `h` future steps.
pub fn forecast_sample(clip: &Clip, anchor: usize, n: usize, h: usize) -> ForecastSample {
    let e = T0 + WINDOW * anchor;
    let steps: [usize; WINDOW] = std::array::from_fn(|k| e + 1 - WINDOW + k);
    let (frames, reference) = if anchor == 0 {
        ([Pose2::IDENTITY; WINDOW], Pose2::IDENTITY)
    } else {
        (std::array::from_fn(|k| gt_ego_pose(clip, steps[k])), gt_ego_pose(clip, e))
    };
    let window = build_window(&clip.agents, &steps, &frames, n);
    let inv = reference.inverse();
    let local = |s: usize| inv.compose(&gt_ego_pose(clip, s));
    let mut ego_in = Vec::with_capacity(EGO_IN);
    for &s in &steps {
        let p = local(s);
        ego_in.extend([
            (p.x / DISP_SCALE) as f32,
            (p.y / DISP_SCALE) as f32,
            p.yaw.sin() as f32,
            p.yaw.cos() as f32,
        ]);
    }
    let prev = local(e - 1);
    let mut ego_target = Vec::with_capacity(2 * h);
    let mut ego_cv = Vec::with_capacity(2 * h);
    for j in 1..=h {
        let p = local(e + j);
        ego_target.extend([p.x as f32, p.y as f32]);
        ego_cv.extend([(-prev.x * j as f64) as f32, (-prev.y * j as f64) as f32]);
    }
    let mut target = vec![0f32; n * h * 2];
    let mut target_valid = vec![0f32; n * h];
    let mut cv = vec![0f32; n * h * 2];
    for (slot, &i) in window.agent_ids.iter().enumerate() {
        let a = &clip.agents[i];
        let last = *steps.iter().rev().find(|&&s| a.valid[s]).expect("selected agents are observed");
        let r = recentre(&a.states[last], &reference);
        for j in 1..=h {
            let s = e + j;
            if !a.valid[s] {
                continue;
            }
            let (x, y) = reference.to_local(a.states[s][0] as f64, a.states[s][1] as f64);
            let o = (slot * h + j - 1) * 2;
            target[o] = (x - r[0]) as f32;
            target[o + 1] = (y - r[1]) as f32;
            let dt = (s - last) as f64 * DT;
            cv[o] = (r[5] * dt) as f32;
            cv[o + 1] = (r[6] * dt) as f32;
            target_valid[slot * h + j - 1] = 1.0;
        }
    }
    ForecastSample { window, ego_in, target, target_valid, cv, ego_target, ego_cv }
}

/// The forecasting head: per agent, its token plus a context vector from the LWM tokens; for the
/// ego, its own recent poses plus the same context. Outputs corrections to constant velocity.
pub struct ForecastHead {
    ctx: Linear,
    agent1: Linear,
    agent2: Linear,
    ego_in: Linear,
    ego1: Linear,
    ego2: Linear,
    horizon: usize,
}

impl ForecastHead {
    pub fn new(cfg: &LwmConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, h) = (cfg.d_lwm, cfg.d_lwm * cfg.ffn_mult);
        Ok(Self {
            ctx: Linear::kaiming(vb.pp("ctx"), cfg.queries * d, d, true)?,
            agent1: Linear::kaiming(vb.pp("agent1"), 2 * d, h, true)?,
            agent2: Linear::small(vb.pp("agent2"), h, 2 * cfg.horizon)?,
            ego_in: Linear::kaiming(vb.pp("ego_in"), EGO_IN, d, true)?,
            ego1: Linear::kaiming(vb.pp("ego1"), 2 * d, h, true)?,
            ego2: Linear::small(vb.pp("ego2"), h, 2 * cfg.horizon)?,
            horizon: cfg.horizon,
        })
    }

    /// `agents [B, S, d]`, `lwm [B, M, d]`, `ego [B, EGO_IN]` → agent displacements
    /// `[B, S, H, 2]` and ego positions `[B, H, 2]`, both in units of [`DISP_SCALE`].
    pub fn forward(
        &self,
        agents: &Tensor,
        lwm: &Tensor,
        ego: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, n, d) = agents.dims3()?;
        let ctx = self.ctx.forward(&lwm.flatten_from(1)?)?.relu()?;
        let a = Tensor::cat(&[agents, &ctx.unsqueeze(1)?.broadcast_as((b, n, d))?.contiguous()?], D::Minus1)?;
        let a = self.agent2.forward(&self.agent1.forward(&a)?.relu()?)?.reshape((b, n, self.horizon, 2))?;
        let e = Tensor::cat(&[&self.ego_in.forward(ego)?.relu()?, &ctx], D::Minus1)?;
        let e = self.ego2.forward(&self.ego1.forward(&e)?.relu()?)?.reshape((b, self.horizon, 2))?;
        Ok((a, e))
    }
}

/// A batch of samples as tensors (targets in units of [`DISP_SCALE`]).
pub struct ForecastBatch {
    pub windows: WindowBatch,
    pub ego_in: Tensor,
    pub target: Tensor,
    pub target_valid: Tensor,
    pub ego_target: Tensor,
    /// Constant-velocity predictions (the prior the head corrects).
    pub cv: Tensor,
    pub ego_cv: Tensor,
}

impl ForecastBatch {
    pub fn new(samples: &[&ForecastSample], h: usize, dev: &Device) -> candle_core::Result<Self> {
        let b = samples.len();
        let windows: Vec<&Window> = samples.iter().map(|s| &s.window).collect();
        // Agent targets follow the batch's agent slots (see `WindowBatch`).
        let n = WindowBatch::slots_for(&windows);
        let cat = |f: fn(&ForecastSample) -> &Vec<f32>, keep: usize, scale: f64| -> Vec<f32> {
            samples
                .iter()
                .flat_map(|s| f(s)[..keep].iter().map(move |&v| (v as f64 / scale) as f32))
                .collect()
        };
        Ok(Self {
            windows: WindowBatch::new(&windows, dev)?,
            ego_in: Tensor::from_vec(cat(|s| &s.ego_in, EGO_IN, 1.0), (b, EGO_IN), dev)?,
            target: Tensor::from_vec(cat(|s| &s.target, n * h * 2, DISP_SCALE), (b, n, h, 2), dev)?,
            target_valid: Tensor::from_vec(cat(|s| &s.target_valid, n * h, 1.0), (b, n, h), dev)?,
            ego_target: Tensor::from_vec(cat(|s| &s.ego_target, 2 * h, DISP_SCALE), (b, h, 2), dev)?,
            cv: Tensor::from_vec(cat(|s| &s.cv, n * h * 2, DISP_SCALE), (b, n, h, 2), dev)?,
            ego_cv: Tensor::from_vec(cat(|s| &s.ego_cv, 2 * h, DISP_SCALE), (b, h, 2), dev)?,
        })
    }
}

/// LWM + forecasting head.
pub struct Forecaster {
    pub lwm: LatentWorldModel,
    pub head: ForecastHead,
}

impl Forecaster {
    pub fn new(cfg: &LwmConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            lwm: LatentWorldModel::new(cfg, vb.pp(PREFIX))?,
            head: ForecastHead::new(cfg, vb.pp("head"))?,
        })
    }

    /// Predictions (agents `[B, S, H, 2]`, ego `[B, H, 2]`, in units of DISP_SCALE): the head
    /// corrects the constant-velocity extrapolation, so what it learns is exactly what the
    /// encoded window says beyond the current velocity (braking, curves, interactions).
    pub fn forward(&self, b: &ForecastBatch) -> candle_core::Result<(Tensor, Tensor)> {
        let (pa, pe, _) = self.forward_with_tokens(b)?;
        Ok((pa, pe))
    }

    /// [`Self::forward`] and the LWM tokens `[B, M, d]` it read.
    fn forward_with_tokens(&self, b: &ForecastBatch) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let (agents, lwm) = self.lwm.forward(&b.windows)?;
        let (da, de) = self.head.forward(&agents, &lwm, &b.ego_in)?;
        Ok(((da + &b.cv)?, (de + &b.ego_cv)?, lwm))
    }

    /// Masked mean Euclidean error (the ADE being reported, in DISP_SCALE units) over agent
    /// points, plus the ego's. Squared error let a few non-CV agents pull the rest off.
    pub fn loss(&self, b: &ForecastBatch) -> candle_core::Result<Tensor> {
        Ok(self.loss_with_tokens(b)?.0)
    }

    /// [`Self::loss`] and the LWM tokens, for objectives that also read them.
    pub fn loss_with_tokens(&self, b: &ForecastBatch) -> candle_core::Result<(Tensor, Tensor)> {
        let (pa, pe, lwm) = self.forward_with_tokens(b)?;
        let dist = |sq: Tensor| (sq + 1e-6)?.sqrt();
        let d = dist((pa - &b.target)?.sqr()?.sum(D::Minus1)?)?;
        let count = b.target_valid.sum_all()?.affine(1.0, 1.0)?; // +1: never divide by zero
        let agent = (d * &b.target_valid)?.sum_all()?.div(&count)?;
        let ego = dist((pe - &b.ego_target)?.sqr()?.sum(D::Minus1)?)?.mean_all()?;
        Ok(((agent + ego)?, lwm))
    }
}

/// Val forecast errors (metres) of the model and of constant velocity on the same pairs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ForecastMetrics {
    /// Valid (agent, future step) pairs averaged over.
    pub pairs: usize,
    pub ade: f64,
    pub cv_ade: f64,
    /// At the horizon, over agents observed there.
    pub fde: f64,
    pub cv_fde: f64,
    pub ego_ade: f64,
    pub ego_cv_ade: f64,
}

#[derive(Default)]
struct Acc {
    pairs: usize,
    ade: f64,
    cv: f64,
    finals: usize,
    fde: f64,
    cv_fde: f64,
    ego_n: usize,
    ego: f64,
    ego_cv: f64,
}

impl Acc {
    fn finish(&self) -> ForecastMetrics {
        let d = |a: f64, n: usize| if n == 0 { 0.0 } else { a / n as f64 };
        ForecastMetrics {
            pairs: self.pairs,
            ade: d(self.ade, self.pairs),
            cv_ade: d(self.cv, self.pairs),
            fde: d(self.fde, self.finals),
            cv_fde: d(self.cv_fde, self.finals),
            ego_ade: d(self.ego, self.ego_n),
            ego_cv_ade: d(self.ego_cv, self.ego_n),
        }
    }
}

/// Forecast metrics over `samples` (batched, no gradients): all windows, and LWM_0 windows only.
pub fn evaluate(
    model: &Forecaster,
    samples: &[ForecastSample],
    anchors: &[usize],
    h: usize,
    dev: &Device,
) -> Result<(ForecastMetrics, ForecastMetrics)> {
    let (mut all, mut first) = (Acc::default(), Acc::default());
    for (chunk, anc) in samples.chunks(64).zip(anchors.chunks(64)) {
        let refs: Vec<&ForecastSample> = chunk.iter().collect();
        let batch = ForecastBatch::new(&refs, h, dev)?;
        let n = batch.windows.slots();
        let (pa, pe) = model.forward(&batch)?;
        let pa: Vec<f32> = pa.flatten_all()?.to_vec1()?;
        let pe: Vec<f32> = pe.flatten_all()?.to_vec1()?;
        for (bi, (s, &a)) in chunk.iter().zip(anc).enumerate() {
            for acc in if a == 0 { vec![&mut all, &mut first] } else { vec![&mut all] } {
                for slot in 0..n {
                    for j in 0..h {
                        if s.target_valid[slot * h + j] == 0.0 {
                            continue;
                        }
                        let o = (slot * h + j) * 2;
                        let p = ((bi * n + slot) * h + j) * 2;
                        let err = f64::hypot(
                            (pa[p] as f64) * DISP_SCALE - s.target[o] as f64,
                            (pa[p + 1] as f64) * DISP_SCALE - s.target[o + 1] as f64,
                        );
                        let cv = f64::hypot(
                            (s.cv[o] - s.target[o]) as f64,
                            (s.cv[o + 1] - s.target[o + 1]) as f64,
                        );
                        acc.pairs += 1;
                        acc.ade += err;
                        acc.cv += cv;
                        if j == h - 1 {
                            acc.finals += 1;
                            acc.fde += err;
                            acc.cv_fde += cv;
                        }
                    }
                }
                for j in 0..h {
                    let p = (bi * h + j) * 2;
                    let (tx, ty) = (s.ego_target[2 * j] as f64, s.ego_target[2 * j + 1] as f64);
                    acc.ego_n += 1;
                    acc.ego += f64::hypot(pe[p] as f64 * DISP_SCALE - tx, pe[p + 1] as f64 * DISP_SCALE - ty);
                    acc.ego_cv += f64::hypot(s.ego_cv[2 * j] as f64 - tx, s.ego_cv[2 * j + 1] as f64 - ty);
                }
            }
        }
    }
    Ok((all.finish(), first.finish()))
}

impl ForecastMetrics {
    pub fn to_map(&self) -> BTreeMap<String, f64> {
        BTreeMap::from([
            ("ade".to_string(), self.ade),
            ("cv_ade".to_string(), self.cv_ade),
            ("fde".to_string(), self.fde),
            ("cv_fde".to_string(), self.cv_fde),
            ("ego_ade".to_string(), self.ego_ade),
            ("ego_cv_ade".to_string(), self.ego_cv_ade),
        ])
    }
}
