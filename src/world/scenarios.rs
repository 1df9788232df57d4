//! Scenario scripts for the 15 categories of the paper's Table 2. Each builds a road, background
//! traffic, the scripted participants whose interaction defines the category, and the expert ego,
//! placed so that the decisive event falls inside the 6.4 s future window. Each also writes a
//! templated rationale; `{gap}` (distance from the ego's front bumper to the key participant at
//! t0) and `{stop}` (to the stop line) are filled in from the simulation.

use rand::Rng as _;

use crate::config::Config;
use crate::data::{AgentClass, Scenario};
use crate::rng::Rng;
use crate::world::agents::{Agent, Idm, Motion, Script, Vehicle, Walker};
use crate::world::ego::{DriverStyle, Ego, Plan};
use crate::world::road::{Movement, Road, Signal};
use crate::world::sim::World;

/// A ready-to-run scenario.
pub struct Setup {
    pub world: World,
    /// Index (into `world.agents`) of the participant the rationale talks about.
    pub key: Option<usize>,
    pub rationale: String,
}

const PALETTE: [[u8; 3]; 10] = [
    [200, 30, 30],
    [30, 60, 170],
    [240, 240, 240],
    [25, 25, 25],
    [150, 150, 155],
    [20, 110, 60],
    [220, 160, 30],
    [110, 40, 120],
    [90, 60, 40],
    [40, 150, 190],
];

fn color(rng: &mut Rng) -> [u8; 3] {
    PALETTE[rng.random_range(0..PALETTE.len())]
}

fn agent_idm(rng: &mut Rng, v0: f64) -> Idm {
    Idm {
        v0,
        headway: rng.random_range(1.0..1.8),
        a_max: rng.random_range(1.0..2.0),
        b_comf: rng.random_range(1.5..2.5),
        s0: rng.random_range(1.5..3.0),
    }
}

/// A car (10 % trucks when `allow_truck`) on `path` at (s, d), speed v and desired speed v0.
fn vehicle(rng: &mut Rng, path: usize, s: f64, d: f64, v: f64, v0: f64, allow_truck: bool) -> Agent {
    let truck = allow_truck && rng.random_bool(0.1);
    let (class, length, width, height) = if truck {
        (AgentClass::Truck, rng.random_range(8.0..11.0), 2.5, 3.3)
    } else {
        (
            AgentClass::Vehicle,
            rng.random_range(4.2..5.0),
            rng.random_range(1.75..2.0),
            rng.random_range(1.4..1.8),
        )
    };
    let color = color(rng);
    Agent {
        class,
        length,
        width,
        height,
        color,
        motion: Motion::Vehicle(Vehicle {
            path,
            s,
            d,
            d_vel: 0.0,
            d_target: d,
            v,
            a: 0.0,
            idm: agent_idm(rng, v0),
            lat_omega: rng.random_range(0.9..1.4),
            script: Script::default(),
            parked: false,
            mobil: true,
            last_lane_change: -10.0,
        }),
    }
}

/// A parked car (class Static) on `path` at (s, d).
fn parked(rng: &mut Rng, path: usize, s: f64, d: f64) -> Agent {
    let (length, width, height) = (rng.random_range(4.3..4.9), 1.9, 1.5);
    let color = color(rng);
    let mut a = vehicle(rng, path, s, d, 0.0, 0.0, false);
    a.class = AgentClass::Static;
    a.length = length;
    a.width = width;
    a.height = height;
    a.color = color;
    if let Motion::Vehicle(v) = &mut a.motion {
        v.parked = true;
        v.mobil = false;
    }
    a
}

fn walker(rng: &mut Rng, from: (f64, f64), to: (f64, f64), speed: f64, start_t: f64, cyclist: bool) -> Agent {
    let (dx, dy) = (to.0 - from.0, to.1 - from.1);
    let heading = dy.atan2(dx);
    let (class, length, width, height) = if cyclist {
        (AgentClass::Cyclist, 1.8, 0.65, 1.7)
    } else {
        (AgentClass::Pedestrian, 0.55, 0.55, rng.random_range(1.55..1.9))
    };
    Agent {
        class,
        length,
        width,
        height,
        color: color(rng),
        motion: Motion::Walker(Walker {
            x: from.0,
            y: from.1,
            heading,
            speed,
            start_t,
            remaining: dx.hypot(dy),
        }),
    }
}

fn vehicle_mut(a: &mut Agent) -> &mut Vehicle {
    match &mut a.motion {
        Motion::Vehicle(v) => v,
        Motion::Walker(_) => unreachable!("scripted agents are vehicles"),
    }
}

/// A region (path, lane offset, s range at t0) kept free of background traffic.
#[derive(Clone, Copy)]
struct Keep {
    d: f64,
    s0: f64,
    s1: f64,
}

struct Ctx<'a> {
    rng: &'a mut Rng,
    cfg: &'a Config,
    /// Simulation time of t0.
    t0: f64,
    agents: Vec<Agent>,
    keep: Vec<Keep>,
}

