//! Closed-loop scores of one run, NAVSIM/nuPlan style, and their summaries.
//!
//! Per clip, over the closed-loop steps t0+0.1 … t0+H at 10 Hz (world frame, every agent of the
//! world, not only the clip's 16 nearest):
//!
//! - **NC**, no at-fault collision (nuPlan's classification, NAVSIM's scores): the first overlap
//!   of the ego box with each agent is classified as *stopped ego* (ego slower than 0.05 m/s),
//!   *stopped track* (the agent slower than 0.05 m/s), *active rear* (the agent's centre behind
//!   the ego's rear axle), *active front* (the ego's front edge inside the agent's box) or *active
//!   lateral*. Stopped track and active front are at fault, lateral only when the ego straddles
//!   lanes or leaves the drivable area; stopped ego and rear are not (an agent rear-ending the ego
//!   is not its fault). NC is 0 after an at-fault collision with a vehicle or VRU, ½ with a static
//!   object (class `Static`: parked cars and obstacles), else 1. Agents overlapping the ego at t0
//!   are ignored (NAVSIM).
//! - **DAC**, drivable-area compliance: 1 when every corner of the ego box stays on the drivable
//!   area at every step (no tolerance, as NAVSIM), else 0.
//! - **TLC**, traffic-light compliance (NAVSIM v2): 0 when the ego's front bumper crosses a stop
//!   line of its path while that light is red.
//! - **EP**, ego progress (NAVSIM): the arc length of the ego's final position projected on the
//!   expert's closed-loop route from t0, over the length of that route, clamped to [0, 1]; 1 when
//!   the expert itself moves less than `closed_loop.min_progress_m` (NAVSIM's reference is
//!   PDM-Closed; here it is the reactive expert of the same world).
//! - **TTC**: 0 when at some step, with ego and agents extrapolated at constant velocity, the ego
//!   would overlap an agent ahead of its rear axle within `closed_loop.ttc_s` (0.1 s steps;
//!   skipped while the ego stands and for agents it already overlaps), else 1.
//! - **C**, comfort: 1 when longitudinal acceleration, lateral acceleration, yaw rate, yaw
//!   acceleration, longitudinal jerk and jerk magnitude stay within nuPlan's limits (the ones
//!   NAVSIM uses, [`COMFORT`]). Derivatives are least-squares slopes over a 0.5 s window (a
//!   Savitzky–Golay first derivative), taken over the history and the run so t0 is not an edge.
//!
//! The combined score follows NAVSIM's PDM score with TLC as one more multiplicative penalty
//! (as in NAVSIM v2's EPDMS): **score = NC · DAC · TLC · (5·EP + 5·TTC + 2·C) / 12**.
use serde::{Deserialize, Serialize};

use crate::data::clip::{Scenario, DT};
use crate::data::AgentClass;
use crate::geometry::{EgoBox, OrientedBox, Pose2};
use crate::world::agents::Agent;
use crate::world::road::Road;
use crate::world::scene::LightState;
use crate::world::sim::Frame;

/// Below this speed (m/s) a road user stands (nuPlan's stopped-ego / stopped-track rule).
pub const STOPPED: f64 = 0.05;

/// nuPlan's comfort limits (`ego_is_comfortable`), as NAVSIM scores them.
pub struct ComfortLimits {
    pub min_lon_accel: f64,
    pub max_lon_accel: f64,
    pub max_abs_lat_accel: f64,
    pub max_abs_yaw_rate: f64,
    pub max_abs_yaw_accel: f64,
    pub max_abs_lon_jerk: f64,
    pub max_abs_jerk: f64,
}

pub const COMFORT: ComfortLimits = ComfortLimits {
    min_lon_accel: -4.05,
    max_lon_accel: 2.40,
    max_abs_lat_accel: 4.89,
    max_abs_yaw_rate: 0.95,
    max_abs_yaw_accel: 1.93,
    max_abs_lon_jerk: 4.13,
    max_abs_jerk: 8.37,
};

/// nuPlan's collision types.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionKind {
    StoppedEgo,
    StoppedTrack,
    ActiveFront,
    ActiveRear,
    ActiveLateral,
}

/// Which NC group an agent class belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Party {
    Vehicle,
    Vru,
    Static,
}

