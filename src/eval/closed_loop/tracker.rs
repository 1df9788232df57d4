//! How the ego follows a plan: its rear axle is put on the plan's 10 Hz poses directly (no
//! controller), linearly interpolated between them at the world's `sim_hz`. The world keeps the
//! ego in its road frame (arc length `s`, lateral offset `d` along its path, as the expert), so
//! each target position is inverted to (s, d) and the speeds follow from the motion: `v` along the
//! path, `d_vel` across it, `a` over each 0.1 s step (what the history's accel feature records).
//! The ego's yaw is then the path heading plus the slip of that motion, as the expert's is: a
//! plan's own yaw, and any turn on the spot, is not followed. Others see the ego as they see the
//! expert ([`Ego::obs`]); its lateral target (the expert's lane intention, what a blinker shows) is
//! where the plan is two seconds ahead.
use crate::data::clip::DT;
use crate::geometry::Pose2;
use crate::world::ego::{Ego, Plan as EgoPlan};
use crate::world::road::Road;

/// Where the plan says the ego's lane intention is (s from the plan's start).
pub const INTENT_HORIZON_S: f64 = 2.0;

/// (s, d) on `path` of world point (x, y), starting from the projection near `s_hint` and refined
/// by Newton steps on `Path::pose` (the projection alone is off near vertices, where poses blend
/// headings). Returns (s, d, residual in m).
pub fn invert(road: &Road, path: usize, x: f64, y: f64, s_hint: f64) -> (f64, f64, f64) {
    let p = &road.paths[path];
    let (mut s, mut d) = p.project_near(x, y, s_hint, 40.0);
    for _ in 0..12 {
        let q = p.pose(s, d);
        let (ex, ey) = (x - q.x, y - q.y);
        if ex.hypot(ey) < 1e-10 {
            break;
        }
        let (sh, ch) = q.yaw.sin_cos();
        let k = p.curvature(s);
        s += (ex * ch + ey * sh) / (1.0 - k * d).max(0.5);
        d += -ex * sh + ey * ch;
    }
    let q = p.pose(s, d);
    (s, d, (x - q.x).hypot(y - q.y))
}

/// The ego between two replans.
pub struct Tracker {
    /// Speed along the path over the previous 0.1 s step.
    v_prev: f64,
    /// Largest distance between a target position and where the road frame put the ego (m).
    pub max_residual: f64,
}

impl Tracker {
    pub fn new(ego: &Ego) -> Self {
        Tracker { v_prev: ego.v, max_residual: 0.0 }
    }

    /// A new plan (poses in the frame of `now`, the ego's pose): set the lane intention others see.
    pub fn replan(&mut self, ego: &mut Ego, road: &Road, now: &Pose2, plan: &[Pose2]) {
        let i = ((INTENT_HORIZON_S / DT).round() as usize).min(plan.len()) - 1;
        let (x, y) = now.to_world(plan[i].x, plan[i].y);
        let (_, d, _) = invert(road, ego.path, x, y, ego.s);
        ego.lane_d = d;
        ego.nudge = 0.0;
        ego.plan = EgoPlan::Keep;
    }

    /// Move the ego to world point (x, y) over one simulation step of `dt`. `a` is the
    /// acceleration of the 0.1 s step this sub-step belongs to, set by [`Tracker::step_speed`].
    pub fn place(&mut self, ego: &mut Ego, road: &Road, x: f64, y: f64, dt: f64, a: f64) {
        let (s, d, r) = invert(road, ego.path, x, y, ego.s);
        self.max_residual = self.max_residual.max(r);
        let k = road.paths[ego.path].curvature(ego.s);
        ego.v = (s - ego.s) * (1.0 - k * ego.d).max(0.5) / dt;
        ego.d_vel = (d - ego.d) / dt;
        ego.a = a;
        ego.s = s;
        ego.d = d;
    }

    /// The acceleration over a 0.1 s step from `from` to `to` (world points), given the path speed
    /// of the step before; remembers this step's speed.
    pub fn step_speed(&mut self, ego: &Ego, road: &Road, from: (f64, f64), to: (f64, f64)) -> f64 {
        let (s0, d0, _) = invert(road, ego.path, from.0, from.1, ego.s);
        let (s1, _, _) = invert(road, ego.path, to.0, to.1, ego.s);
        let k = road.paths[ego.path].curvature(s0);
        let v = (s1 - s0) * (1.0 - k * d0).max(0.5) / DT;
        let a = (v - self.v_prev) / DT;
        self.v_prev = v;
        a
    }
}
