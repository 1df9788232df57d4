//! Rule-based consistency between a rationale's decision words and a trajectory (the paper's
//! "text says go left, action turns right" misalignment, §4.3, made a number).
//!
//! A rationale is read for at most one **speed** claim and one **lateral** claim:
//!
//! | claim | words (lower-case, whole words) |
//! |---|---|
//! | stop | `stop` not followed by `line` ("stop behind it", "brake to a stop", "stop at …") |
//! | slow | `slow down`, `ease off`, `yield`, `brake`, `decelerate` |
//! | accelerate | `accelerate`, `speed up` |
//! | keep speed | `keep distance`, `keep a safe headway`, `keep speed`, `maintain` |
//! | turn left / right | `turn left` / `turn right` |
//! | change lane left / right | `change` or `merge` with `left` / `right` within the next 4 words |
//! | nudge left / right | `nudge` with `left` / `right` within the next 3 words |
//! | keep lane / straight | `keep lane`, `stay in lane`, `go straight`, `straight through` |
//!
//! (speed: stop > slow > accelerate > keep; lateral: turn > change > nudge > straight.)
//!
//! The trajectory (64 poses at 10 Hz in rig(t0)) is summarised by its 1 s moving-average speeds
//! m_k (from the step displacements; v0 = the ego speed at t0), its final heading ψ_64, and its
//! lateral offsets d_i from a reference path that follows the trajectory's heading only while it
//! moves monotonically towards ψ_64 (ψ_ref = min(running max ψ, ψ_64) for ψ_64 ≥ 0, mirrored
//! otherwise): a curve of any shape is its own reference (d = 0), while the heading excursion
//! that goes out and comes back — a lane change or a nudge — shows up as offset. The thresholds:
//!
//! | claim | holds when |
//! |---|---|
//! | stop | min m_k < 0.5 m/s |
//! | slow | min m_k ≤ v0 − max(1 m/s, 15 % v0) (a stop is also slowing) |
//! | accelerate | max m_k ≥ v0 + max(1 m/s, 10 % v0) |
//! | keep speed | every m_k within v0 ± max(2 m/s, 25 % v0) and min m_k ≥ 0.5 m/s |
//! | turn left / right | ψ_64 ≥ +0.5 rad / ≤ −0.5 rad (≈ 29°) |
//! | change lane left / right | d_64 ≥ +1.5 m / ≤ −1.5 m and \|ψ_64\| < 0.5 rad |
//! | nudge left / right | max d_i ≥ +0.4 m / min d_i ≤ −0.4 m |
//! | keep lane / straight | \|ψ_64\| < 0.5 rad and every \|d_i\| < 1.5 m |
//!
//! A sample is consistent when every claim its text makes holds; samples whose text makes no
//! claim are counted apart. The same rules run on the dataset's own rationales against the
//! expert trajectories (`gt_consistency`), which says how far the rules themselves can be trusted.

use serde::{Deserialize, Serialize};

use crate::data::clip::{Clip, DT, T0};
use crate::geometry::Pose2;

pub const STOP_SPEED: f64 = 0.5;
pub const TURN_YAW: f64 = 0.5;
pub const CHANGE_OFFSET: f64 = 1.5;
pub const NUDGE_OFFSET: f64 = 0.4;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Speed {
    Stop,
    Slow,
    Accelerate,
    Keep,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lateral {
    TurnLeft,
    TurnRight,
    ChangeLeft,
    ChangeRight,
    NudgeLeft,
    NudgeRight,
    Straight,
}

/// What a rationale claims.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Decision {
    pub speed: Option<Speed>,
    pub lateral: Option<Lateral>,
}

fn words(text: &str) -> Vec<String> {
    text.to_lowercase()
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(String::from)
        .collect()
}

fn has(w: &[String], phrase: &[&str]) -> bool {
    w.windows(phrase.len()).any(|win| win.iter().zip(phrase).all(|(a, b)| a == b))
}