impl Party {
    pub fn of(c: AgentClass) -> Party {
        match c {
            AgentClass::Pedestrian | AgentClass::Cyclist => Party::Vru,
            AgentClass::Static => Party::Static,
            _ => Party::Vehicle,
        }
    }
}

/// One collision: the first step (1 = t0 + 0.1 s) the ego box overlaps an agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Collision {
    pub step: usize,
    /// Index of the agent in the world (not in the clip's nearest-16 list).
    pub agent: usize,
    pub party: Party,
    pub kind: CollisionKind,
    pub at_fault: bool,
}

/// The largest magnitudes the comfort check saw (minimum for braking).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct ComfortPeaks {
    pub min_lon_accel: f64,
    pub max_lon_accel: f64,
    pub lat_accel: f64,
    pub yaw_rate: f64,
    pub yaw_accel: f64,
    pub lon_jerk: f64,
    pub jerk: f64,
}

impl ComfortPeaks {
    pub fn within(&self, l: &ComfortLimits) -> bool {
        self.min_lon_accel >= l.min_lon_accel
            && self.max_lon_accel <= l.max_lon_accel
            && self.lat_accel <= l.max_abs_lat_accel
            && self.yaw_rate <= l.max_abs_yaw_rate
            && self.yaw_accel <= l.max_abs_yaw_accel
            && self.lon_jerk <= l.max_abs_lon_jerk
            && self.jerk <= l.max_abs_jerk
    }
}

/// The sub-scores and the combined score of one closed-loop run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    pub nc: f64,
    pub dac: f64,
    pub tlc: f64,
    pub ep: f64,
    pub ttc: f64,
    pub comfort: f64,
    pub score: f64,
    /// Every collision (at fault or not), in order.
    pub collisions: Vec<Collision>,
    /// Steps with part of the ego box off the drivable area.
    pub offroad_steps: usize,
    /// First step the ego crossed a stop line at red.
    pub red_light_step: Option<usize>,
    /// First step whose constant-velocity extrapolation collides within `ttc_s`.
    pub ttc_step: Option<usize>,
    pub comfort_peaks: ComfortPeaks,
    /// Progress along the expert's route (m) and the route's length.
    pub progress_m: f64,
    pub expert_progress_m: f64,
    /// Mean distance (m) between the ego's and the expert's positions, step by step.
    pub ade_to_expert: f64,
}

/// What a run's scores are computed from (world frame).
pub struct Trace<'a> {
    pub road: &'a Road,
    pub agents: &'a [Agent],
    pub ego_dims: EgoBox,
    pub ego_path: usize,
    /// The 16 instants up to t0; the last is t0.
    pub history: &'a [Frame],
    /// The closed-loop instants t0 + 0.1 … t0 + H.
    pub frames: &'a [Frame],
    /// The reactive expert's instants over the same times (its route and progress).
    pub reference: &'a [Frame],
}

/// Thresholds of the scores.
#[derive(Debug, Clone, Copy)]
pub struct Thresholds {
    pub ttc_s: f64,
    pub min_progress_m: f64,
}

fn agent_box(a: &Agent, p: &Pose2) -> OrientedBox {
    OrientedBox { cx: p.x, cy: p.y, yaw: p.yaw, length: a.length, width: a.width }
}

