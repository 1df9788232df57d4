//! Open-loop metrics of one predicted trajectory against one clip (paper §4.1).
//!
//! - ADE: mean L2 over the 64 future steps, XY only; FDE: L2 at step 64; minADE over samples.
//! - Corner Dist (LCDrive's definition, not AR1's min-over-samples one): mean over 64 steps × 4
//!   corners of the distance between corresponding corners of the predicted and expert ego boxes,
//!   both with the fixed `[ego]` dimensions.
//! - OffRoad@T: some footprint corner is outside the drivable area (the union of the map's
//!   polygons, boundary counts as inside, no tolerance — NAVSIM DAC) at some future step within
//!   T s (2.5 s → steps 1..=25, 5.0 s → steps 1..=50). Not computable without a map.
//! - Coll@T: the ego footprint intersects (touching counts) the box of an agent valid at the same
//!   step, within T s. Agents whose box already overlaps the ego footprint at t0 are ignored
//!   (NAVSIM; also drops auto-labelled copies of the ego car).
//!
//! Each check is computed once as the first violating step, so both windows come from one pass.
use serde::{Deserialize, Serialize};

use crate::data::clip::{Clip, FUT, T0};
use crate::geometry::EgoBox;
use crate::geometry::{DrivableArea, OrientedBox, Polygon, Pose2};

/// Future steps in the 2.5 s and 5.0 s windows.
pub const WINDOW_2_5: usize = 25;
pub const WINDOW_5_0: usize = 50;

/// Metrics of one sampled trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SampleMetrics {
    pub ade: f64,
    pub fde: f64,
    pub corner_dist: f64,
    /// First future step (1-based, ≤ 50) with a corner off the drivable area; None when none or
    /// when the clip has no map (see [`ClipTruth::has_map`]).
    pub offroad_step: Option<usize>,
    /// First future step (1-based, ≤ 50) whose footprint intersects a counted agent box.
    pub coll_step: Option<usize>,
}

impl SampleMetrics {
    pub fn offroad_within(&self, steps: usize) -> bool {
        self.offroad_step.is_some_and(|s| s <= steps)
    }
    pub fn coll_within(&self, steps: usize) -> bool {
        self.coll_step.is_some_and(|s| s <= steps)
    }
}

/// A drivable area with each polygon's bounding box, for a cheap reject before ray casting.
struct AreaIndex<'a> {
    polys: Vec<(&'a Polygon, (f64, f64, f64, f64))>,
}

impl<'a> AreaIndex<'a> {
    fn new(area: &'a DrivableArea) -> Self {
        AreaIndex { polys: area.polygons.iter().map(|p| (p, p.bounds())).collect() }
    }

    fn covers(&self, x: f64, y: f64) -> bool {
        self.polys.iter().any(|(p, b)| x >= b.0 && x <= b.2 && y >= b.1 && y <= b.3 && p.covers(x, y))
    }
}

/// Everything about a clip the metrics need, computed once and shared by all samples.
pub struct ClipTruth<'a> {
    pub gt: Vec<Pose2>,
    gt_corners: Vec<[(f64, f64); 4]>,
    /// Counted agent boxes at future steps 1..=50 (index step − 1).
    agents: Vec<Vec<OrientedBox>>,
    map: Option<AreaIndex<'a>>,
    ego: EgoBox,
    /// Agents ignored because they overlap the ego at t0.
    pub ignored_agents: Vec<usize>,
}

