//! Rationales that hold only what is observable at t0: the ego's own motion and the road users
//! the sensors see at t0 (positions, sizes, velocities, classes — what LWM_0 and the cameras
//! carry), and a decision derived from those by fixed rules. Nothing from the future (no
//! coming event, no expert manoeuvre, no route) and nothing hidden (no desired speed): the
//! scripted rationales of `world::scenarios` name all three.
//!
//! The text reads like the scripted ones so the same BPE and consistency rules apply:
//! `"ego at 12 m/s, lead vehicle 23 m ahead closing at 3 m/s, pedestrian 9 m ahead on the right
//! moving towards our lane: slow down and yield"`.
use std::borrow::Cow;

use crate::config::RationaleSource;
use crate::data::clip::{Clip, T0};
use crate::data::AgentClass;

/// Half-width (m) of the corridor ahead that counts as our lane.
pub const LANE_HALF_M: f64 = 1.8;
/// Road users further ahead than this (m) are not mentioned.
pub const RANGE_M: f64 = 60.0;
/// Lateral speed (m/s) towards our lane that counts as moving into it.
pub const INTRUDE_MPS: f64 = 0.4;
/// Time (s) to reach a lead at the current closing speed below which the rule says slow down.
pub const TTC_SLOW_S: f64 = 5.0;
/// A lead slower than this (m/s) is stopped.
pub const STOPPED_MPS: f64 = 0.5;

/// The rationale a text run is taught for `clip`: the dataset's (scripted) one, or the
/// description of what the clip shows at t0. `None` when the source has none.
pub fn rationale(clip: &Clip, src: RationaleSource) -> Option<Cow<'_, str>> {
    match src {
        RationaleSource::Scripted => {
            clip.rationale.as_deref().filter(|t| !t.trim().is_empty()).map(Cow::Borrowed)
        }
        RationaleSource::Observable => Some(Cow::Owned(describe(clip))),
    }
}

/// One road user at t0 in rig(t0) (x forward, y left), its gap measured from our front bumper.
#[derive(Debug, Clone, Copy)]
struct Seen {
    class: AgentClass,
    gap: f64,
    y: f64,
    vx: f64,
    vy: f64,
}

fn what(c: AgentClass) -> &'static str {
    match c {
        AgentClass::Vehicle => "vehicle",
        AgentClass::Truck => "truck",
        AgentClass::Pedestrian => "pedestrian",
        AgentClass::Cyclist => "cyclist",
        AgentClass::Static => "obstacle",
        AgentClass::Other => "road user",
    }
}

fn side(y: f64) -> &'static str {
    if y > 0.0 {
        "left"
    } else {
        "right"
    }
}