/// Does the segment a–b meet the box (Liang–Barsky in the box frame)?
fn segment_meets_box(a: (f64, f64), b: (f64, f64), bx: &OrientedBox) -> bool {
    let f = Pose2::new(bx.cx, bx.cy, bx.yaw);
    let (ax, ay) = f.to_local(a.0, a.1);
    let (bx_, by) = f.to_local(b.0, b.1);
    let (hl, hw) = (bx.length / 2.0, bx.width / 2.0);
    let (dx, dy) = (bx_ - ax, by - ay);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-dx, ax + hl), (dx, hl - ax), (-dy, ay + hw), (dy, hw - ay)] {
        if p.abs() < 1e-12 {
            if q < 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

/// Is every corner of the ego box in one lane of its path?
fn in_one_lane(road: &Road, path: usize, s_hint: f64, bx: &OrientedBox) -> bool {
    let p = &road.paths[path];
    let half = road.lane_width / 2.0 + 1e-6;
    let lane_of = |(x, y): (f64, f64)| {
        let (_, d) = p.project_near(x, y, s_hint, 40.0);
        road.lanes[path].iter().position(|c| (d - c).abs() <= half)
    };
    let lanes: Vec<Option<usize>> = bx.corners().into_iter().map(lane_of).collect();
    lanes[0].is_some() && lanes.iter().all(|l| *l == lanes[0])
}

fn classify(t: &Trace, k: usize, i: usize, ego: &OrientedBox) -> (CollisionKind, bool) {
    let f = &t.frames[k];
    let a = &t.agents[i];
    let (p, vx, vy) = f.agents[i];
    if f.ego_v.abs() < STOPPED {
        return (CollisionKind::StoppedEgo, false);
    }
    if vx.hypot(vy) < STOPPED {
        return (CollisionKind::StoppedTrack, true);
    }
    if f.ego.to_local(p.x, p.y).0 < 0.0 {
        return (CollisionKind::ActiveRear, false);
    }
    let c = ego.corners();
    if segment_meets_box(c[0], c[3], &agent_box(a, &p)) {
        return (CollisionKind::ActiveFront, true);
    }
    let straddles = !in_one_lane(t.road, t.ego_path, f.ego_s, ego) || !t.road.area.covers_box(ego);
    (CollisionKind::ActiveLateral, straddles)
}

/// Least-squares slope of `v` (sampled every `DT`) at each index over ±2 samples (fewer at the
/// ends).
fn slope(v: &[f64]) -> Vec<f64> {
    let n = v.len();
    (0..n)
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(2), (i + 2).min(n - 1));
            let m = (hi - lo + 1) as f64;
            let tm = (lo + hi) as f64 / 2.0;
            let vm = v[lo..=hi].iter().sum::<f64>() / m;
            let (mut num, mut den) = (0.0, 0.0);
            for (j, x) in v.iter().enumerate().take(hi + 1).skip(lo) {
                num += (j as f64 - tm) * (x - vm);
                den += (j as f64 - tm).powi(2);
            }
            if den > 0.0 {
                num / den / DT
            } else {
                0.0
            }
        })
        .collect()
}

/// Comfort peaks over the run's steps (`poses`: history then run; the first `skip` are history).
pub fn comfort_peaks(poses: &[Pose2], skip: usize) -> ComfortPeaks {
    let xs: Vec<f64> = poses.iter().map(|p| p.x).collect();
    let ys: Vec<f64> = poses.iter().map(|p| p.y).collect();
    let mut yaw = Vec::with_capacity(poses.len());
    for p in poses {
        let y = match yaw.last() {
            Some(&prev) => prev + crate::geometry::wrap_angle(p.yaw - prev),
            None => p.yaw,
        };
        yaw.push(y);
    }
    let (vx, vy) = (slope(&xs), slope(&ys));
    let (ax, ay) = (slope(&vx), slope(&vy));
    let (jx, jy) = (slope(&ax), slope(&ay));
    let yaw_rate = slope(&yaw);
    let yaw_accel = slope(&yaw_rate);
    let v_lon: Vec<f64> = (0..poses.len()).map(|i| vx[i] * yaw[i].cos() + vy[i] * yaw[i].sin()).collect();
    let a_lon = slope(&v_lon);
    let j_lon = slope(&a_lon);
    let mut pk =
        ComfortPeaks { min_lon_accel: f64::INFINITY, max_lon_accel: f64::NEG_INFINITY, ..Default::default() };
    for i in skip..poses.len() {
        pk.min_lon_accel = pk.min_lon_accel.min(a_lon[i]);
        pk.max_lon_accel = pk.max_lon_accel.max(a_lon[i]);
        pk.lat_accel = pk.lat_accel.max((v_lon[i] * yaw_rate[i]).abs());
        pk.yaw_rate = pk.yaw_rate.max(yaw_rate[i].abs());
        pk.yaw_accel = pk.yaw_accel.max(yaw_accel[i].abs());
        pk.lon_jerk = pk.lon_jerk.max(j_lon[i].abs());
        pk.jerk = pk.jerk.max(jx[i].hypot(jy[i]));
    }
    pk
}