impl Ctx<'_> {
    fn style(&mut self) -> DriverStyle {
        DriverStyle::sample(self.rng)
    }

    fn push(&mut self, a: Agent) -> usize {
        self.agents.push(a);
        self.agents.len() - 1
    }

    /// Position at t = 0 of something that should be at `s_t0` at t0 moving at `v`.
    fn back(&self, s_t0: f64, v: f64) -> f64 {
        s_t0 - v * self.t0
    }

    /// Is (s, d) on `path` inside a kept region? Regions are relative to path 0's origin.
    fn kept(&self, road: &Road, path: usize, d: f64, s: f64) -> bool {
        let Some((s0, d0)) = road.transfer(path, 0, s, d) else { return false };
        let x = s0 - road.origin;
        self.keep.iter().any(|k| (d0 - k.d).abs() < 0.5 && x > k.s0 && x < k.s1)
    }

    /// Background traffic on the lanes of `paths` (path 0 and its twin) around relative
    /// position `x_center` at t0.
    fn traffic(&mut self, road: &Road, paths: &[usize], x_center: f64, density: f64) {
        let limit = road.speed_limit;
        for &p in paths {
            for &d in &road.lanes[p].clone() {
                let mut x = x_center - 150.0 + self.rng.random_range(0.0..30.0);
                while x < x_center + 220.0 {
                    let v = limit * self.rng.random_range(0.75..1.0);
                    let Some((s, _)) = road.transfer(0, p, road.origin + x, -d) else { break };
                    if !self.kept(road, p, d, s) && self.rng.random_bool(density.min(1.0)) {
                        let s_start = self.back(s, v);
                        let a = vehicle(self.rng, p, s_start, d, v, v, true);
                        self.agents.push(a);
                    }
                    x += self.rng.random_range(18.0..40.0) + v * 1.2;
                }
            }
        }
    }

    /// Pedestrians strolling on the sidewalks (off the road): scenery for the cameras and tracks.
    fn sidewalk(&mut self, road: &Road, path: usize, s_center: f64, n: usize) {
        let (lo, hi) = road.band[path];
        for _ in 0..n {
            let s = road.origin + s_center + self.rng.random_range(-20.0..90.0);
            let side = if self.rng.random_bool(0.5) { hi + 2.0 } else { lo - 2.0 };
            let p = road.paths[path].pose(s, side);
            let dir = if self.rng.random_bool(0.5) { 0.0 } else { std::f64::consts::PI };
            let q = road.paths[path].pose(s + 30.0, side);
            let (from, to) = if dir == 0.0 { ((p.x, p.y), (q.x, q.y)) } else { ((q.x, q.y), (p.x, p.y)) };
            let speed = self.rng.random_range(1.0..1.5);
            let w = walker(self.rng, from, to, speed, 0.0, false);
            self.agents.push(w);
        }
    }
}

fn straight(rng: &mut Rng, nf: std::ops::RangeInclusive<usize>, nb: std::ops::RangeInclusive<usize>) -> Road {
    let nf = rng.random_range(nf);
    let nb = rng.random_range(nb);
    let w = rng.random_range(3.3..3.8);
    let limit = rng.random_range(11.0..22.0);
    Road::carriageway(nf, nb, w, limit, None)
}

fn fmt_v(v: f64) -> String {
    format!("{:.0}", v)
}

fn side_word(d_from: f64, d_to: f64) -> &'static str {
    if d_to > d_from {
        "left"
    } else {
        "right"
    }
}

fn signal_with(green: [f64; 2], tau_at_t0: f64, t0: f64) -> Signal {
    let mut s = Signal { green, yellow: 3.0, all_red: 1.5, offset: 0.0 };
    s.offset = (tau_at_t0 - t0).rem_euclid(s.cycle());
    s
}

/// Build the scenario for `scenario`, drawing every choice from `rng`.
pub fn build(scenario: Scenario, cfg: &Config, rng: &mut Rng) -> Setup {
    let t0 = cfg.world.warmup_s + 1.5;
    let mut cx = Ctx { rng, cfg, t0, agents: Vec::new(), keep: Vec::new() };
    use Scenario::*;
    let mut setup = match scenario {
        GeneralDriving => general(&mut cx),
        StopForVehicle => stop_for_vehicle(&mut cx),
        SpeedControl => speed_control(&mut cx),
        NudgeStaticObstacle => nudge_static(&mut cx),
        TrafficControlCompliance => traffic_control(&mut cx),
        VulnerableRoadUsers => vru(&mut cx),
        LeadVehicleFollowing => lead_following(&mut cx),
        IntersectionNavigation => intersection_nav(&mut cx),
        LaneKeeping => lane_keeping(&mut cx, false),
        NudgeManeuver => nudge_moving(&mut cx),
        LaneKeepingCurve => lane_keeping(&mut cx, true),
        Merging => merging(&mut cx),
        TurningManeuver => turning(&mut cx),
        CutIn => cut_in(&mut cx),
        LaneChange => lane_change(&mut cx),
    };
    setup.world.ego.blind_until = cfg.world.warmup_s;
    setup
}

/// Ego on path 0 of a carriageway in lane `lane`, at `s_t0` at t0 driving at `v`.
fn ego_on(cx: &mut Ctx, road: &Road, lane: usize, s_t0: f64, v: f64, plan: Plan) -> Ego {
    let style = cx.style();
    let d = road.lanes[0][lane];
    cx.keep.push(Keep { d, s0: s_t0 - 25.0, s1: s_t0 + 25.0 });
    Ego::new(0, cx.back(road.origin + s_t0, v), d, v, style, plan, cx.cfg.ego)
}

fn general(cx: &mut Ctx) -> Setup {
    let roll: f64 = cx.rng.random();
    if roll < 0.2 {
        return intersection_straight(cx, "proceed through the intersection on green, keep lane");
    }
    let curve = if roll < 0.4 {
        let r = cx.rng.random_range(150.0..400.0);
        let a = cx.rng.random_range(0.15..0.4) * if cx.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        Some((cx.rng.random_range(-40.0..60.0), r, a))
    } else {
        None
    };
    let nf = cx.rng.random_range(1..=3);
    let nb = cx.rng.random_range(0..=2);
    let w = cx.rng.random_range(3.3..3.8);
    let limit = cx.rng.random_range(11.0..24.0);
    let road = Road::carriageway(nf, nb, w, limit, curve);
    let lane = cx.rng.random_range(0..nf);
    let v = limit * cx.rng.random_range(0.8..1.0);
    let ego = ego_on(cx, &road, lane, 0.0, v, Plan::Keep);
    let density = cx.rng.random_range(0.3..0.8);
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, density);
    let n_side = cx.rng.random_range(0..3);
    cx.sidewalk(&road, 0, 0.0, n_side);
    let text = if curve.is_some() {
        "follow the gently curving road with traffic, keep lane".to_string()
    } else {
        format!("regular traffic, keep lane near {} m/s", fmt_v(v))
    };
    finish_ctx(cx, road, ego, None, text)
}

/// Hand the built participants over to a ready world.
fn finish_ctx(cx: &mut Ctx, road: Road, ego: Ego, key: Option<usize>, rationale: String) -> Setup {
    Setup { world: World::new(road, ego, std::mem::take(&mut cx.agents)), key, rationale }
}

