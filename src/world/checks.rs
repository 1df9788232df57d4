//! Checks over recorded clip data (never over simulator state): does each category's defining
//! event happen, does the expert stay on the drivable area, does it collide. Used by the tests and
//! useful to vet any dataset (`world::checks::defining_event`).

use crate::data::clip::{Clip, Scenario, DT, FUT, STEPS, T0};
use crate::data::AgentClass;
use crate::geometry::{wrap_angle, OrientedBox, Pose2};

/// Ego poses over all 80 steps in rig(t0).
pub fn ego_poses(c: &Clip) -> Vec<Pose2> {
    let mut p = c.history_poses();
    p.extend(c.future_poses());
    p
}

/// Ego speed at each of the 80 steps (history from the recorded speed, future from positions).
pub fn ego_speeds(c: &Clip) -> Vec<f64> {
    let p = ego_poses(c);
    (0..STEPS)
        .map(|k| {
            if k <= T0 {
                c.ego_hist[k][3] as f64
            } else {
                (p[k].x - p[k - 1].x).hypot(p[k].y - p[k - 1].y) / DT
            }
        })
        .collect()
}

fn ego_box(c: &Clip, p: &Pose2) -> OrientedBox {
    c.ego_dims.footprint(p)
}

fn front(c: &Clip) -> f64 {
    c.ego_dims.front()
}

/// Future steps whose ego footprint is fully on the drivable area, out of those checked
/// (`None` when the clip has no map).
pub fn on_road_steps(c: &Clip) -> Option<(usize, usize)> {
    let m = c.map.as_ref()?;
    let on = c.future_poses().iter().filter(|p| m.covers_box(&ego_box(c, p))).count();
    Some((on, FUT))
}

/// The first future step at which the ego footprint overlaps a valid agent box.
pub fn first_collision(c: &Clip) -> Option<(usize, usize)> {
    let poses = ego_poses(c);
    for k in T0 + 1..STEPS {
        let e = ego_box(c, &poses[k]);
        for (i, a) in c.agents.iter().enumerate() {
            if let Some(b) = a.box_at(k) {
                if e.overlaps(&b) {
                    return Some((k, i));
                }
            }
        }
    }
    None
}

/// Agent `i` at step `k` in the ego frame of that step, with its speed.
fn seen_from_ego(c: &Clip, poses: &[Pose2], i: usize, k: usize) -> Option<(f64, f64, f64)> {
    let a = &c.agents[i];
    if !a.valid[k] {
        return None;
    }
    let s = &a.states[k];
    let (x, y) = poses[k].to_local(s[0] as f64, s[1] as f64);
    Some((x, y, (s[5] as f64).hypot(s[6] as f64)))
}

fn is_vehicle(c: AgentClass) -> bool {
    matches!(c, AgentClass::Vehicle | AgentClass::Truck | AgentClass::Static)
}

/// Agents travelling our way in the ego's lane corridor ahead at step k: (index, bumper gap,
/// speed).
fn ahead_in_corridor(c: &Clip, poses: &[Pose2], k: usize, max_gap: f64) -> Vec<(usize, f64, f64)> {
    let f = front(c);
    (0..c.agents.len())
        .filter_map(|i| {
            let (x, y, v) = seen_from_ego(c, poses, i, k)?;
            let half_len = c.agents[i].states[k][3] as f64 / 2.0;
            let gap = x - half_len - f;
            // Same direction of travel: oncoming and crossing traffic is not a leader.
            let rel_yaw = wrap_angle(c.agents[i].states[k][2] as f64 - poses[k].yaw);
            (y.abs() < 1.8 && gap > -0.5 && gap < max_gap && rel_yaw.abs() < 1.0).then_some((i, gap, v))
        })
        .collect()
}

/// Drivable both ways at `dist` across the ego's heading: the ego is crossing another road.
fn crosses_junction(c: &Clip, poses: &[Pose2], dist: f64) -> bool {
    let Some(m) = &c.map else { return false };
    poses[T0..].iter().any(|p| {
        let (lx, ly) = p.to_world(0.0, dist);
        let (rx, ry) = p.to_world(0.0, -dist);
        m.covers(lx, ly) && m.covers(rx, ry)
    })
}