impl<'a> ClipTruth<'a> {
    pub fn new(clip: &'a Clip, ego: &EgoBox) -> Self {
        let gt = clip.future_poses();
        let fp = |p: &Pose2| ego.footprint(p);
        let gt_corners = gt.iter().map(|p| fp(p).corners()).collect();
        let ego_t0 = fp(&Pose2::IDENTITY);
        let ignored_agents: Vec<usize> = clip
            .agents
            .iter()
            .enumerate()
            .filter(|(_, a)| a.box_at(T0).is_some_and(|b| b.overlaps(&ego_t0)))
            .map(|(i, _)| i)
            .collect();
        let agents = (1..=WINDOW_5_0)
            .map(|i| {
                clip.agents
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| !ignored_agents.contains(j))
                    .filter_map(|(_, a)| a.box_at(T0 + i))
                    .collect()
            })
            .collect();
        ClipTruth {
            gt,
            gt_corners,
            agents,
            map: clip.map.as_ref().map(AreaIndex::new),
            ego: *ego,
            ignored_agents,
        }
    }

    pub fn has_map(&self) -> bool {
        self.map.is_some()
    }

    /// Metrics of one predicted trajectory (64 poses in rig(t0)).
    pub fn sample(&self, pred: &[Pose2]) -> SampleMetrics {
        debug_assert_eq!(pred.len(), FUT);
        let fp = |p: &Pose2| self.ego.footprint(p);
        let ade = crate::geometry::ade(pred, &self.gt);
        let mut corner = 0.0;
        for (i, p) in pred.iter().enumerate() {
            let pc = fp(p).corners();
            for (a, b) in pc.iter().zip(&self.gt_corners[i]) {
                corner += (a.0 - b.0).hypot(a.1 - b.1);
            }
        }
        let n = pred.len() as f64;
        let last = pred.len() - 1;
        let fde = (pred[last].x - self.gt[last].x).hypot(pred[last].y - self.gt[last].y);
        let mut offroad_step = None;
        let mut coll_step = None;
        for (i, p) in pred.iter().take(WINDOW_5_0).enumerate() {
            if offroad_step.is_some() && coll_step.is_some() {
                break;
            }
            let b = fp(p);
            if offroad_step.is_none() {
                if let Some(m) = &self.map {
                    if b.corners().iter().any(|&(x, y)| !m.covers(x, y)) {
                        offroad_step = Some(i + 1);
                    }
                }
            }
            if coll_step.is_none() && self.agents[i].iter().any(|a| b.overlaps(a)) {
                coll_step = Some(i + 1);
            }
        }
        SampleMetrics { ade, fde, corner_dist: corner / (4.0 * n), offroad_step, coll_step }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;

    fn ego() -> EgoBox {
        EgoBox::default()
    }

    #[test]
    fn gt_scores_zero_error_and_offsets_score_their_size() {
        let clip = toy_clip("a", 10.0, 0.0, None);
        let t = ClipTruth::new(&clip, &ego());
        let m = t.sample(&t.gt);
        assert_eq!((m.ade, m.fde, m.corner_dist), (0.0, 0.0, 0.0));
        assert_eq!(m.offroad_step, None);
        // Lead vehicle at constant gap 20 m: no collision.
        assert_eq!(m.coll_step, None);
        // A pure 1 m lateral shift: ADE = FDE = Corner = 1.
        let shifted: Vec<Pose2> = t.gt.iter().map(|p| Pose2::new(p.x, p.y + 1.0, p.yaw)).collect();
        let m = t.sample(&shifted);
        assert!(
            (m.ade - 1.0).abs() < 1e-12 && (m.fde - 1.0).abs() < 1e-12 && (m.corner_dist - 1.0).abs() < 1e-12
        );
        // A heading error at the right position moves corners, not ADE: a 90° turn in place moves
        // every corner of a box centred c ahead of the pose by the chord √2·|corner − pose|.
        let turned: Vec<Pose2> =
            t.gt.iter().map(|p| Pose2::new(p.x, p.y, p.yaw + std::f64::consts::FRAC_PI_2)).collect();
        let m = t.sample(&turned);
        let e = ego();
        let r_front = (e.rear_axle_to_center + e.length / 2.0).hypot(e.width / 2.0);
        let r_rear = (e.rear_axle_to_center - e.length / 2.0).hypot(e.width / 2.0);
        let want = std::f64::consts::SQRT_2 * (r_front + r_rear) / 2.0;
        assert_eq!(m.ade, 0.0);
        assert!((m.corner_dist - want).abs() < 1e-9, "{} vs {want}", m.corner_dist);
    }

    #[test]
    fn offroad_and_collision_windows() {
        let clip = toy_clip("a", 10.0, 0.0, None);
        let t = ClipTruth::new(&clip, &ego());
        // Drift left 0.1 m per step: the left corners (y = w/2 + drift) leave the road edge at
        // y = 5.25 once drift > 5.25 − 1.1485, i.e. at step 42 (between 2.5 s and 5.0 s).
        let drift: Vec<Pose2> =
            t.gt.iter().enumerate().map(|(i, p)| Pose2::new(p.x, 0.1 * (i + 1) as f64, p.yaw)).collect();
        let m = t.sample(&drift);
        assert_eq!(m.offroad_step, Some(42));
        assert!(!m.offroad_within(WINDOW_2_5) && m.offroad_within(WINDOW_5_0));
        // Standing still: the lead car drives away, no collision. Driving at 20 m/s: the ego front
        // (x + 1.461 + 2.588) reaches the lead's rear (20 + 10 t − 2.25) when 10 t ≥ 13.70.
        let fast: Vec<Pose2> = (1..=64).map(|i| Pose2::new(2.0 * i as f64, 0.0, 0.0)).collect();
        let m = t.sample(&fast);
        assert_eq!(m.coll_step, Some(14));
        // No map: OffRoad not computable.
        let mut nomap = clip.clone();
        nomap.map = None;
        let t2 = ClipTruth::new(&nomap, &ego());
        assert!(!t2.has_map() && t2.sample(&drift).offroad_step.is_none());
    }

    #[test]
    fn agents_overlapping_ego_at_t0_are_ignored() {
        let mut clip = toy_clip("a", 10.0, 0.0, None);
        // A copy of the ego riding along (an auto-label ghost): overlaps at t0 and always after.
        let mut ghost = clip.agents[0].clone();
        for (s, st) in ghost.states.iter_mut().enumerate() {
            let t = (s as f32 - T0 as f32) * 0.1;
            *st = [1.461 + 10.0 * t, 0.0, 0.0, 5.0, 2.2, 10.0, 0.0];
        }
        clip.agents.push(ghost.clone());
        let t = ClipTruth::new(&clip, &ego());
        assert_eq!(t.ignored_agents, vec![2]);
        assert_eq!(t.sample(&t.gt).coll_step, None);
        // The same agent not observed at t0 is counted.
        ghost.valid[T0] = false;
        clip.agents[2] = ghost;
        let t = ClipTruth::new(&clip, &ego());
        assert!(t.ignored_agents.is_empty());
        assert_eq!(t.sample(&t.gt).coll_step, Some(1));
    }
}