/// Arc length of the point of polyline `line` nearest to (x, y).
fn progress_along(line: &[(f64, f64)], x: f64, y: f64) -> f64 {
    let (mut best, mut best_s, mut s) = (f64::INFINITY, 0.0, 0.0);
    for w in line.windows(2) {
        let ((ax, ay), (bx, by)) = (w[0], w[1]);
        let (dx, dy) = (bx - ax, by - ay);
        let len = dx.hypot(dy);
        let u = if len > 0.0 { (((x - ax) * dx + (y - ay) * dy) / (len * len)).clamp(0.0, 1.0) } else { 0.0 };
        let (px, py) = (ax + u * dx, ay + u * dy);
        let d = (x - px).hypot(y - py);
        if d < best {
            (best, best_s) = (d, s + u * len);
        }
        s += len;
    }
    best_s
}

/// Score one run.
pub fn score(t: &Trace, th: &Thresholds) -> Scores {
    let t0 = t.history.last().expect("history up to t0");
    let ego_at = |f: &Frame| t.ego_dims.footprint(&f.ego);
    let e0 = ego_at(t0);
    let ignored: Vec<bool> =
        t0.agents.iter().zip(t.agents).map(|((p, _, _), a)| e0.overlaps(&agent_box(a, p))).collect();
    // Collisions: the first overlap with each agent.
    let mut hit = vec![false; t.agents.len()];
    let mut collisions = Vec::new();
    let mut offroad_steps = 0;
    let mut ttc_step = None;
    let mut red_light_step = None;
    let n_ttc = (th.ttc_s / DT).round() as usize;
    for (k, f) in t.frames.iter().enumerate() {
        let ego = ego_at(f);
        let mut touching = vec![false; t.agents.len()];
        for (i, (p, _, _)) in f.agents.iter().enumerate() {
            if ignored[i] || !ego.overlaps(&agent_box(&t.agents[i], p)) {
                continue;
            }
            touching[i] = true;
            if !hit[i] {
                hit[i] = true;
                let (kind, at_fault) = classify(t, k, i, &ego);
                collisions.push(Collision {
                    step: k + 1,
                    agent: i,
                    party: Party::of(t.agents[i].class),
                    kind,
                    at_fault,
                });
            }
        }
        if !t.road.area.covers_box(&ego) {
            offroad_steps += 1;
        }
        let prev = if k == 0 { t0 } else { &t.frames[k - 1] };
        // TTC: constant-velocity extrapolation of everyone, agents ahead of the rear axle only.
        if ttc_step.is_none() && f.ego_v.abs() >= STOPPED {
            let (evx, evy) = ((f.ego.x - prev.ego.x) / DT, (f.ego.y - prev.ego.y) / DT);
            'ttc: for j in 1..=n_ttc {
                let tau = j as f64 * DT;
                let e = Pose2::new(f.ego.x + evx * tau, f.ego.y + evy * tau, f.ego.yaw);
                let eb = t.ego_dims.footprint(&e);
                for (i, (p, vx, vy)) in f.agents.iter().enumerate() {
                    if ignored[i] || touching[i] || f.ego.to_local(p.x, p.y).0 < 0.0 {
                        continue;
                    }
                    let q = Pose2::new(p.x + vx * tau, p.y + vy * tau, p.yaw);
                    if eb.overlaps(&agent_box(&t.agents[i], &q)) {
                        ttc_step = Some(k + 1);
                        break 'ttc;
                    }
                }
            }
        }
        if red_light_step.is_none() {
            let front = t.ego_dims.front();
            for sl in t.road.stop_lines.iter().filter(|sl| sl.path == t.ego_path) {
                let crossed = prev.ego_s + front < sl.s && f.ego_s + front >= sl.s;
                if crossed && t.road.light_state(sl.group, f.t) == LightState::Red {
                    red_light_step = Some(k + 1);
                }
            }
        }
    }
    let nc = collisions
        .iter()
        .filter(|c| c.at_fault)
        .map(|c| if c.party == Party::Static { 0.5 } else { 0.0 })
        .fold(1.0, f64::min);
    let dac = if offroad_steps == 0 { 1.0 } else { 0.0 };
    let tlc = if red_light_step.is_none() { 1.0 } else { 0.0 };
    let ttc = if ttc_step.is_none() { 1.0 } else { 0.0 };
    let mut route = vec![(t0.ego.x, t0.ego.y)];
    route.extend(t.reference.iter().map(|f| (f.ego.x, f.ego.y)));
    let expert_progress_m: f64 = route.windows(2).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum();
    let last = t.frames.last().map_or(t0.ego, |f| f.ego);
    let progress_m = progress_along(&route, last.x, last.y);
    let ep = if expert_progress_m < th.min_progress_m {
        1.0
    } else {
        (progress_m / expert_progress_m).clamp(0.0, 1.0)
    };
    let mut poses: Vec<Pose2> = t.history.iter().map(|f| f.ego).collect();
    poses.extend(t.frames.iter().map(|f| f.ego));
    let comfort_peaks = comfort_peaks(&poses, t.history.len());
    let comfort = if comfort_peaks.within(&COMFORT) { 1.0 } else { 0.0 };
    let ade_to_expert = crate::geometry::ade(
        &t.frames.iter().map(|f| f.ego).collect::<Vec<_>>(),
        &t.reference.iter().map(|f| f.ego).collect::<Vec<_>>(),
    );
    Scores {
        nc,
        dac,
        tlc,
        ep,
        ttc,
        comfort,
        score: nc * dac * tlc * (5.0 * ep + 5.0 * ttc + 2.0 * comfort) / 12.0,
        collisions,
        offroad_steps,
        red_light_step,
        ttc_step,
        comfort_peaks,
        progress_m,
        expert_progress_m,
        ade_to_expert,
    }
}