fn stop_for_vehicle(cx: &mut Ctx) -> Setup {
    let mut road = straight(cx.rng, 1..=2, 0..=1);
    road.speed_limit = cx.rng.random_range(10.0..15.0);
    let nf = road.lanes[0].len();
    let lane = cx.rng.random_range(0..nf);
    let d = road.lanes[0][lane];
    let v = road.speed_limit * cx.rng.random_range(0.8..0.95);
    let mut ego = ego_on(cx, &road, lane, 0.0, v, Plan::Keep);
    ego.v = v;
    let front = cx.cfg.ego.front();
    cx.keep.push(Keep { d, s0: -30.0, s1: 150.0 });
    let key;
    let text;
    if cx.rng.random_bool(0.55) {
        // The lead brakes to a standstill shortly after t0.
        let gap = 3.0 + v * ego.style.headway + cx.rng.random_range(0.0..6.0);
        let mut lead = vehicle(cx.rng, 0, 0.0, d, v, v, false);
        let s_lead = front + gap + lead.length / 2.0;
        let tb = cx.t0 + cx.rng.random_range(-1.8..-0.2);
        let decel = cx.rng.random_range(4.0..6.0);
        let lv = vehicle_mut(&mut lead);
        lv.s = cx.back(road.origin + s_lead, v);
        lv.script.brake = Some((tb, decel, 0.0));
        lv.mobil = false;
        key = Some(cx.push(lead));
        text = "lead vehicle {gap} m ahead brakes to a stop, slow down and stop behind it".to_string();
    } else {
        // A queue of stopped cars ahead.
        // Placed so that braking from the start of the recording stops the ego 2.5–4 s after t0.
        let t_stop = 1.5 + cx.rng.random_range(2.5..4.0);
        let n = cx.rng.random_range(1..=3);
        let mut s = -1.5 * v + front + ego.style.s0 + v * t_stop / 2.0;
        let mut first = None;
        for _ in 0..n {
            let mut a = vehicle(cx.rng, 0, 0.0, d, 0.0, 0.0, true);
            let len = a.length;
            let av = vehicle_mut(&mut a);
            av.s = road.origin + s + len / 2.0;
            av.mobil = false;
            av.script.brake = Some((0.0, 3.0, 0.0));
            let id = cx.push(a);
            first.get_or_insert(id);
            s += len + cx.rng.random_range(1.5..3.0);
        }
        key = first;
        text = "stopped traffic {gap} m ahead in our lane, brake to a stop behind it".to_string();
    }
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    let density = cx.rng.random_range(0.2..0.6);
    cx.traffic(&road, &paths, 0.0, density);
    road.speed_limit = road.speed_limit.max(v);
    finish_ctx(cx, road, ego, key, text)
}