/// `left` / `right` within `within` words after any occurrence of `verb`.
fn side_after(w: &[String], verbs: &[&str], within: usize) -> Option<bool> {
    for (i, x) in w.iter().enumerate() {
        if verbs.contains(&x.as_str()) {
            for y in w.iter().skip(i + 1).take(within) {
                match y.as_str() {
                    "left" => return Some(true),
                    "right" => return Some(false),
                    _ => {}
                }
            }
        }
    }
    None
}

/// The claims of a rationale.
pub fn decision(text: &str) -> Decision {
    let w = words(text);
    let stop = w.iter().enumerate().any(|(i, x)| x == "stop" && w.get(i + 1).is_none_or(|n| n != "line"));
    let speed = if stop {
        Some(Speed::Stop)
    } else if has(&w, &["slow", "down"])
        || has(&w, &["ease", "off"])
        || ["yield", "brake", "decelerate"].iter().any(|k| has(&w, &[k]))
    {
        Some(Speed::Slow)
    } else if has(&w, &["accelerate"]) || has(&w, &["speed", "up"]) {
        Some(Speed::Accelerate)
    } else if has(&w, &["keep", "distance"])
        || has(&w, &["keep", "a", "safe", "headway"])
        || has(&w, &["keep", "speed"])
        || has(&w, &["maintain"])
    {
        Some(Speed::Keep)
    } else {
        None
    };
    let pick = |left: bool, l: Lateral, r: Lateral| if left { l } else { r };
    let lateral = if has(&w, &["turn", "left"]) {
        Some(Lateral::TurnLeft)
    } else if has(&w, &["turn", "right"]) {
        Some(Lateral::TurnRight)
    } else if let Some(left) = side_after(&w, &["change", "merge"], 4) {
        Some(pick(left, Lateral::ChangeLeft, Lateral::ChangeRight))
    } else if let Some(left) = side_after(&w, &["nudge"], 3) {
        Some(pick(left, Lateral::NudgeLeft, Lateral::NudgeRight))
    } else if has(&w, &["keep", "lane"])
        || has(&w, &["stay", "in", "lane"])
        || has(&w, &["go", "straight"])
        || has(&w, &["straight", "through"])
    {
        Some(Lateral::Straight)
    } else {
        None
    };
    Decision { speed, lateral }
}

/// The trajectory quantities the rules read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    pub v0: f64,
    /// Min / max of the 1 s moving-average speed.
    pub v_min: f64,
    pub v_max: f64,
    pub yaw_end: f64,
    /// Lateral offsets from the monotone-heading reference path: at the end, min and max.
    pub d_end: f64,
    pub d_min: f64,
    pub d_max: f64,
}

impl Motion {
    /// `poses` at t0 + 0.1 … in rig(t0); `v0` the speed at t0 (m/s).
    pub fn of(poses: &[Pose2], v0: f64) -> Motion {
        let mut prev = Pose2::IDENTITY;
        let mut speeds = Vec::with_capacity(poses.len());
        let mut s = Vec::with_capacity(poses.len());
        let mut acc = 0.0;
        for p in poses {
            let step = (p.x - prev.x).hypot(p.y - prev.y);
            acc += step;
            speeds.push(step / DT);
            s.push(acc);
            prev = *p;
        }
        let win = (1.0 / DT).round() as usize;
        let means: Vec<f64> = if speeds.len() >= win {
            speeds.windows(win).map(|w| w.iter().sum::<f64>() / win as f64).collect()
        } else {
            vec![speeds.iter().sum::<f64>() / speeds.len().max(1) as f64]
        };
        let yaw_end = poses.last().map_or(0.0, |p| p.yaw);
        // Reference heading: the monotone part of the heading's way to ψ_end (starting at 0).
        let mut env = 0f64;
        let (mut rx, mut ry) = (0.0, 0.0);
        let mut last_s = 0.0;
        let offsets: Vec<f64> = poses
            .iter()
            .zip(&s)
            .map(|(p, &si)| {
                let r = if yaw_end >= 0.0 {
                    env = env.max(p.yaw);
                    env.min(yaw_end)
                } else {
                    env = env.min(p.yaw);
                    env.max(yaw_end)
                };
                let ds = si - last_s;
                last_s = si;
                rx += ds * r.cos();
                ry += ds * r.sin();
                // Signed distance along the reference's left normal.
                (p.x - rx) * -r.sin() + (p.y - ry) * r.cos()
            })
            .collect();
        Motion {
            v0,
            v_min: means.iter().copied().fold(f64::INFINITY, f64::min),
            v_max: means.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            yaw_end,
            d_end: offsets.last().copied().unwrap_or(0.0),
            d_min: offsets.iter().copied().fold(0.0, f64::min),
            d_max: offsets.iter().copied().fold(0.0, f64::max),
        }
    }

