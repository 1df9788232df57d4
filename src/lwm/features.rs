//! LWM input windows: the N nearest agents over a 1.0 s window (10 frames), each frame's boxes
//! re-centred into that frame's ego pose, as normalised per-timestep features (paper App. A.1).
//!
//! Per timestep: position, heading (sin, cos), length, width, velocity ([`STATE_FEATS`]) plus the
//! 4 BEV box corners ([`CORNER_FEATS`]). The agent class enters through the encoder's agent-type
//! embedding. Unobserved timesteps and padding agents are all-zero rows with a zero mask.
use candle_core::{Device, Result, Tensor};

use crate::data::clip::{AgentTrack, Clip, T0};
use crate::geometry::{OrientedBox, Pose2};

/// Frames per LWM window (1.0 s at 10 Hz).
pub const WINDOW: usize = 10;
/// x, y, sin ψ, cos ψ, length, width, vx, vy.
pub const STATE_FEATS: usize = 8;
/// The 4 BEV corners (x, y each).
pub const CORNER_FEATS: usize = 8;
/// Features per agent and timestep: F + 8.
pub const FEATS: usize = STATE_FEATS + CORNER_FEATS;
/// Normalisers: positions and corners (m), box sizes (m), velocities (m/s).
pub const POS_SCALE: f64 = 50.0;
pub const SIZE_SCALE: f64 = 5.0;
pub const VEL_SCALE: f64 = 10.0;

/// One agent state `[x, y, yaw, length, width, vx, vy]` (rig(t0)) re-centred into `ego` (also
/// rig(t0)): position and heading transformed, velocity rotated (it stays ground-relative).
pub fn recentre(s: &[f32; 7], ego: &Pose2) -> [f64; 7] {
    let (lx, ly) = ego.to_local(s[0] as f64, s[1] as f64);
    let (sn, c) = ego.yaw.sin_cos();
    let (vx, vy) = (s[5] as f64, s[6] as f64);
    [lx, ly, s[2] as f64 - ego.yaw, s[3] as f64, s[4] as f64, c * vx + sn * vy, -sn * vx + c * vy]
}

/// Normalised features of a re-centred state.
pub fn features(r: &[f64; 7]) -> [f32; FEATS] {
    let b = OrientedBox { cx: r[0], cy: r[1], yaw: r[2], length: r[3], width: r[4] };
    let mut f = [0f32; FEATS];
    let head = [
        r[0] / POS_SCALE,
        r[1] / POS_SCALE,
        r[2].sin(),
        r[2].cos(),
        r[3] / SIZE_SCALE,
        r[4] / SIZE_SCALE,
        r[5] / VEL_SCALE,
        r[6] / VEL_SCALE,
    ];
    for (o, v) in f.iter_mut().zip(head) {
        *o = v as f32;
    }
    for (k, (x, y)) in b.corners().iter().enumerate() {
        f[STATE_FEATS + 2 * k] = (x / POS_SCALE) as f32;
        f[STATE_FEATS + 2 * k + 1] = (y / POS_SCALE) as f32;
    }
    f
}

/// One LWM input window over N agent slots (nearest first, padding last).
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub n: usize,
    /// `[N, WINDOW, FEATS]`.
    pub feats: Vec<f32>,
    /// `[N, WINDOW]`: 1 where the agent is observed.
    pub step_valid: Vec<f32>,
    /// `[N]` agent class ids (0 for padding).
    pub class: Vec<u32>,
    /// `[N]`: 1 for a present agent, 0 for padding.
    pub agent_valid: Vec<f32>,
    /// Index into the clip's agents of each present slot (`len ≤ N`).
    pub agent_ids: Vec<usize>,
}

impl Window {
    /// Agents present.
    pub fn present(&self) -> usize {
        self.agent_ids.len()
    }

    /// Features of slot `a` at frame `k`.
    pub fn feat(&self, a: usize, k: usize) -> &[f32] {
        let o = (a * WINDOW + k) * FEATS;
        &self.feats[o..o + FEATS]
    }
}