fn speed_control(cx: &mut Ctx) -> Setup {
    if cx.rng.random_bool(0.5) {
        // A sharp curve ahead: slow down before it.
        let w = cx.rng.random_range(3.3..3.8);
        let limit = cx.rng.random_range(15.0..19.0);
        let radius = cx.rng.random_range(28.0..45.0);
        let sign = if cx.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let start = cx.rng.random_range(45.0..75.0);
        let road =
            Road::carriageway(1, cx.rng.random_range(0..=1), w, limit, Some((start, radius, sign * 1.4)));
        let mut ego = ego_on(cx, &road, 0, 0.0, limit * 0.95, Plan::Keep);
        ego.style.speed_factor = ego.style.speed_factor.max(0.95);
        cx.keep.push(Keep { d: road.lanes[0][0], s0: -30.0, s1: 250.0 });
        let paths: Vec<usize> = (0..road.paths.len()).collect();
        cx.traffic(&road, &paths, 0.0, 0.3);
        let vc = (ego.style.a_lat * radius).sqrt();
        let text = format!(
            "sharp {} curve {:.0} m ahead, slow down to about {} m/s",
            if sign > 0.0 { "left" } else { "right" },
            start,
            fmt_v(vc)
        );
        return finish_ctx(cx, road, ego, None, text);
    }
    // A slow vehicle ahead leaves our lane: speed back up.
    let mut road = straight(cx.rng, 2..=3, 0..=1);
    road.speed_limit = cx.rng.random_range(14.0..22.0);
    let nf = road.lanes[0].len();
    let lane = cx.rng.random_range(0..nf);
    let d = road.lanes[0][lane];
    let to = if lane + 1 < nf { road.lanes[0][lane + 1] } else { road.lanes[0][lane - 1] };
    let v_slow = road.speed_limit * cx.rng.random_range(0.4..0.6);
    let ego = ego_on(cx, &road, lane, 0.0, v_slow, Plan::Keep);
    let front = cx.cfg.ego.front();
    let gap = 3.0 + v_slow * ego.style.headway + cx.rng.random_range(0.0..4.0);
    let mut lead = vehicle(cx.rng, 0, 0.0, d, v_slow, v_slow, false);
    let s_lead = front + gap + lead.length / 2.0;
    let ts = cx.t0 + cx.rng.random_range(-0.6..0.4);
    let lv = vehicle_mut(&mut lead);
    lv.s = cx.back(road.origin + s_lead, v_slow);
    lv.mobil = false;
    lv.script.shift = Some((ts, to));
    lv.lat_omega = 1.8;
    let key = Some(cx.push(lead));
    cx.keep.push(Keep { d, s0: -30.0, s1: 200.0 });
    cx.keep.push(Keep { d: to, s0: -40.0, s1: 120.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, 0.4);
    let text = format!(
        "slow vehicle {{gap}} m ahead moves {} out of our lane, accelerate to about {} m/s",
        side_word(d, to),
        fmt_v(road.speed_limit * ego.style.speed_factor)
    );
    finish_ctx(cx, road, ego, key, text)
}

/// Where (lateral offset from our lane centre, negative: right) to put the centre of something
/// `lat_half` wide to either side so that the expert nudges `need` left to pass it with
/// clearance `c` (`Ego::plan_nudge`: its near side + c + the ego's half width).
fn offset_for_nudge(need: f64, lat_half: f64, c: f64, ego_half: f64) -> f64 {
    need - lat_half - c - ego_half
}

/// The nudge to ask for on a two-lane road of lane width `w`: wide enough that the ego's
/// corridor reaches the oncoming lane (whose cars are then in the way: the expert waits for
/// them), small enough that the expert still treats it as a nudge within its lane (≤ 1.6 m,
/// and the obstacle at least 0.35 half-lanes off the lane centre).
fn blocking_nudge(rng: &mut Rng, w: f64, lat_half: f64, c: f64, ego_half: f64) -> f64 {
    // An oncoming car (half width ≥ 0.875 m) at w from our lane centre blocks a nudge n when
    // w − n < 0.875 + ego_half + 0.3 (the expert's margin).
    let lo = w - 2.15;
    let hi = 1.6f64.min(lat_half + c + ego_half - 0.175 * w - 0.05);
    rng.random_range(lo..hi.max(lo + 0.01))
}

/// Oncoming cars on path 1 of a two-lane road, the last meeting relative position
/// `x0 + speed·t` (path 0) at `t_last` seconds after t0, the other (if any) 1.5–2.5 s before.
fn oncoming_platoon(cx: &mut Ctx, road: &Road, x0: f64, speed: f64, t_last: f64) {
    let n = cx.rng.random_range(1..=2);
    let mut t = t_last;
    for _ in 0..n {
        let v = road.speed_limit * cx.rng.random_range(0.8..1.0);
        // Met at t: x(t0) − v·t = x0 + speed·t.
        let x = x0 + (speed + v) * t;
        let (s, d) = road.transfer(0, 1, road.origin + x, -road.lanes[1][0]).expect("twin paths");
        let a = vehicle(cx.rng, 1, cx.back(s, v), d, v, v, true);
        cx.agents.push(a);
        t -= cx.rng.random_range(1.5..2.5);
    }
}

fn nudge_static(cx: &mut Ctx) -> Setup {
    // A two-lane road: passing takes the ego over the centre line, into the oncoming lane.
    let w = cx.rng.random_range(3.2..3.6);
    let limit = cx.rng.random_range(9.0..14.0);
    let road = Road::carriageway(1, 1, w, limit, None);
    let d = road.lanes[0][0];
    let v = limit * 0.9;
    let ego = ego_on(cx, &road, 0, 0.0, v, Plan::Keep);
    let front = cx.cfg.ego.front();
    let half = cx.cfg.ego.width / 2.0;
    let look = (2.6 * v).max(22.0);
    let dist = look + cx.rng.random_range(1.0..4.0);
    // A parked car or van standing well into our lane (double-parked, a breakdown).
    let van = cx.rng.random_bool(0.35);
    let mut p = parked(cx.rng, 0, 0.0, 0.0);
    if van {
        p.length = cx.rng.random_range(5.5..7.0);
        p.width = 2.2;
        p.height = 2.6;
    }
    let need = blocking_nudge(cx.rng, w, p.width / 2.0, ego.style.clearance, half);
    let dd = d + offset_for_nudge(need, p.width / 2.0, ego.style.clearance, half);
    let into_lane = dd + p.width / 2.0 - (d - w / 2.0);
    let s = front + dist + p.length / 2.0;
    let pv = vehicle_mut(&mut p);
    pv.s = road.origin + s;
    pv.d = dd;
    pv.d_target = dd;
    let key = Some(cx.push(p));
    // The last oncoming car would meet the unhindered ego 0.2–1 s after the obstacle comes
    // within the expert's nudge look-ahead: the ego must slow behind it and go round once they
    // are by, while it is still fast and far enough back to steer round (a slow ego moves
    // sideways slowly, and the nudge here is wide).
    let t_look = (dist - look) / v;
    let t_last = t_look + cx.rng.random_range(0.2..1.0);
    oncoming_platoon(cx, &road, 0.0, v, t_last);
    cx.keep.push(Keep { d, s0: -30.0, s1: 160.0 });
    cx.keep.push(Keep { d: w / 2.0, s0: -100.0, s1: 300.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, 0.3);
    let what = if van { "parked van" } else { "parked car" };
    let text = format!(
        "{what} {{gap}} m ahead blocks {into_lane:.1} m of our lane, let the oncoming traffic pass, \
         then nudge left around it"
    );
    finish_ctx(cx, road, ego, key, text)
}

/// The ego approaching the junction on arm 0 along `movement` from `lane`, its front `gap` metres
/// before the stop line at t0.
fn ego_at_junction(cx: &mut Ctx, road: &Road, movement: Movement, lane: usize, gap: f64, v: f64) -> Ego {
    let c = road.connector(0, movement, lane).expect("connector exists");
    let stop = road.stop_lines.iter().find(|s| s.path == c.path).expect("stop line").s;
    let front = cx.cfg.ego.front();
    let s_t0 = stop - front - gap;
    let style = cx.style();
    Ego::new(c.path, cx.back(s_t0, v), 0.0, v, style, Plan::Keep, cx.cfg.ego)
}

/// Junction traffic: vehicles on the approaches of every arm but the ego's (obeying the signal),
/// none on the approach lane `free` = (arm, lane) where a scripted participant drives.
fn junction_traffic(
    cx: &mut Ctx,
    road: &Road,
    ego_path: usize,
    density: f64,
    oncoming: bool,
    free: Option<(usize, usize)>,
) {
    let limit = road.speed_limit;
    let conns = road.connectors.clone();
    for c in conns {
        if c.arm == 0 || (c.arm == 2 && !oncoming) || c.movement != Movement::Straight {
            continue;
        }
        if c.path == ego_path || free == Some((c.arm, c.lane)) {
            continue;
        }
        let stop = road.stop_lines.iter().find(|s| s.path == c.path).expect("stop line").s;
        let mut s = stop - cx.rng.random_range(10.0..40.0);
        while s > stop - 160.0 {
            if cx.rng.random_bool(density) {
                let v = limit * cx.rng.random_range(0.7..0.95);
                let mut path = c.path;
                // A few turn at the junction.
                if cx.rng.random_bool(0.2) {
                    let m = if cx.rng.random_bool(0.5) { Movement::Left } else { Movement::Right };
                    if let Some(t) = road.connector(c.arm, m, c.lane) {
                        if !(c.arm == 2 && m == Movement::Right) {
                            path = t.path;
                        }
                    }
                }
                let a = vehicle(cx.rng, path, s.max(0.0), 0.0, v, v, false);
                cx.agents.push(a);
            }
            s -= cx.rng.random_range(15.0..35.0) + limit;
        }
    }
}

fn junction_road(cx: &mut Ctx, signal: Signal) -> Road {
    let n = cx.rng.random_range(1..=2);
    let w = cx.rng.random_range(3.3..3.7);
    let limit = cx.rng.random_range(10.0..14.0);
    Road::intersection(n, w, limit, signal)
}

fn traffic_control(cx: &mut Ctx) -> Setup {
    let green = [cx.rng.random_range(15.0..25.0), cx.rng.random_range(12.0..20.0)];
    // Red (group 1 green) for a while already at t0, or yellow just before t0.
    let tau = if cx.rng.random_bool(0.75) {
        green[0] + 3.0 + cx.rng.random_range(0.5..5.0)
    } else {
        green[0] + cx.rng.random_range(1.6..2.9)
    };
    let road = junction_road(cx, signal_with(green, tau, cx.t0));
    let lanes = road.connectors.iter().filter(|c| c.arm == 0 && c.movement == Movement::Straight).count();
    let lane = cx.rng.random_range(0..lanes);
    let v = road.speed_limit * cx.rng.random_range(0.7..0.95);
    // Braking from the start of the recording to the line takes 4–5.5 s.
    let gap = 1.0 + v * (1.5 + cx.rng.random_range(2.5..4.0)) / 2.0 - 1.5 * v;
    let ego = ego_at_junction(cx, &road, Movement::Straight, lane, gap, v);
    let ego_path = ego.path;
    junction_traffic(cx, &road, ego_path, 0.45, true, None);
    let text = "traffic light ahead is red, stop at the stop line {stop} m ahead".to_string();
    finish_ctx(cx, road, ego, None, text)
}

/// Straight through on green with the cross traffic held at red (General Driving's junction
/// clips).
fn intersection_straight(cx: &mut Ctx, text: &str) -> Setup {
    let green = [cx.rng.random_range(18.0..25.0), cx.rng.random_range(12.0..20.0)];
    let tau = cx.rng.random_range(0.0..4.0);
    let v = cx.rng.random_range(8.0..12.0);
    let road = junction_road(cx, signal_with(green, tau, cx.t0));
    let lanes = road.connectors.iter().filter(|c| c.arm == 0 && c.movement == Movement::Straight).count();
    let lane = cx.rng.random_range(0..lanes);
    let gap = cx.rng.random_range(5.0..25.0);
    let ego = ego_at_junction(cx, &road, Movement::Straight, lane, gap, v);
    let ego_path = ego.path;
    junction_traffic(cx, &road, ego_path, 0.45, true, None);
    finish_ctx(cx, road, ego, None, text.to_string())
}

/// Straight through a junction where another road user decides when: an oncoming car turning
/// left across our lane (the ego yields), or a lead in our lane slowing to turn right (the ego
/// follows it until it has turned off). Green for us throughout; cross traffic waits at red.
fn intersection_nav(cx: &mut Ctx) -> Setup {
    // Green since before the recording starts and for the whole window.
    let green = [cx.rng.random_range(22.0..28.0), cx.rng.random_range(12.0..20.0)];
    let tau = cx.t0 + cx.rng.random_range(0.5..6.0);
    let road = junction_road(cx, signal_with(green, tau, cx.t0));
    let lanes = road.connectors.iter().filter(|c| c.arm == 0 && c.movement == Movement::Straight).count();
    if cx.rng.random_bool(0.6) {
        let v = cx.rng.random_range(8.0..12.0);
        let lane = cx.rng.random_range(0..lanes);
        let gap = cx.rng.random_range(10.0..25.0);
        let ego = ego_at_junction(cx, &road, Movement::Straight, lane, gap, v);
        let ego_path = ego.path;
        // Where the turner's centre crosses our lane centre, and when the ego, unhindered, would
        // get there.
        let turn = road.connector(2, Movement::Left, 0).expect("lane 0 turns left");
        let tp = &road.paths[turn.path];
        let y_lane = -(lane as f64 + 0.5) * road.lane_width;
        let mut s_c = tp.length() / 2.0;
        let mut s = 0.0;
        while s < tp.length() {
            if tp.pose(s, 0.0).y <= y_lane {
                s_c = s;
                break;
            }
            s += 0.1;
        }
        let x_c = tp.pose(s_c, 0.0).x;
        let stop_x = road.paths[ego_path]
            .pose(road.stop_lines.iter().find(|sl| sl.path == ego_path).expect("stop line").s, 0.0)
            .x;
        let t_ego = (x_c - 3.0 - (stop_x - gap)) / v;
        // It crosses our lane 1–2.2 s before we would: too close to go first.
        let t_c = (t_ego - cx.rng.random_range(1.0..2.2)).max(0.5);
        // At a steady speed it can hold through the turn (agents take curves at 2 m/s²).
        let radius = (lanes as f64 + 0.5) * road.lane_width;
        let v_t = (2.0 * radius).sqrt() * cx.rng.random_range(0.75..0.9);
        let mut car = vehicle(cx.rng, turn.path, s_c - v_t * (cx.t0 + t_c), 0.0, v_t, v_t, false);
        vehicle_mut(&mut car).mobil = false;
        let key = Some(cx.push(car));
        junction_traffic(cx, &road, ego_path, 0.45, true, Some((2, 0)));
        let text = "oncoming vehicle turns left across our lane {gap} m ahead, yield, then go straight \
                    through the intersection"
            .to_string();
        return finish_ctx(cx, road, ego, key, text);
    }
    // In the rightmost lane behind a car that will turn right, at urban junction speed.
    let lane = lanes - 1;
    let v = cx.rng.random_range(6.5..8.0);
    let turn = road.connector(0, Movement::Right, lane).expect("the rightmost lane turns right");
    let tp = &road.paths[turn.path];
    let mut s_arc = 0.0;
    while tp.curvature(s_arc).abs() < 1e-3 && s_arc < tp.length() {
        s_arc += 0.25;
    }
    // It starts braking for the turn (agents take it at 2 m/s² lateral, braking at about
    // 2 m/s²) 0.2–1.2 s before t0 and is still slowing down then; the ego follows 6–10 m
    // behind. Both paths share the approach, so arc lengths agree up to the turn.
    let vc = (2.0 / tp.curvature(s_arc + 1.0).abs()).sqrt();
    let s_onset = s_arc - (v * v - vc * vc).max(0.0) / 4.0;
    let s_lead0 = s_onset - v * (cx.t0 - cx.rng.random_range(0.2..1.2));
    let mut lead = vehicle(cx.rng, turn.path, s_lead0, 0.0, v, v, false);
    let ego_front0 = s_lead0 - lead.length / 2.0 - cx.rng.random_range(6.0..10.0);
    let stop = road.stop_lines.iter().find(|sl| sl.path == turn.path).expect("stop line").s;
    // Both roll on at v until the lead brakes (the ego is blind until the warm-up ends).
    let ego = ego_at_junction(cx, &road, Movement::Straight, lane, stop - ego_front0 - v * cx.t0, v);
    let ego_path = ego.path;
    vehicle_mut(&mut lead).mobil = false;
    let key = Some(cx.push(lead));
    // No oncoming left turners: yielding to one as well would keep the ego out of the junction.
    junction_traffic(cx, &road, ego_path, 0.45, true, Some((2, 0)));
    let text = "the vehicle {gap} m ahead slows to turn right, follow it, then go straight through the \
                intersection"
        .to_string();
    finish_ctx(cx, road, ego, key, text)
}

fn turning(cx: &mut Ctx) -> Setup {
    let green = [cx.rng.random_range(20.0..28.0), cx.rng.random_range(12.0..20.0)];
    let tau = cx.rng.random_range(0.0..4.0);
    let road = junction_road(cx, signal_with(green, tau, cx.t0));
    let lanes = road.connectors.iter().filter(|c| c.arm == 0 && c.movement == Movement::Straight).count();
    let left = cx.rng.random_bool(0.5);
    let (m, lane) = if left { (Movement::Left, 0) } else { (Movement::Right, lanes - 1) };
    let v = cx.rng.random_range(5.0..8.0);
    let gap = cx.rng.random_range(0.0..8.0);
    let ego = ego_at_junction(cx, &road, m, lane, gap, v);
    let ego_path = ego.path;
    junction_traffic(cx, &road, ego_path, 0.3, !left, None);
    let text = format!(
        "green light, slow down and turn {} at the intersection",
        if left { "left" } else { "right" }
    );
    finish_ctx(cx, road, ego, None, text)
}

fn vru(cx: &mut Ctx) -> Setup {
    let mut road = straight(cx.rng, 1..=2, 0..=1);
    road.speed_limit = cx.rng.random_range(9.0..14.0);
    let nf = road.lanes[0].len();
    let lane = cx.rng.random_range(0..nf);
    let v = road.speed_limit * 0.9;
    let ego = ego_on(cx, &road, lane, 0.0, v, Plan::Keep);
    let front = cx.cfg.ego.front();
    let cyclist = cx.rng.random_bool(0.3);
    let speed = if cyclist { cx.rng.random_range(3.0..5.0) } else { cx.rng.random_range(1.1..1.7) };
    // The VRU steps into our lane at t_enter, a comfortable stopping distance ahead of us.
    let t_enter = cx.t0 + cx.rng.random_range(0.3..2.5);
    let x_enter = v * (t_enter - cx.t0);
    let x_cw = x_enter + front + v * v / (2.0 * 2.2) + cx.rng.random_range(5.0..12.0);
    road.add_crosswalk(x_cw);
    let n = road.crosswalks.len();
    let from_left = cx.rng.random_bool(0.5);
    let (from, to) = if from_left { road.crosswalks[n - 1] } else { road.crosswalks[n - 2] };
    let d = road.lanes[0][lane];
    let edge = if from_left { d + road.lane_width / 2.0 } else { d - road.lane_width / 2.0 };
    let t_start = t_enter - (from.1 - edge).abs() / speed;
    let a = walker(cx.rng, from, to, speed, t_start, cyclist);
    let key = Some(cx.push(a));
    for &dl in &road.lanes[0].clone() {
        cx.keep.push(Keep { d: dl, s0: -20.0, s1: x_cw + 10.0 });
    }
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, 0.3);
    cx.sidewalk(&road, 0, 0.0, 2);
    let who = if cyclist { "cyclist" } else { "pedestrian" };
    let text = format!("{who} crossing the road {{gap}} m ahead, slow down and yield");
    finish_ctx(cx, road, ego, key, text)
}

fn lead_following(cx: &mut Ctx) -> Setup {
    let mut road = straight(cx.rng, 1..=3, 0..=1);
    road.speed_limit = cx.rng.random_range(12.0..22.0);
    let nf = road.lanes[0].len();
    let lane = cx.rng.random_range(0..nf);
    let d = road.lanes[0][lane];
    let v_lead = road.speed_limit * cx.rng.random_range(0.6..0.85);
    let ego = ego_on(cx, &road, lane, 0.0, v_lead, Plan::Keep);
    let front = cx.cfg.ego.front();
    let gap = 2.5 + v_lead * ego.style.headway + cx.rng.random_range(0.0..5.0);
    let mut lead = vehicle(cx.rng, 0, 0.0, d, v_lead, v_lead, true);
    let s_lead = front + gap + lead.length / 2.0;
    let amp = cx.rng.random_range(0.5..0.2 * v_lead + 0.6);
    let period = cx.rng.random_range(6.0..12.0);
    let phase = cx.rng.random_range(0.0..std::f64::consts::TAU);
    let lv = vehicle_mut(&mut lead);
    lv.s = cx.back(road.origin + s_lead, v_lead);
    lv.mobil = false;
    lv.script.wave = Some((amp, period, phase));
    let key = Some(cx.push(lead));
    cx.keep.push(Keep { d, s0: -30.0, s1: 250.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    let density = cx.rng.random_range(0.2..0.6);
    cx.traffic(&road, &paths, 0.0, density);
    let text = format!(
        "follow the lead vehicle {{gap}} m ahead at about {} m/s, keep a safe headway",
        fmt_v(v_lead)
    );
    finish_ctx(cx, road, ego, key, text)
}

fn lane_keeping(cx: &mut Ctx, curve: bool) -> Setup {
    let nf = cx.rng.random_range(1..=3);
    let nb = cx.rng.random_range(0..=1);
    let w = cx.rng.random_range(3.3..3.8);
    let limit = cx.rng.random_range(12.0..22.0);
    let (c, text) = if curve {
        let r = cx.rng.random_range(60.0..160.0);
        let sign = if cx.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let ang = cx.rng.random_range(0.45..0.9);
        let start = cx.rng.random_range(-10.0..15.0);
        (
            Some((start, r, sign * ang)),
            format!(
                "road curves {} ahead, follow the lane through the curve",
                if sign > 0.0 { "left" } else { "right" }
            ),
        )
    } else {
        (None, String::new())
    };
    let road = Road::carriageway(nf, nb, w, limit, c);
    let lane = cx.rng.random_range(0..nf);
    let d = road.lanes[0][lane];
    let ego = ego_on(cx, &road, lane, 0.0, limit * 0.9, Plan::Keep);
    cx.keep.push(Keep { d, s0: -40.0, s1: 220.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    let density = cx.rng.random_range(0.3..0.7);
    cx.traffic(&road, &paths, 0.0, density);
    // Neighbours keep their lanes here (a lane change next to us would make it another category).
    for a in &mut cx.agents {
        if let Motion::Vehicle(v) = &mut a.motion {
            v.mobil = false;
        }
    }
    let text = if curve {
        text
    } else {
        format!("lane ahead is clear, keep lane at about {} m/s", fmt_v(limit * ego.style.speed_factor))
    };
    finish_ctx(cx, road, ego, None, text)
}

fn nudge_moving(cx: &mut Ctx) -> Setup {
    // A two-lane road: passing takes the ego over the centre line, into the oncoming lane.
    let w = cx.rng.random_range(3.2..3.6);
    let limit = cx.rng.random_range(10.0..14.0);
    let road = Road::carriageway(1, 1, w, limit, None);
    let d = road.lanes[0][0];
    let v = limit * 0.9;
    let ego = ego_on(cx, &road, 0, 0.0, v, Plan::Keep);
    let front = cx.cfg.ego.front();
    let half = cx.cfg.ego.width / 2.0;
    let cyclist = cx.rng.random_bool(0.7);
    let speed = if cyclist { cx.rng.random_range(3.0..5.0) } else { cx.rng.random_range(1.0..1.6) };
    let look = (2.6 * v).max(22.0);
    let gap_t0 = look + cx.rng.random_range(0.0..3.0);
    let lat_half = if cyclist { 0.325 } else { 0.275 };
    // Vulnerable road users get 0.3 m more clearance (`Ego::plan_nudge`).
    let c = ego.style.clearance + 0.3;
    let need = blocking_nudge(cx.rng, w, lat_half, c, half);
    let dd = d + offset_for_nudge(need, lat_half, c, half);
    let s_t0 = front + gap_t0 + 0.9;
    let key;
    if cyclist {
        let mut b = vehicle(cx.rng, 0, 0.0, 0.0, speed, speed, false);
        b.class = AgentClass::Cyclist;
        b.length = 1.8;
        b.width = 0.65;
        b.height = 1.7;
        let bv = vehicle_mut(&mut b);
        bv.s = cx.back(road.origin + s_t0, speed);
        bv.d = dd;
        bv.d_target = dd;
        bv.mobil = false;
        key = Some(cx.push(b));
    } else {
        // Walking with traffic in the lane (no footway here), `gap_t0` ahead at t0.
        let s_start = road.origin + s_t0 - speed * cx.t0;
        let p0 = road.paths[0].pose(s_start, dd);
        let p1 = road.paths[0].pose(s_start + 80.0, dd);
        let a = walker(cx.rng, (p0.x, p0.y), (p1.x, p1.y), speed, 0.0, false);
        key = Some(cx.push(a));
    }
    // The last oncoming car would meet the unhindered ego 0.2–1 s after the cyclist or
    // pedestrian comes within the expert's nudge look-ahead: the ego slows behind it and
    // overtakes once they are by (still more than 2 m/s faster than it: the expert passes only
    // what is slower than itself).
    let t_look = (gap_t0 - look) / (v - speed);
    let t_last = t_look + cx.rng.random_range(0.2..1.0);
    oncoming_platoon(cx, &road, 0.0, v, t_last);
    cx.keep.push(Keep { d, s0: -40.0, s1: 220.0 });
    cx.keep.push(Keep { d: w / 2.0, s0: -100.0, s1: 350.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, 0.3);
    let who = if cyclist { "cyclist" } else { "pedestrian" };
    let text = format!(
        "{who} in our lane {{gap}} m ahead, slow behind it while the oncoming traffic passes, then \
         overtake with clearance"
    );
    finish_ctx(cx, road, ego, key, text)
}

fn merging(cx: &mut Ctx) -> Setup {
    let n = cx.rng.random_range(2..=3);
    let w = cx.rng.random_range(3.4..3.8);
    let limit = cx.rng.random_range(17.0..24.0);
    let v = limit * 0.85;
    let x_join = cx.rng.random_range(-15.0..8.0);
    let taper: f64 = 30.0;
    let x_end = v * 6.4 - cx.rng.random_range(10.0..25.0);
    let acc_len = (x_end - taper - x_join).max(35.0);
    let road = Road::on_ramp(n, w, limit, x_join, acc_len, taper);
    let m = road.merge.expect("ramp");
    let style = cx.style();
    let s_t0 = m.s_join - x_join;
    let mut ego = Ego::new(m.ramp_path, cx.back(s_t0, v), 0.0, v, style, Plan::Merge, cx.cfg.ego);
    ego.style.speed_factor = ego.style.speed_factor.clamp(0.85, 0.95);
    // Main-road traffic in the right lane with usable gaps; other lanes random.
    // The ego arrives next to a gap: one car 18–30 m ahead of it at t0, one 18–30 m behind.
    let right = road.lanes[m.main_path][n - 1];
    let mut xs = vec![cx.rng.random_range(18.0..30.0), -cx.rng.random_range(18.0..30.0)];
    while xs.len() < 6 {
        let last_ahead = xs.iter().copied().fold(f64::MIN, f64::max);
        let last_behind = xs.iter().copied().fold(f64::MAX, f64::min);
        xs.push(last_ahead + cx.rng.random_range(40.0..70.0));
        xs.push(last_behind - cx.rng.random_range(40.0..70.0));
    }
    let mut key = None;
    for (i, &x) in xs.iter().enumerate() {
        let vv = v * cx.rng.random_range(0.95..1.05);
        let a = vehicle(cx.rng, m.main_path, cx.back(road.origin + x, vv), right, vv, vv, false);
        let id = cx.push(a);
        if i == 0 {
            key = Some(id);
        }
    }
    cx.keep.push(Keep { d: right, s0: -1000.0, s1: 1000.0 });
    cx.traffic(&road, &[m.main_path], 0.0, 0.4);
    for a in &mut cx.agents {
        if let Motion::Vehicle(v) = &mut a.motion {
            v.mobil = false;
        }
    }
    let text = "merge left from the on-ramp into the gap behind the vehicle {gap} m ahead in the right lane"
        .to_string();
    finish_ctx(cx, road, ego, key, text)
}

fn cut_in(cx: &mut Ctx) -> Setup {
    let mut road = straight(cx.rng, 2..=3, 0..=1);
    road.speed_limit = cx.rng.random_range(12.0..20.0);
    let nf = road.lanes[0].len();
    let lane = cx.rng.random_range(0..nf);
    let d = road.lanes[0][lane];
    let v = road.speed_limit * 0.9;
    let ego = ego_on(cx, &road, lane, 0.0, v, Plan::Keep);
    let from = if lane == 0 {
        1
    } else if lane + 1 == nf || cx.rng.random_bool(0.5) {
        lane - 1
    } else {
        lane + 1
    };
    let df = road.lanes[0][from];
    let front = cx.cfg.ego.front();
    let vc = v * cx.rng.random_range(0.85..1.0);
    let gap = cx.rng.random_range(7.0..18.0) + 0.3 * v;
    let mut c = vehicle(cx.rng, 0, 0.0, df, vc, vc, false);
    let s = front + gap + c.length / 2.0;
    let ts = cx.t0 + cx.rng.random_range(0.2..1.8);
    let om = cx.rng.random_range(1.3..1.9);
    let cv = vehicle_mut(&mut c);
    cv.s = cx.back(road.origin + s, vc);
    cv.script.shift = Some((ts, d));
    cv.lat_omega = om;
    cv.mobil = false;
    let key = Some(cx.push(c));
    cx.keep.push(Keep { d, s0: -30.0, s1: 220.0 });
    cx.keep.push(Keep { d: df, s0: -40.0, s1: 120.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, 0.4);
    for a in &mut cx.agents {
        if let Motion::Vehicle(v) = &mut a.motion {
            v.mobil = false;
        }
    }
    let text = format!(
        "vehicle in the {} lane cuts in {{gap}} m ahead, ease off to restore the gap",
        side_word(d, df)
    );
    finish_ctx(cx, road, ego, key, text)
}

fn lane_change(cx: &mut Ctx) -> Setup {
    let mut road = straight(cx.rng, 2..=3, 0..=1);
    road.speed_limit = cx.rng.random_range(13.0..22.0);
    let nf = road.lanes[0].len();
    let lane = cx.rng.random_range(0..nf);
    let d = road.lanes[0][lane];
    let to_lane = if lane == 0 {
        1
    } else if lane + 1 == nf || cx.rng.random_bool(0.5) {
        lane - 1
    } else {
        lane + 1
    };
    let dt = road.lanes[0][to_lane];
    let v = road.speed_limit * 0.85;
    let t_lc = cx.t0 + cx.rng.random_range(0.2..1.4);
    let ego = ego_on(cx, &road, lane, 0.0, v, Plan::LaneChange { t: t_lc, to: dt });
    let front = cx.cfg.ego.front();
    let overtake = cx.rng.random_bool(0.6);
    let key;
    if overtake {
        let vs = v * cx.rng.random_range(0.55..0.75);
        let gap = cx.rng.random_range(25.0..45.0);
        let mut lead = vehicle(cx.rng, 0, 0.0, d, vs, vs, true);
        let s = front + gap + lead.length / 2.0 + vs * 0.0;
        let lv = vehicle_mut(&mut lead);
        // Placed so that it is `gap` ahead at t0 although the ego is faster.
        lv.s = road.origin + s - vs * cx.t0;
        lv.mobil = false;
        key = Some(cx.push(lead));
    } else {
        // Into traffic: a vehicle ahead in the target lane a little slower than the ego wants
        // to go, far enough for the gap to be free, close enough that the ego follows it there.
        let vt = road.speed_limit * ego.style.speed_factor - cx.rng.random_range(1.0..2.5);
        let gap = cx.rng.random_range(18.0..30.0);
        let mut car = vehicle(cx.rng, 0, 0.0, dt, vt, vt, true);
        let s = front + gap + car.length / 2.0;
        let cv = vehicle_mut(&mut car);
        cv.s = cx.back(road.origin + s, vt);
        cv.mobil = false;
        key = Some(cx.push(car));
    }
    // Ego starts `v * t0` behind its t0 spot; the slow lead must not be caught during warm-up.
    cx.keep.push(Keep { d, s0: -30.0, s1: 200.0 });
    cx.keep.push(Keep { d: dt, s0: -60.0, s1: 150.0 });
    let paths: Vec<usize> = (0..road.paths.len()).collect();
    cx.traffic(&road, &paths, 0.0, 0.35);
    for a in &mut cx.agents {
        if let Motion::Vehicle(v) = &mut a.motion {
            v.mobil = false;
        }
    }
    let side = side_word(d, dt);
    let text = if overtake {
        format!("slower vehicle {{gap}} m ahead, change to the {side} lane to overtake")
    } else {
        format!(
            "change to the {side} lane for the route ahead, behind the slower vehicle {{gap}} m ahead there"
        )
    };
    finish_ctx(cx, road, ego, key, text)
}
