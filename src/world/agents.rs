//! Traffic participants: IDM car-following, lane changes (a MOBIL-style safety criterion),
//! scripted cut-ins and braking leads, parked obstacles, and crossing pedestrians and cyclists.
//! Perception is shared with the ego ([`leaders`]): everything ahead whose present or predicted
//! footprint enters one's corridor becomes a (possibly virtual) leader for IDM.

use crate::data::AgentClass;
use crate::geometry::{OrientedBox, Pose2};
use crate::world::road::Road;
use crate::world::scene::LightState;

/// Intelligent Driver Model parameters.
#[derive(Debug, Clone, Copy)]
pub struct Idm {
    /// Desired speed (m/s).
    pub v0: f64,
    /// Time headway (s).
    pub headway: f64,
    pub a_max: f64,
    /// Comfortable deceleration (positive).
    pub b_comf: f64,
    /// Jam distance (m).
    pub s0: f64,
}

/// Hardest deceleration anything in the world applies (m/s²).
pub const MAX_BRAKE: f64 = 8.0;

impl Idm {
    pub fn free(&self, v: f64, v0: f64) -> f64 {
        if v0 <= 0.05 {
            return -self.b_comf * (v / 1.0).min(1.0) * 2.0;
        }
        self.a_max * (1.0 - (v / v0).powi(4))
    }

    /// IDM acceleration behind one leader at bumper gap `gap` moving at `v_lead`.
    pub fn follow(&self, v: f64, v0: f64, gap: f64, v_lead: f64) -> f64 {
        let s_star = self.s0
            + (v * self.headway + v * (v - v_lead) / (2.0 * (self.a_max * self.b_comf).sqrt())).max(0.0);
        let g = gap.max(0.1);
        self.free(v, v0) - self.a_max * (s_star / g).powi(2)
    }
}

impl Idm {
    /// Acceleration behind every leader (the most restrictive wins). Behind a standing leader
    /// IDM alone creeps up asymptotically; a kinematic stopping term makes the stop happen, at
    /// the jam distance `s0` (`line_s0` for stop lines and lane ends).
    pub fn accel(&self, v: f64, v0: f64, leaders: &[Leader], line_s0: f64) -> f64 {
        let mut a = self.free(v, v0);
        for l in leaders {
            let s0 = if l.who.is_none() { line_s0 } else { self.s0 };
            let idm = Idm { s0, ..*self };
            a = a.min(idm.follow(v, v0, l.gap, l.v));
            // Where the leader will stand: now, or after braking at its current deceleration.
            let stand = if l.v < 0.3 {
                Some(l.gap)
            } else if l.a < -1.0 {
                Some(l.gap + l.v * l.v / (2.0 * -l.a))
            } else {
                None
            };
            if let Some(stand) = stand {
                let room = stand - s0;
                if room <= 0.2 {
                    a = a.min(-MAX_BRAKE);
                } else {
                    let need = v * v / (2.0 * room);
                    if need > 0.3 {
                        a = a.min(-need);
                    }
                    // The last metres at walking pace: finish the stop rather than creep.
                    if v < 3.0 && room < 8.0 {
                        a = a.min(-need.max(1.0).min(MAX_BRAKE));
                    }
                }
            }
        }
        a
    }
}

/// What everyone can see of one participant at one instant.
#[derive(Debug, Clone, Copy)]
pub struct Obs {
    pub bx: OrientedBox,
    pub vx: f64,
    pub vy: f64,
    /// (path, s, d, lateral velocity, lateral target) when it moves along a road path.
    pub on_path: Option<(usize, f64, f64, f64, f64)>,
    pub class: AgentClass,
    pub moving: bool,
    /// Longitudinal acceleration.
    pub a: f64,
}

/// A (possibly virtual) obstacle ahead: bumper gap and its speed along one's path.
#[derive(Debug, Clone, Copy)]
pub struct Leader {
    pub gap: f64,
    pub v: f64,
    /// Its longitudinal acceleration (0 when unknown or virtual).
    pub a: f64,
    /// Index into the snapshot, or `None` for stop lines and lane ends.
    pub who: Option<usize>,
}