/// Means over a set of clips; rates in %.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Summary {
    pub clips: usize,
    /// Mean combined score (0–1) and mean sub-scores.
    pub score: f64,
    pub nc: f64,
    pub dac: f64,
    pub tlc: f64,
    pub ep: f64,
    pub ttc: f64,
    pub comfort: f64,
    /// Clips with an at-fault collision, in all and by party (%).
    pub at_fault_collision: f64,
    pub at_fault_vehicle: f64,
    pub at_fault_vru: f64,
    pub at_fault_static: f64,
    /// Clips with any collision, at fault or not (%).
    pub any_collision: f64,
    /// Clips that leave the drivable area / run a red light / violate TTC / comfort (%).
    pub offroad: f64,
    pub red_light: f64,
    pub ttc_violation: f64,
    pub uncomfortable: f64,
    /// Mean distance to the expert's closed-loop positions (m).
    pub ade_to_expert: f64,
}

impl Summary {
    pub fn of<'a>(rows: impl IntoIterator<Item = &'a Scores>) -> Summary {
        let rows: Vec<&Scores> = rows.into_iter().collect();
        let n = rows.len().max(1) as f64;
        let mean = |f: &dyn Fn(&Scores) -> f64| rows.iter().map(|r| f(r)).sum::<f64>() / n;
        let pct = |f: &dyn Fn(&Scores) -> bool| 100.0 * rows.iter().filter(|r| f(r)).count() as f64 / n;
        let fault = |r: &Scores, p: Option<Party>| {
            r.collisions.iter().any(|c| c.at_fault && p.is_none_or(|p| c.party == p))
        };
        Summary {
            clips: rows.len(),
            score: mean(&|r| r.score),
            nc: mean(&|r| r.nc),
            dac: mean(&|r| r.dac),
            tlc: mean(&|r| r.tlc),
            ep: mean(&|r| r.ep),
            ttc: mean(&|r| r.ttc),
            comfort: mean(&|r| r.comfort),
            at_fault_collision: pct(&|r| fault(r, None)),
            at_fault_vehicle: pct(&|r| fault(r, Some(Party::Vehicle))),
            at_fault_vru: pct(&|r| fault(r, Some(Party::Vru))),
            at_fault_static: pct(&|r| fault(r, Some(Party::Static))),
            any_collision: pct(&|r| !r.collisions.is_empty()),
            offroad: pct(&|r| r.offroad_steps > 0),
            red_light: pct(&|r| r.red_light_step.is_some()),
            ttc_violation: pct(&|r| r.ttc_step.is_some()),
            uncomfortable: pct(&|r| r.comfort < 1.0),
            ade_to_expert: mean(&|r| r.ade_to_expert),
        }
    }
}

/// Scenario names in the paper's Table-2 order, for per-scenario summaries.
pub fn scenario_order() -> impl Iterator<Item = &'static str> {
    Scenario::ALL.iter().map(|s| s.name())
}