/// Build a window from agent-grid steps `steps[k]`, frame k re-centred into `ego[k]`. The N
/// agents nearest to the ego at the window's reference (last) frame are kept; an agent not seen
/// there is ranked by its last observed frame in the window; agents never seen are dropped.
pub fn build_window(
    agents: &[AgentTrack],
    steps: &[usize; WINDOW],
    ego: &[Pose2; WINDOW],
    n: usize,
) -> Window {
    let mut ranked: Vec<(f64, usize)> = agents
        .iter()
        .enumerate()
        .filter_map(|(i, a)| {
            let k = (0..WINDOW).rev().find(|&k| a.valid[steps[k]])?;
            let s = &a.states[steps[k]];
            let (lx, ly) = ego[k].to_local(s[0] as f64, s[1] as f64);
            Some((lx.hypot(ly), i))
        })
        .collect();
    ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    ranked.truncate(n);
    let mut w = Window {
        n,
        feats: vec![0.0; n * WINDOW * FEATS],
        step_valid: vec![0.0; n * WINDOW],
        class: vec![0; n],
        agent_valid: vec![0.0; n],
        agent_ids: ranked.iter().map(|r| r.1).collect(),
    };
    for (slot, &(_, i)) in ranked.iter().enumerate() {
        let a = &agents[i];
        w.class[slot] = a.class as u32;
        w.agent_valid[slot] = 1.0;
        for k in 0..WINDOW {
            if !a.valid[steps[k]] {
                continue;
            }
            w.step_valid[slot * WINDOW + k] = 1.0;
            let f = features(&recentre(&a.states[steps[k]], &ego[k]));
            let o = (slot * WINDOW + k) * FEATS;
            w.feats[o..o + FEATS].copy_from_slice(&f);
        }
    }
    w
}

/// The ground-truth ego pose (rig(t0)) at agent-grid step `s`.
pub fn gt_ego_pose(clip: &Clip, s: usize) -> Pose2 {
    let r = if s <= T0 { &clip.ego_hist[s][..3] } else { &clip.ego_future[s - T0 - 1][..] };
    Pose2::new(r[0] as f64, r[1] as f64, r[2] as f64)
}

/// The window behind LWM_0: the last 1.0 s of history (steps t0−0.9 … t0), all in rig(t0).
pub fn history_window(clip: &Clip, n: usize) -> Window {
    let steps: [usize; WINDOW] = std::array::from_fn(|k| T0 + 1 - WINDOW + k);
    build_window(&clip.agents, &steps, &[Pose2::IDENTITY; WINDOW], n)
}

/// A batch of windows as tensors, padded only to the most agents any window of the batch has
/// (at least 1), not to N. The per-agent inputs hold the present agents alone: padding is masked
/// and changes nothing, so it is not computed (synthetic windows fill about half their slots).
pub struct WindowBatch {
    b: usize,
    s: usize,
    /// `[P, WINDOW, FEATS]`: the present agents of the batch, window by window, slot by slot.
    pub feats: Tensor,
    /// `[P, WINDOW]` (f32 0/1).
    pub step_valid: Tensor,
    /// `[P]` (u32).
    pub class: Tensor,
    /// `[B·S]` (u32): each slot's row among the P computed agents, or P for a padding slot.
    pub slot_rows: Tensor,
    /// `[B, S]` (f32 0/1).
    pub agent_valid: Tensor,
}

impl WindowBatch {
    /// Stack windows (all built with the same N).
    pub fn new(windows: &[&Window], dev: &Device) -> Result<Self> {
        let b = windows.len();
        let n = windows.first().map_or(0, |w| w.n);
        if windows.iter().any(|w| w.n != n) {
            candle_core::bail!("WindowBatch: windows with different agent counts");
        }
        let s = Self::slots_for(windows);
        let (mut feats, mut step_valid, mut class) = (Vec::new(), Vec::new(), Vec::new());
        let mut rows = Vec::with_capacity(b * s);
        let mut padding = Vec::new();
        for w in windows {
            for a in 0..s {
                if w.agent_valid[a] > 0.0 {
                    rows.push(class.len() as u32);
                    feats.extend_from_slice(&w.feats[a * WINDOW * FEATS..][..WINDOW * FEATS]);
                    step_valid.extend_from_slice(&w.step_valid[a * WINDOW..][..WINDOW]);
                    class.push(w.class[a]);
                } else {
                    padding.push(rows.len());
                    rows.push(0);
                }
            }
        }
        let p = class.len();
        for i in padding {
            rows[i] = p as u32;
        }
        Ok(Self {
            b,
            s,
            feats: Tensor::from_vec(feats, (p, WINDOW, FEATS), dev)?,
            step_valid: Tensor::from_vec(step_valid, (p, WINDOW), dev)?,
            class: Tensor::from_vec(class, p, dev)?,
            slot_rows: Tensor::from_vec(rows, b * s, dev)?,
            agent_valid: Tensor::from_vec(
                windows.iter().flat_map(|w| w.agent_valid[..s].iter().copied()).collect(),
                (b, s),
                dev,
            )?,
        })
    }