/// Who is looking: a road user on `path` at (s, d_eval).
#[derive(Debug, Clone, Copy)]
pub struct Viewer {
    pub index: usize,
    pub path: usize,
    pub s: f64,
    /// Lateral position used for the corridor (where one will be, not only where one is).
    pub d: f64,
    pub v: f64,
    /// Reference point to front bumper / to rear bumper along the path.
    pub front: f64,
    pub rear: f64,
    pub half_width: f64,
    /// Prediction horizon (s) for crossing conflicts; cut-ins are anticipated over `cutin_horizon`.
    pub horizon: f64,
    pub cutin_horizon: f64,
    pub margin: f64,
}

/// Another participant in a viewer's path frame.
#[derive(Debug, Clone, Copy)]
pub struct Rel {
    pub s: f64,
    pub d: f64,
    pub lat_half: f64,
    pub lon_half: f64,
    pub v_lon: f64,
}

fn extents(o: &Obs, heading: f64) -> (f64, f64) {
    let phi = o.bx.yaw - heading;
    let (s, c) = phi.sin_cos();
    let (hl, hw) = (o.bx.length / 2.0, o.bx.width / 2.0);
    ((hl * s).abs() + (hw * c).abs(), (hl * c).abs() + (hw * s).abs())
}

/// How far something at speed `v` with longitudinal acceleration `a` travels in `tau` seconds
/// (braking stops at standstill; speeding up is ignored).
fn travel(v: f64, a: f64, tau: f64) -> f64 {
    if a < -0.3 && v > 0.0 {
        let t_stop = v / -a;
        let t = tau.min(t_stop);
        v * t + 0.5 * a * t * t
    } else {
        v * tau
    }
}

/// `o` seen from path `path`, predicted `tau` seconds ahead (constant velocity, or braking to a
/// stop when it is braking).
pub fn relate(road: &Road, path: usize, o: &Obs, tau: f64, s_hint: Option<f64>) -> Rel {
    let p = &road.paths[path];
    if let Some((op, s, d, dv, dt)) = o.on_path {
        if let Some((s2, d2)) = road.transfer(op, path, s, d) {
            let sign = if op == path { 1.0 } else { -1.0 };
            let h = p.heading(s2);
            let (lat_half, lon_half) = extents(o, h);
            let v_lon = o.vx * h.cos() + o.vy * h.sin();
            // Lateral motion stops at the target lane.
            let dd = (dv * tau).clamp(-(dt - d).abs(), (dt - d).abs());
            let ds = travel(v_lon.abs(), o.a, tau) * v_lon.signum();
            return Rel { s: s2 + ds, d: d2 + sign * dd, lat_half, lon_half, v_lon };
        }
    }
    let speed = o.vx.hypot(o.vy);
    let k = if speed > 1e-6 { travel(speed, o.a, tau) / speed } else { 0.0 };
    let (x, y) = (o.bx.cx + o.vx * k, o.bx.cy + o.vy * k);
    let (s, d) = match s_hint {
        Some(h) => p.project_near(x, y, h, 15.0 + o.vx.hypot(o.vy) * 0.6),
        None => p.project(x, y),
    };
    let h = p.heading(s);
    let (lat_half, lon_half) = extents(o, h);
    Rel { s, d, lat_half, lon_half, v_lon: o.vx * h.cos() + o.vy * h.sin() }
}