/// Largest |lateral offset| from the t0 lane line over the future, with its step.
fn max_lateral(poses: &[Pose2]) -> (f64, usize) {
    (T0 + 1..STEPS).map(|k| (poses[k].y.abs(), k)).fold((0.0, T0), |a, b| if b.0 > a.0 { b } else { a })
}

/// A nudge: the ego deviates ≥ 0.35 m and comes back (no lane change), passing next to an agent
/// on the other side; returns that agent's index.
fn nudge_partner(c: &Clip, poses: &[Pose2]) -> Result<usize, String> {
    let (dev, k) = max_lateral(poses);
    if dev < 0.35 {
        return Err(format!("max lateral deviation {dev:.2} m < 0.35 m"));
    }
    if poses[STEPS - 1].y.abs() > 1.7 {
        return Err(format!(
            "ends {:.2} m off the t0 lane line: a lane change, not a nudge",
            poses[STEPS - 1].y
        ));
    }
    let side = poses[k].y.signum();
    // The agent passed: within a few metres along the ego at some step near the peak, opposite side.
    let mut best: Option<(f64, usize)> = None;
    for kk in k.saturating_sub(15).max(T0)..(k + 15).min(STEPS) {
        for i in 0..c.agents.len() {
            if let Some((x, y, _)) = seen_from_ego(c, poses, i, kk) {
                if x > -3.0 && x < front(c) + 6.0 && y * side < 0.0 && y.abs() < 3.5 {
                    if best.is_none_or(|b| y.abs() < b.0) {
                        best = Some((y.abs(), i));
                    }
                }
            }
        }
    }
    best.map(|b| b.1).ok_or_else(|| "no agent beside the ego where it deviates".to_string())
}

fn min_future_speed(v: &[f64]) -> (f64, usize) {
    (T0 + 1..STEPS).map(|k| (v[k], k)).fold((f64::INFINITY, T0), |a, b| if b.0 < a.0 { b } else { a })
}