    pub fn speed_holds(&self, c: Speed) -> bool {
        let v0 = self.v0;
        match c {
            Speed::Stop => self.v_min < STOP_SPEED,
            Speed::Slow => self.v_min < STOP_SPEED || self.v_min <= v0 - (0.15 * v0).max(1.0),
            Speed::Accelerate => self.v_max >= v0 + (0.10 * v0).max(1.0),
            Speed::Keep => {
                let tol = (0.25 * v0).max(2.0);
                self.v_min >= STOP_SPEED && self.v_min >= v0 - tol && self.v_max <= v0 + tol
            }
        }
    }

    pub fn lateral_holds(&self, c: Lateral) -> bool {
        let no_turn = self.yaw_end.abs() < TURN_YAW;
        match c {
            Lateral::TurnLeft => self.yaw_end >= TURN_YAW,
            Lateral::TurnRight => self.yaw_end <= -TURN_YAW,
            Lateral::ChangeLeft => no_turn && self.d_end >= CHANGE_OFFSET,
            Lateral::ChangeRight => no_turn && self.d_end <= -CHANGE_OFFSET,
            Lateral::NudgeLeft => self.d_max >= NUDGE_OFFSET,
            Lateral::NudgeRight => self.d_min <= -NUDGE_OFFSET,
            Lateral::Straight => no_turn && self.d_max < CHANGE_OFFSET && self.d_min > -CHANGE_OFFSET,
        }
    }
}

/// One sample's verdict per claim (`None`: the text makes no such claim).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Verdict {
    pub speed: Option<bool>,
    pub lateral: Option<bool>,
}

impl Verdict {
    /// `None` when the text claims nothing; else whether every claim holds.
    pub fn consistent(&self) -> Option<bool> {
        match (self.speed, self.lateral) {
            (None, None) => None,
            (a, b) => Some(a.unwrap_or(true) && b.unwrap_or(true)),
        }
    }
}

pub fn check(text: &str, poses: &[Pose2], v0: f64) -> Verdict {
    let d = decision(text);
    let m = Motion::of(poses, v0);
    Verdict { speed: d.speed.map(|c| m.speed_holds(c)), lateral: d.lateral.map(|c| m.lateral_holds(c)) }
}

/// The ego speed at t0 (the history's last speed feature).
pub fn t0_speed(clip: &Clip) -> f64 {
    clip.ego_hist[T0][3] as f64
}

/// Consistency over a set of samples.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ConsistencySummary {
    pub samples: usize,
    /// Samples whose text claims something, and the fraction of them where every claim holds.
    pub with_claims: usize,
    pub consistency: Option<f64>,
    /// Per claim kind: how many samples claim it and the fraction that holds.
    pub speed_claims: usize,
    pub speed_consistency: Option<f64>,
    pub lateral_claims: usize,
    pub lateral_consistency: Option<f64>,
}