/// Leaders of `me` among `snap`, appended to `out`.
pub fn leaders(road: &Road, me: &Viewer, snap: &[Obs], out: &mut Vec<Leader>) {
    let my_pose = road.paths[me.path].pose(me.s, 0.0);
    for (j, o) in snap.iter().enumerate() {
        if j == me.index {
            continue;
        }
        let (dx, dy) = (o.bx.cx - my_pose.x, o.bx.cy - my_pose.y);
        let dist = dx.hypot(dy);
        if dist > 90.0 || (dist > 12.0 && dx * my_pose.yaw.cos() + dy * my_pose.yaw.sin() < 0.0) {
            continue;
        }
        let r0 = relate(road, me.path, o, 0.0, None);
        let overlap = |r: &Rel| (r.d - me.d).abs() < r.lat_half + me.half_width + me.margin;
        let ahead = |r: &Rel| r.s + r.lon_half > me.s + me.front - 0.5;
        if r0.s - r0.lon_half > me.s + 150.0 || r0.s + r0.lon_half < me.s - me.rear {
            continue;
        }
        if overlap(&r0) {
            if ahead(&r0) {
                out.push(Leader {
                    gap: r0.s - r0.lon_half - me.s - me.front,
                    v: r0.v_lon.max(0.0),
                    a: o.a,
                    who: Some(j),
                });
            }
            continue;
        }
        if !o.moving {
            continue;
        }
        let along = r0.v_lon > 2.0 && r0.v_lon > 0.3 * me.v;
        let horizon = if along { me.cutin_horizon } else { me.horizon };
        let mut tau = 0.5;
        while tau <= horizon + 1e-9 {
            let r = relate(road, me.path, o, tau, Some(r0.s + r0.v_lon * tau));
            if overlap(&r) && ahead(&r) {
                if along {
                    let gap = r0.s - r0.lon_half - me.s - me.front;
                    if gap > -1.0 {
                        out.push(Leader { gap, v: r0.v_lon.max(0.0), a: o.a, who: Some(j) });
                    }
                } else {
                    let gap = r.s - r.lon_half - me.s - me.front;
                    let clear = (gap + me.front + me.rear + 2.0 * r.lon_half + 3.0) / me.v.max(1.0);
                    if gap > 0.0 && clear > tau - 0.7 {
                        out.push(Leader { gap, v: 0.0, a: 0.0, who: Some(j) });
                    }
                }
                break;
            }
            tau += 0.5;
        }
    }
}

/// A stop line on `path` ahead of `me` whose light says stop.
pub fn signal_leader(road: &Road, me: &Viewer, t: f64, b_stop: f64) -> Option<Leader> {
    for sl in road.stop_lines.iter().filter(|sl| sl.path == me.path) {
        let gap = sl.s - me.s - me.front;
        if gap < -0.5 || gap > 120.0 {
            continue;
        }
        let stop = match road.light_state(sl.group, t) {
            LightState::Green => false,
            LightState::Red => true,
            // Stop on yellow when it can be done comfortably; otherwise clear the junction.
            LightState::Yellow => gap > me.v * me.v / (2.0 * b_stop),
        };
        if stop {
            return Some(Leader { gap: gap.max(0.0), v: 0.0, a: 0.0, who: None });
        }
    }
    None
}

/// The highest speed that lets one brake at `b` to each upcoming curve's comfortable speed.
pub fn curve_speed(road: &Road, path: usize, s: f64, v0: f64, a_lat: f64, b: f64) -> f64 {
    let p = &road.paths[path];
    let look = v0 * v0 / (2.0 * b) + 10.0;
    let mut best = v0;
    let mut ds = 0.0;
    while ds <= look {
        let k = p.curvature(s + ds).abs();
        if k > 1e-4 {
            let vc = (a_lat / k).sqrt();
            best = best.min((vc * vc + 2.0 * b * ds).sqrt());
        }
        ds += 2.0;
    }
    best
}

/// Is the lane at offset `d_to` free enough to move into? (MOBIL safety: nobody ahead too close,
/// the new follower need not brake harder than `b_safe`.)
pub fn lane_free(road: &Road, me: &Viewer, d_to: f64, snap: &[Obs], b_safe: f64) -> bool {
    for (j, o) in snap.iter().enumerate() {
        if j == me.index {
            continue;
        }
        let my = road.paths[me.path].pose(me.s, 0.0);
        if (o.bx.cx - my.x).hypot(o.bx.cy - my.y) > 100.0 {
            continue;
        }
        let r = relate(road, me.path, o, 0.0, None);
        if (r.d - d_to).abs() >= r.lat_half + me.half_width + 0.4 {
            continue;
        }
        let front_gap = r.s - r.lon_half - (me.s + me.front);
        let back_gap = (me.s - me.rear) - (r.s + r.lon_half);
        if front_gap > -0.5 {
            if front_gap < (3.0 + 0.6 * me.v).max(6.0) || (r.v_lon < me.v - 3.0 && front_gap < 2.5 * me.v) {
                return false;
            }
        } else if back_gap > -0.5 {
            let closing = (r.v_lon - me.v).max(0.0);
            let needed = 4.0 + 0.5 * r.v_lon + closing * closing / (2.0 * b_safe);
            if back_gap < needed {
                return false;
            }
        } else {
            return false; // alongside
        }
    }
    true
}