/// Does the clip show its category's defining event? `Err` says what is missing.
pub fn defining_event(c: &Clip) -> Result<(), String> {
    let p = ego_poses(c);
    let v = ego_speeds(c);
    let yaw_end = wrap_angle(p[STEPS - 1].yaw);
    let max_yaw = (T0 + 1..STEPS).map(|k| wrap_angle(p[k].yaw).abs()).fold(0.0, f64::max);
    match c.scenario {
        Scenario::GeneralDriving => {
            let vmax = v[T0 + 1..].iter().copied().fold(0.0, f64::max);
            if vmax > 40.0 {
                return Err(format!("implausible speed {vmax:.1} m/s"));
            }
            Ok(())
        }
        Scenario::StopForVehicle => {
            let (vmin, k) = min_future_speed(&v);
            if vmin > 0.5 {
                return Err(format!("ego never stops (min speed {vmin:.2} m/s)"));
            }
            let stopped_lead = ahead_in_corridor(c, &p, k, 20.0)
                .iter()
                .any(|&(i, _, sv)| sv < 1.0 && is_vehicle(c.agents[i].class));
            stopped_lead
                .then_some(())
                .ok_or_else(|| "ego stops but no stopped vehicle ahead within 20 m".into())
        }
        Scenario::SpeedControl => {
            let vf = &v[T0..];
            let range = vf.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                - vf.iter().copied().fold(f64::INFINITY, f64::min);
            if range < 2.5 {
                return Err(format!("speed varies only {range:.2} m/s"));
            }
            for k in STEPS - 32..STEPS {
                if let Some(&(_, g, _)) = ahead_in_corridor(c, &p, k, 25.0).first() {
                    return Err(format!("a vehicle {g:.1} m ahead at step {k}: speed set by a leader"));
                }
            }
            Ok(())
        }
        Scenario::NudgeStaticObstacle | Scenario::NudgeManeuver => {
            let i = nudge_partner(c, &p)?;
            let a = &c.agents[i];
            let still = (0..STEPS)
                .filter(|&k| a.valid[k])
                .all(|k| (a.states[k][5] as f64).hypot(a.states[k][6] as f64) < 0.2);
            match (c.scenario, still) {
                (Scenario::NudgeStaticObstacle, true) | (Scenario::NudgeManeuver, false) => Ok(()),
                (_, s) => Err(format!("passed agent {i} is {}", if s { "static" } else { "moving" })),
            }
        }
        Scenario::TrafficControlCompliance => {
            let (vmin, k) = min_future_speed(&v);
            if vmin > 0.5 {
                return Err(format!("ego never stops (min speed {vmin:.2} m/s)"));
            }
            match ahead_in_corridor(c, &p, k, 15.0).first() {
                Some(&(i, g, _)) => Err(format!("stops {g:.1} m behind agent {i}, not at a line")),
                None => Ok(()),
            }
        }
        Scenario::VulnerableRoadUsers => {
            // Project VRU positions on the ego path (extended 40 m ahead of its last pose).
            let mut path: Vec<(f64, f64)> = p[T0..].iter().map(|q| (q.x, q.y)).collect();
            let last = p[STEPS - 1];
            path.push(last.to_world(40.0, 0.0));
            let half = c.ego_dims.width / 2.0;
            for a in
                c.agents.iter().filter(|a| matches!(a.class, AgentClass::Pedestrian | AgentClass::Cyclist))
            {
                let mut sides = (false, false, false);
                for k in T0..STEPS {
                    if !a.valid[k] {
                        continue;
                    }
                    let (x, y) = (a.states[k][0] as f64, a.states[k][1] as f64);
                    let (s_a, d) = project(&path, x, y);
                    let (s_e, _) = project(&path, p[k].x, p[k].y);
                    if s_a < s_e || d.abs() > 8.0 {
                        continue;
                    }
                    if d > half {
                        sides.0 = true
                    } else if d < -half {
                        sides.1 = true
                    } else {
                        sides.2 = true
                    }
                }
                if sides.2 || (sides.0 && sides.1) {
                    return Ok(());
                }
            }
            Err("no pedestrian or cyclist crosses the ego path ahead of it".into())
        }
        Scenario::LeadVehicleFollowing => {
            let mut count = std::collections::HashMap::new();
            for k in T0 + 1..STEPS {
                for (i, _, _) in ahead_in_corridor(c, &p, k, 60.0).into_iter().take(1) {
                    *count.entry(i).or_insert(0usize) += 1;
                }
            }
            let best = count.values().copied().max().unwrap_or(0);
            if best * 10 >= FUT * 9 {
                Ok(())
            } else {
                Err(format!("same lead ahead on {best}/{FUT} future steps (< 90 %)"))
            }
        }
        Scenario::IntersectionNavigation => {
            if max_yaw > 30f64.to_radians() {
                return Err(format!("heading changes {:.0}°: a turn", max_yaw.to_degrees()));
            }
            crosses_junction(c, &p, 15.0).then_some(()).ok_or_else(|| "ego does not enter a junction".into())
        }
        Scenario::LaneKeeping => {
            let (dev, _) = max_lateral(&p);
            if dev > 0.5 || max_yaw > 0.1 {
                return Err(format!("deviates {dev:.2} m / {:.1}°", max_yaw.to_degrees()));
            }
            if v[STEPS - 1] < 3.0 {
                return Err("ego is (nearly) stopped".into());
            }
            Ok(())
        }
        Scenario::LaneKeepingCurve => {
            let deg = yaw_end.abs().to_degrees();
            if !(8.0..=75.0).contains(&deg) {
                return Err(format!("heading change {deg:.1}° outside 8–75°"));
            }
            if crosses_junction(c, &p, 15.0) {
                return Err("curve is at a junction".into());
            }
            Ok(())
        }
        Scenario::Merging => {
            let last = p[STEPS - 1];
            let (_, y0) = last.to_local(0.0, 0.0);
            if y0 > -2.5 {
                return Err(format!("t0 position only {:.2} m right of the final lane", -y0));
            }
            let m = c.map.as_ref().ok_or("no map")?;
            let (rx, ry) = last.to_world(0.0, -3.5);
            if m.covers(rx, ry) {
                return Err("the lane the ego came from is still there: a lane change, not a merge".into());
            }
            Ok(())
        }
        Scenario::TurningManeuver => {
            if max_yaw > 60f64.to_radians() {
                Ok(())
            } else {
                Err(format!("heading changes only {:.0}°", max_yaw.to_degrees()))
            }
        }
        Scenario::CutIn => {
            for i in 0..c.agents.len() {
                if !matches!(c.agents[i].class, AgentClass::Vehicle | AgentClass::Truck) {
                    continue;
                }
                let mut outside = false;
                for k in T0..STEPS {
                    if let Some((x, y, _)) = seen_from_ego(c, &p, i, k) {
                        if y.abs() >= 2.0 && x > -2.0 {
                            outside = true;
                        } else if outside && y.abs() < 1.0 && x > 0.0 && k > T0 {
                            return Ok(());
                        }
                    }
                }
            }
            Err("no vehicle enters the ego lane ahead during the future window".into())
        }
        Scenario::LaneChange => {
            let y = p[STEPS - 1].y;
            if y.abs() < 2.5 {
                return Err(format!("ends only {y:.2} m from the t0 lane line"));
            }
            if yaw_end.abs() > 0.2 {
                return Err(format!(
                    "final heading {:.1}°: not a lane change on a straight road",
                    yaw_end.to_degrees()
                ));
            }
            Ok(())
        }
    }
}