    /// Agent slots a batch of these windows keeps: the most present agents, at least 1 and at
    /// most N.
    pub fn slots_for(windows: &[&Window]) -> usize {
        let n = windows.first().map_or(1, |w| w.n);
        windows.iter().map(|w| w.present()).max().unwrap_or(0).clamp(1, n.max(1))
    }

    /// Agent slots kept.
    pub fn slots(&self) -> usize {
        self.s
    }

    /// Agents present in the batch: the rows the encoder computes.
    pub fn present(&self) -> usize {
        self.feats.dims()[0]
    }

    pub fn len(&self) -> usize {
        self.b
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::clip::{AgentClass, STEPS};
    use crate::data::fixtures::toy_clip;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn recentre_hand_computed() {
        // Ego at (10, 5) heading +90°: its x axis is world +y. An agent at (10, 8) heading 90°
        // moving at world (0, 3) m/s is 3 m straight ahead, heading 0, moving forward at 3 m/s.
        let ego = Pose2::new(10.0, 5.0, FRAC_PI_2);
        let r = recentre(&[10.0, 8.0, FRAC_PI_2 as f32, 4.0, 2.0, 0.0, 3.0], &ego);
        let want = [3.0, 0.0, 0.0, 4.0, 2.0, 3.0, 0.0];
        for (a, b) in r.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{r:?}");
        }
        // An agent at (8, 5) is 2 m to the ego's left (world −x); heading world +x is −90° in the
        // ego frame, and world velocity (1, 0) is −1 m/s lateral.
        let r = recentre(&[8.0, 5.0, 0.0, 4.0, 2.0, 1.0, 0.0], &ego);
        let want = [0.0, 2.0, -FRAC_PI_2, 4.0, 2.0, 0.0, -1.0];
        for (a, b) in r.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{r:?}");
        }
        // Corners of the first agent in the ego frame: a 4×2 box centred 3 m ahead.
        let f = features(&[3.0, 0.0, 0.0, 4.0, 2.0, 3.0, 0.0]);
        let c: Vec<f64> = f[STATE_FEATS..].iter().map(|&v| v as f64 * POS_SCALE).collect();
        let want = [5.0, 1.0, 1.0, 1.0, 1.0, -1.0, 5.0, -1.0];
        for (a, b) in c.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{c:?}");
        }
    }

    #[test]
    fn history_window_selects_nearest_and_masks() {
        let mut clip = toy_clip("c", 10.0, 0.0, None);
        // A far agent, seen only at step 3 (outside the window): dropped.
        let mut far = clip.agents[0].clone();
        far.valid = (0..STEPS).map(|s| s == 3).collect();
        clip.agents.push(far);
        let w = history_window(&clip, 4);
        // Lead at 20 m ahead is nearer than the pedestrian at (30, ~7.2).
        assert_eq!(w.agent_ids, vec![0, 1]);
        assert_eq!(w.agent_valid, vec![1.0, 1.0, 0.0, 0.0]);
        assert_eq!(w.class[1], AgentClass::Pedestrian as u32);
        // Pedestrian seen from t0 only: the last frame of the window.
        assert_eq!(&w.step_valid[WINDOW..2 * WINDOW], &[0., 0., 0., 0., 0., 0., 0., 0., 0., 1.]);
        assert!(w.feat(1, 0).iter().all(|&v| v == 0.0));
        // Lead at t0: x = 20 m.
        assert!((w.feat(0, WINDOW - 1)[0] as f64 * POS_SCALE - 20.0).abs() < 1e-4);
        assert!(w.feats[2 * WINDOW * FEATS..].iter().all(|&v| v == 0.0));
        // Truncation keeps the nearest.
        assert_eq!(history_window(&clip, 1).agent_ids, vec![0]);
    }
}