/// Scripted events of a vehicle.
#[derive(Debug, Clone, Copy, Default)]
pub struct Script {
    /// From time t, aim for speed v_end braking at `decel`.
    pub brake: Option<(f64, f64, f64)>,
    /// At time t, move laterally to offset d (a cut-in or leaving the lane), regardless of gaps.
    pub shift: Option<(f64, f64)>,
    /// Desired-speed oscillation (amplitude, period, phase).
    pub wave: Option<(f64, f64, f64)>,
}

/// A vehicle (car, truck, cyclist riding with traffic, or a parked obstacle).
#[derive(Debug, Clone)]
pub struct Vehicle {
    pub path: usize,
    pub s: f64,
    pub d: f64,
    pub d_vel: f64,
    pub d_target: f64,
    pub v: f64,
    pub a: f64,
    pub idm: Idm,
    pub lat_omega: f64,
    pub script: Script,
    pub parked: bool,
    /// May change lanes on its own when blocked.
    pub mobil: bool,
    pub last_lane_change: f64,
}

/// A pedestrian or cyclist crossing along a straight line, starting at `start_t`.
#[derive(Debug, Clone)]
pub struct Walker {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub speed: f64,
    pub start_t: f64,
    pub remaining: f64,
}

#[derive(Debug, Clone)]
pub enum Motion {
    Vehicle(Vehicle),
    Walker(Walker),
}

#[derive(Debug, Clone)]
pub struct Agent {
    pub class: AgentClass,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub color: [u8; 3],
    pub motion: Motion,
}

impl Agent {
    pub fn pose(&self, road: &Road) -> Pose2 {
        match &self.motion {
            Motion::Vehicle(v) => {
                let p = road.paths[v.path].pose(v.s, v.d);
                let slip = v.d_vel.atan2(v.v.max(0.5));
                Pose2::new(p.x, p.y, p.yaw + if v.v > 0.05 { slip } else { 0.0 })
            }
            Motion::Walker(w) => Pose2::new(w.x, w.y, w.heading),
        }
    }

    pub fn obs(&self, road: &Road, t: f64) -> Obs {
        let p = self.pose(road);
        let bx = OrientedBox { cx: p.x, cy: p.y, yaw: p.yaw, length: self.length, width: self.width };
        match &self.motion {
            Motion::Vehicle(v) => {
                let h = road.paths[v.path].heading(v.s);
                let (vx, vy) = (v.v * h.cos() - v.d_vel * h.sin(), v.v * h.sin() + v.d_vel * h.cos());
                Obs {
                    bx,
                    vx,
                    vy,
                    on_path: Some((v.path, v.s, v.d, v.d_vel, v.d_target)),
                    class: self.class,
                    moving: !v.parked,
                    a: v.a,
                }
            }
            Motion::Walker(w) => {
                let sp = if t >= w.start_t && w.remaining > 0.0 { w.speed } else { 0.0 };
                Obs {
                    bx,
                    vx: sp * w.heading.cos(),
                    vy: sp * w.heading.sin(),
                    on_path: None,
                    class: self.class,
                    moving: sp > 0.0,
                    a: 0.0,
                }
            }
        }
    }