/// (arc length, signed lateral offset) of a point against a polyline.
fn project(path: &[(f64, f64)], x: f64, y: f64) -> (f64, f64) {
    let mut best = (f64::INFINITY, 0.0, 0.0);
    let mut s0 = 0.0;
    for w in path.windows(2) {
        let (ax, ay) = w[0];
        let (dx, dy) = (w[1].0 - ax, w[1].1 - ay);
        let len = dx.hypot(dy).max(1e-9);
        let t = (((x - ax) * dx + (y - ay) * dy) / len).clamp(0.0, len);
        let (fx, fy) = (ax + dx / len * t, ay + dy / len * t);
        let d2 = (x - fx).powi(2) + (y - fy).powi(2);
        if d2 < best.0 {
            best = (d2, s0 + t, (-(x - fx) * dy + (y - fy) * dx) / len);
        }
        s0 += len;
    }
    (best.1, best.2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::world::synth::synth_clip;
    use rayon::prelude::*;

    /// `per` clips of every category, simulated without cameras.
    fn sample(per: usize, seed: u64) -> Vec<Clip> {
        let mut cfg = Config::default();
        cfg.seed = seed;
        cfg.camera.enabled = false;
        (0..per * 15)
            .into_par_iter()
            .map(|i| synth_clip(&cfg, Scenario::ALL[i % 15], i as u64, format!("t-{i}")))
            .collect()
    }

    #[test]
    fn categories_show_their_defining_events_and_the_expert_drives_safely() {
        let per = 24;
        let clips = sample(per, 11);
        let (mut on, mut total, mut collided) = (0, 0, 0);
        let mut failures = Vec::new();
        for s in Scenario::ALL {
            let cs: Vec<&Clip> = clips.iter().filter(|c| c.scenario == s).collect();
            let mut ok = 0;
            for c in &cs {
                match defining_event(c) {
                    Ok(()) => ok += 1,
                    Err(e) => eprintln!("  {} {}: {e}", c.id, s.name()),
                }
            }
            let rate = ok as f64 / cs.len() as f64;
            println!("defining event {:<32} {ok:>3}/{} ({:.0} %)", s.name(), cs.len(), 100.0 * rate);
            if rate < 0.9 {
                failures.push(format!("{}: {:.0} %", s.name(), 100.0 * rate));
            }
        }
        for c in &clips {
            let (a, b) = on_road_steps(c).expect("synthetic clips have maps");
            on += a;
            total += b;
            if let Some((k, i)) = first_collision(c) {
                eprintln!("  {} {}: collides with agent {i} at step {k}", c.id, c.scenario.name());
                collided += 1;
            }
        }
        let on_rate = on as f64 / total as f64;
        let free_rate = 1.0 - collided as f64 / clips.len() as f64;
        println!(
            "GT ego footprint on the drivable area: {on}/{total} future steps ({:.2} %)",
            100.0 * on_rate
        );
        println!(
            "GT ego collision-free clips: {}/{} ({:.2} %)",
            clips.len() - collided,
            clips.len(),
            100.0 * free_rate
        );
        assert!(failures.is_empty(), "categories below 90 %: {failures:?}");
        assert!(on_rate >= 0.99, "on-road rate {on_rate}");
        assert!(free_rate >= 0.99, "collision-free rate {free_rate}");
    }
}