/// The t0 description of `clip` (reads `ego_hist`, `ego_dims` and the agents' t0 rows only).
pub fn describe(clip: &Clip) -> String {
    let ego = clip.ego_hist[T0];
    let (v, accel) = (ego[3] as f64, ego[5] as f64);
    let front = clip.ego_dims.front();
    let seen: Vec<Seen> = clip
        .agents
        .iter()
        .filter(|a| a.valid[T0])
        .map(|a| {
            let s = a.states[T0];
            Seen {
                class: a.class,
                gap: s[0] as f64 - s[3] as f64 / 2.0 - front,
                y: s[1] as f64,
                vx: s[5] as f64,
                vy: s[6] as f64,
            }
        })
        .filter(|s| s.gap > -2.0 && s.gap < RANGE_M)
        .collect();
    let nearest = |f: &dyn Fn(&Seen) -> bool| -> Option<Seen> {
        seen.iter().filter(|s| f(s)).min_by(|a, b| a.gap.total_cmp(&b.gap)).copied()
    };
    let vru = |s: &Seen| matches!(s.class, AgentClass::Pedestrian | AgentClass::Cyclist);
    let in_lane = |s: &Seen| s.y.abs() < LANE_HALF_M + 0.5;
    // Moving towards our lane from beside it.
    let intruding = |s: &Seen| {
        !in_lane(s) && s.y.abs() < 3.0 * LANE_HALF_M && s.vy * s.y < 0.0 && s.vy.abs() > INTRUDE_MPS
    };

    let mut parts = vec![format!(
        "ego at {:.0} m/s{}",
        v,
        if accel < -0.7 {
            ", braking"
        } else if accel > 0.7 {
            ", speeding up"
        } else {
            ""
        }
    )];
    let lead = nearest(&|s| in_lane(s) && s.gap > 0.0 && !vru(s));
    let cut = nearest(&|s| intruding(s) && s.gap > 0.0 && s.gap < 40.0 && !vru(s));
    let person = nearest(&|s| {
        vru(s) && s.gap > -1.0 && s.gap < 40.0 && (in_lane(s) || intruding(s) || s.y.abs() < 4.0)
    });
    let closing = |s: &Seen| v - s.vx;
    if let Some(l) = lead {
        let speed = l.vx.hypot(l.vy);
        let motion = if l.class == AgentClass::Static || speed < STOPPED_MPS {
            "stopped".to_string()
        } else if closing(&l) > 1.0 {
            format!("closing at {:.0} m/s", closing(&l))
        } else if closing(&l) < -1.0 {
            "pulling away".to_string()
        } else {
            "at our speed".to_string()
        };
        parts.push(format!("{} {:.0} m ahead in our lane, {motion}", what(l.class), l.gap.max(0.0)));
    }
    if let Some(c) = cut {
        parts.push(format!(
            "{} on the {} {:.0} m ahead moving into our lane",
            what(c.class),
            side(c.y),
            c.gap
        ));
    }
    if let Some(p) = person {
        let where_ = if in_lane(&p) { "in our lane".to_string() } else { format!("on the {}", side(p.y)) };
        let moving = if intruding(&p) { ", moving towards our lane" } else { "" };
        parts.push(format!("{} {:.0} m ahead {where_}{moving}", what(p.class), p.gap.max(0.0)));
    }
    if lead.is_none() && cut.is_none() && person.is_none() {
        parts.push("lane ahead is clear".into());
    }

    // The decision, by rule from the above.
    let ttc = |s: &Seen| if closing(s) > 0.1 { s.gap.max(0.0) / closing(s) } else { f64::INFINITY };
    let decision = if lead.is_some_and(|l| {
        (l.class == AgentClass::Static || l.vx.hypot(l.vy) < STOPPED_MPS) && l.gap < 2.0 * v + 10.0
    }) {
        "stop behind it"
    } else if person.is_some_and(|p| in_lane(&p) || intruding(&p)) {
        "slow down and yield"
    } else if cut.is_some_and(|c| c.gap < v + 10.0) || lead.is_some_and(|l| ttc(&l) < TTC_SLOW_S) {
        "slow down"
    } else if lead.is_some_and(|l| l.gap < 2.0 * v + 5.0) {
        "keep a safe headway"
    } else {
        "keep speed and keep lane"
    };
    format!("{}: {decision}", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::clip::{AgentTrack, STEPS};
    use crate::text::consistency::{decision, Speed};

    fn agent(class: AgentClass, x: f32, y: f32, vx: f32, vy: f32) -> AgentTrack {
        AgentTrack { class, states: vec![[x, y, 0.0, 4.5, 1.9, vx, vy]; STEPS], valid: vec![true; STEPS] }
    }

    fn clip_with(v: f32, agents: Vec<AgentTrack>) -> Clip {
        let mut c = crate::data::fixtures::toy_clip("obs", v, 0.0, None);
        c.agents = agents;
        c
    }

    #[test]
    fn says_what_is_seen_and_decides_by_rule() {
        let front = crate::geometry::EgoBox::default().front() as f32;
        // A lead 20 m ahead at 5 m/s while we drive 12 m/s: closing at 7, TTC ≈ 3 s.
        let c = clip_with(12.0, vec![agent(AgentClass::Vehicle, 20.0 + front + 2.25, 0.2, 5.0, 0.0)]);
        let t = describe(&c);
        assert_eq!(t, "ego at 12 m/s, vehicle 20 m ahead in our lane, closing at 7 m/s: slow down", "{t}");
        assert_eq!(decision(&t).speed, Some(Speed::Slow));
        // A pedestrian stepping into our lane from the right.
        let c = clip_with(8.0, vec![agent(AgentClass::Pedestrian, 15.0, -3.0, 0.0, 1.2)]);
        let t = describe(&c);
        assert!(t.contains("pedestrian") && t.contains("on the right, moving towards our lane"), "{t}");
        assert!(t.ends_with("slow down and yield"), "{t}");
        // Nobody around.
        let c = clip_with(15.0, vec![]);
        assert_eq!(describe(&c), "ego at 15 m/s, lane ahead is clear: keep speed and keep lane");
        // A stopped car ahead.
        let c = clip_with(10.0, vec![agent(AgentClass::Vehicle, 25.0, 0.0, 0.0, 0.0)]);
        assert!(describe(&c).ends_with("stop behind it"));
    }

    /// Nothing after t0 and nothing hidden can change the text: rewrite the whole future (ego
    /// and agents) and the scripted rationale, and the description stays the same.
    #[test]
    fn reads_nothing_after_t0() {
        let mut c = crate::data::fixtures::toy_clip("obs", 10.0, 0.0, None);
        let before = describe(&c);
        for p in c.ego_future.iter_mut() {
            p[1] += 5.0;
        }
        for a in c.agents.iter_mut() {
            for k in T0 + 1..STEPS {
                a.states[k][0] -= 30.0;
                a.states[k][6] = 3.0;
                a.valid[k] = !a.valid[k];
            }
        }
        c.rationale = Some("vehicle cuts in 9 m ahead, ease off to restore the gap".into());
        assert_eq!(describe(&c), before);
        assert_eq!(rationale(&c, RationaleSource::Observable).as_deref(), Some(before.as_str()));
        assert_eq!(
            rationale(&c, RationaleSource::Scripted).as_deref(),
            Some("vehicle cuts in 9 m ahead, ease off to restore the gap")
        );
    }
}