    /// Advance by `dt` given everyone's state at time `t`.
    pub fn step(&mut self, index: usize, road: &Road, snap: &[Obs], t: f64, dt: f64, buf: &mut Vec<Leader>) {
        let (length, width) = (self.length, self.width);
        match &mut self.motion {
            Motion::Walker(w) => {
                if t >= w.start_t && w.remaining > 0.0 {
                    let step = (w.speed * dt).min(w.remaining);
                    w.x += step * w.heading.cos();
                    w.y += step * w.heading.sin();
                    w.remaining -= step;
                }
            }
            Motion::Vehicle(v) => {
                if v.parked {
                    return;
                }
                let lane_w = road.lane_width;
                if let Some((ts, d_to)) = v.script.shift {
                    if t >= ts {
                        v.d_target = d_to;
                        v.script.shift = None;
                        v.last_lane_change = t;
                    }
                }
                let me = Viewer {
                    index,
                    path: v.path,
                    s: v.s,
                    d: v.d + (v.d_target - v.d) * 0.5,
                    v: v.v,
                    front: length / 2.0,
                    rear: length / 2.0,
                    half_width: width / 2.0,
                    horizon: 2.0,
                    cutin_horizon: 1.0,
                    margin: 0.25,
                };
                let mut v0 = v.idm.v0;
                if let Some((amp, period, phase)) = v.script.wave {
                    v0 = (v0 + amp * (std::f64::consts::TAU * t / period + phase).sin()).max(1.0);
                }
                let mut brake_cmd = f64::INFINITY;
                if let Some((tb, decel, v_end)) = v.script.brake {
                    if t >= tb {
                        v0 = v0.min(v_end);
                        brake_cmd = if v.v > v_end + 0.05 {
                            -decel
                        } else if v_end < 0.1 {
                            -decel
                        } else {
                            0.0
                        };
                    }
                }
                v0 = v0.min(curve_speed(road, v.path, v.s, v0, 2.0, 2.0));
                buf.clear();
                leaders(road, &me, snap, buf);
                if let Some(l) = signal_leader(road, &me, t, 3.0) {
                    buf.push(l);
                }
                let mut a = v.idm.accel(v.v, v0, buf, 1.0);
                let blocked_by_slow = buf.iter().any(|l| l.who.is_some() && l.gap < 35.0 && l.v < 0.6 * v0);
                a = a.min(brake_cmd).clamp(-MAX_BRAKE, v.idm.a_max);
                // Lane change when stuck behind something slow (and only into a free lane).
                if v.mobil
                    && blocked_by_slow
                    && t - v.last_lane_change > 6.0
                    && (v.d - v.d_target).abs() < 0.2
                {
                    let cur = v.d_target;
                    let mut options: Vec<f64> = road.lanes[v.path]
                        .iter()
                        .copied()
                        .filter(|&d| ((d - cur).abs() - lane_w).abs() < 0.3)
                        .collect();
                    options.sort_by(|a, b| b.partial_cmp(a).expect("finite"));
                    for d in options {
                        if lane_free(road, &me, d, snap, 2.0) {
                            v.d_target = d;
                            v.last_lane_change = t;
                            break;
                        }
                    }
                }
                lateral_step(&mut v.d, &mut v.d_vel, v.d_target, v.lat_omega, v.v, dt);
                v.a = a;
                v.v = (v.v + a * dt).max(0.0);
                let k = road.paths[v.path].curvature(v.s);
                v.s += v.v * dt / (1.0 - k * v.d).max(0.5);
            }
        }
    }
}

/// Critically damped lateral tracking of `target`; lateral speed bounded by forward speed so the
/// heading stays plausible.
pub fn lateral_step(d: &mut f64, d_vel: &mut f64, target: f64, omega: f64, v: f64, dt: f64) {
    let acc = omega * omega * (target - *d) - 2.0 * omega * *d_vel;
    let lim = (0.3 * v).min(1.6);
    *d_vel = (*d_vel + acc * dt).clamp(-lim, lim);
    *d += *d_vel * dt;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_equilibrium_and_braking() {
        let idm = Idm { v0: 15.0, headway: 1.5, a_max: 1.5, b_comf: 2.0, s0: 2.0 };
        assert!((idm.free(15.0, 15.0)).abs() < 1e-12);
        assert!(idm.free(5.0, 15.0) > 1.4);
        // Far leader at the same speed: nearly free; close leader: brake.
        assert!(idm.follow(10.0, 15.0, 200.0, 10.0) > 0.9);
        assert!(idm.follow(10.0, 15.0, 5.0, 0.0) < -5.0);
    }

    #[test]
    fn lateral_step_settles_without_overshoot() {
        let (mut d, mut dv) = (0.0, 0.0);
        let mut max = 0.0f64;
        for _ in 0..400 {
            lateral_step(&mut d, &mut dv, 3.5, 1.5, 15.0, 0.05);
            max = max.max(d);
        }
        assert!((d - 3.5).abs() < 0.01 && max < 3.55, "d {d} max {max}");
    }
}