impl ConsistencySummary {
    pub fn of<'a>(v: impl IntoIterator<Item = &'a Verdict>) -> Self {
        let v: Vec<&Verdict> = v.into_iter().collect();
        let rate = |xs: Vec<bool>| -> (usize, Option<f64>) {
            let n = xs.len();
            (n, (n > 0).then(|| xs.iter().filter(|b| **b).count() as f64 / n as f64))
        };
        let (with_claims, consistency) = rate(v.iter().filter_map(|x| x.consistent()).collect());
        let (speed_claims, speed_consistency) = rate(v.iter().filter_map(|x| x.speed).collect());
        let (lateral_claims, lateral_consistency) = rate(v.iter().filter_map(|x| x.lateral).collect());
        Self {
            samples: v.len(),
            with_claims,
            consistency,
            speed_claims,
            speed_consistency,
            lateral_claims,
            lateral_consistency,
        }
    }

    pub fn line(&self) -> String {
        let pct = |x: Option<f64>| x.map_or("–".to_string(), |v| format!("{:.1} %", 100.0 * v));
        format!(
            "{} of {} samples make a claim; consistent {} (speed {} of {}, lateral {} of {})",
            self.with_claims,
            self.samples,
            pct(self.consistency),
            pct(self.speed_consistency),
            self.speed_claims,
            pct(self.lateral_consistency),
            self.lateral_claims
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 64 poses from speed profile `v(t)` and yaw-rate profile `w(t)` (t in s after t0), Euler.
    fn drive(v: impl Fn(f64) -> f64, w: impl Fn(f64) -> f64) -> Vec<Pose2> {
        let mut p = Pose2::IDENTITY;
        (1..=64)
            .map(|i| {
                let t = (i - 1) as f64 * DT;
                let yaw = p.yaw + w(t) * DT;
                p = Pose2::new(p.x + v(t) * DT * yaw.cos(), p.y + v(t) * DT * yaw.sin(), yaw);
                p
            })
            .collect()
    }

    /// A lane change of `dy` metres between 1 s and 4 s (cosine profile), at speed `v`.
    fn lane_change(v: f64, dy: f64) -> Vec<Pose2> {
        (1..=64)
            .map(|i| {
                let t = i as f64 * DT;
                let u = ((t - 1.0) / 3.0).clamp(0.0, 1.0);
                let y = dy * (1.0 - (std::f64::consts::PI * u).cos()) / 2.0;
                let vy = if (0.0..1.0).contains(&u) {
                    dy * std::f64::consts::PI / 6.0 * (std::f64::consts::PI * u).sin()
                } else {
                    0.0
                };
                Pose2::new(v * t, y, (vy / v).atan())
            })
            .collect()
    }

    #[test]
    fn reads_the_decision_words() {
        let d = |t: &str| decision(t);
        assert_eq!(
            d("lead vehicle 12 m ahead brakes to a stop, slow down and stop behind it").speed,
            Some(Speed::Stop)
        );
        assert_eq!(
            d("traffic light ahead is red, stop at the stop line 20 m ahead").speed,
            Some(Speed::Stop)
        );
        let g = d("waiting at the stop line, the light turns green: go straight through the intersection");
        assert_eq!(g, Decision { speed: None, lateral: Some(Lateral::Straight) });
        assert_eq!(
            d("pedestrian crossing the road 14 m ahead, slow down and yield").speed,
            Some(Speed::Slow)
        );
        assert_eq!(
            d("green light, slow down and turn right at the intersection"),
            Decision { speed: Some(Speed::Slow), lateral: Some(Lateral::TurnRight) }
        );
        assert_eq!(
            d("follow the lead vehicle, keep a safe headway and keep lane"),
            Decision { speed: Some(Speed::Keep), lateral: Some(Lateral::Straight) }
        );
        assert_eq!(
            d("slower vehicle 30 m ahead, change to the left lane to overtake").lateral,
            Some(Lateral::ChangeLeft)
        );
        assert_eq!(d("slower vehicle 30 m ahead, change to the left lane to overtake").speed, None);
        assert_eq!(d("merge left from the on-ramp into the gap").lateral, Some(Lateral::ChangeLeft));
        assert_eq!(d("parked car ahead, nudge left around it").lateral, Some(Lateral::NudgeLeft));
        assert_eq!(d("vehicle cuts in 9 m ahead, ease off to restore the gap").speed, Some(Speed::Slow));
        assert_eq!(
            d("slow vehicle moves out of our lane, accelerate to about 14 m/s").speed,
            Some(Speed::Accelerate)
        );
        assert_eq!(d("a sunny day"), Decision::default());
        assert_eq!(d("STOP!").speed, Some(Speed::Stop));
    }

    #[test]
    fn hand_made_trajectories() {
        let cruise = drive(|_| 10.0, |_| 0.0);
        let stop = drive(|t| (10.0 - 3.0 * t).max(0.0), |_| 0.0);
        let slow = drive(|t| (10.0 - 1.0 * t).max(6.0), |_| 0.0);
        let speed_up = drive(|t| 6.0 + t, |_| 0.0);
        let left_turn = drive(|_| 6.0, |t| if t < 4.0 { 0.4 } else { 0.0 }); // 1.6 rad
        let right_turn = drive(|_| 6.0, |t| if t < 4.0 { -0.4 } else { 0.0 });
        let curve = drive(|_| 10.0, |_| 0.06); // a gentle left curve: 0.38 rad over 64 m
        let change_left = lane_change(10.0, 3.5);
        let change_right = lane_change(10.0, -3.5);

        let ok = |t: &str, p: &[Pose2], v0: f64| check(t, p, v0).consistent();
        // Consistent pairs.
        assert_eq!(ok("stop behind it", &stop, 10.0), Some(true));
        assert_eq!(ok("slow down and yield", &slow, 10.0), Some(true));
        assert_eq!(ok("slow down and yield", &stop, 10.0), Some(true), "stopping is slowing");
        assert_eq!(ok("accelerate to 12 m/s", &speed_up, 6.0), Some(true));
        assert_eq!(ok("keep lane near 10 m/s", &cruise, 10.0), Some(true));
        assert_eq!(
            ok("follow the curving road, keep lane", &curve, 10.0),
            Some(true),
            "a curve is no lane change"
        );
        assert_eq!(
            ok(
                "slow down and turn left",
                &drive(|t| (8.0 - t).max(5.0), |t| if t < 4.0 { 0.4 } else { 0.0 }),
                8.0
            ),
            Some(true)
        );
        assert_eq!(ok("turn right at the intersection", &right_turn, 6.0), Some(true));
        assert_eq!(ok("change to the left lane to overtake", &change_left, 10.0), Some(true));
        assert_eq!(ok("change to the right lane", &change_right, 10.0), Some(true));
        // The paper's misalignments: the text says one thing, the trajectory does another.
        assert_eq!(ok("turn left at the intersection", &right_turn, 6.0), Some(false));
        assert_eq!(ok("turn left at the intersection", &cruise, 10.0), Some(false));
        assert_eq!(ok("change to the left lane", &change_right, 10.0), Some(false));
        assert_eq!(
            ok("keep lane near 10 m/s", &change_left, 10.0),
            Some(false),
            "a lane change is not keeping lane"
        );
        assert_eq!(ok("keep lane near 10 m/s", &left_turn, 6.0), Some(false));
        assert_eq!(ok("stop at the stop line", &cruise, 10.0), Some(false));
        assert_eq!(ok("stop at the stop line", &slow, 10.0), Some(false), "slowing is not stopping");
        assert_eq!(ok("slow down", &cruise, 10.0), Some(false));
        assert_eq!(ok("keep a safe headway", &stop, 10.0), Some(false));
        assert_eq!(ok("accelerate", &slow, 10.0), Some(false));
        // Speed right, direction wrong: inconsistent, and the verdict says which part failed.
        let v = check("slow down and turn left", &drive(|t| (8.0 - t).max(5.0), |_| -0.3), 8.0);
        assert_eq!(v, Verdict { speed: Some(true), lateral: Some(false) });
        assert_eq!(ok("a sunny day", &cruise, 10.0), None);
        let m = Motion::of(&curve, 10.0);
        assert!(m.d_max.abs() < 0.3 && m.d_min.abs() < 0.3, "{m:?}");
        let m = Motion::of(&change_left, 10.0);
        assert!((m.d_end - 3.5).abs() < 0.2, "{m:?}");
    }

    #[test]
    fn summary_counts() {
        let v = [
            Verdict { speed: Some(true), lateral: None },
            Verdict { speed: Some(false), lateral: Some(true) },
            Verdict::default(),
            Verdict { speed: None, lateral: Some(true) },
        ];
        let s = ConsistencySummary::of(&v);
        assert_eq!((s.samples, s.with_claims, s.speed_claims, s.lateral_claims), (4, 3, 2, 2));
        assert!((s.consistency.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!((s.speed_consistency, s.lateral_consistency), (Some(0.5), Some(1.0)));
    }
}
