//! Bird's-eye view of a clip in rig(t0): drivable area, agent boxes at t0 with faded history
//! and future, the ego's history and ground-truth future, and extra trajectories (proposals,
//! predictions) in caller-chosen colours. Forward (x) points up, left (y) points left.
use crate::data::clip::{AgentClass, Clip, STEPS, T0};
use crate::geometry::{OrientedBox, Pose2};

use super::canvas::{text_width, Canvas};

/// An extra trajectory to overlay (a proposal, a prediction), in rig(t0).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub label: String,
    pub color: [u8; 3],
    pub poses: Vec<Pose2>,
}

pub const BACKGROUND: [u8; 3] = [236, 239, 230];
pub const ROAD: [u8; 3] = [196, 197, 202];
pub const EGO: [u8; 3] = [0, 128, 120];
pub const EGO_HISTORY: [u8; 3] = [70, 70, 80];
pub const GT_FUTURE: [u8; 3] = [20, 160, 50];
pub(super) const INK: [u8; 3] = [30, 30, 34];

pub fn class_color(c: AgentClass) -> [u8; 3] {
    match c {
        AgentClass::Vehicle => [50, 110, 220],
        AgentClass::Truck => [120, 80, 190],
        AgentClass::Pedestrian => [225, 50, 40],
        AgentClass::Cyclist => [240, 140, 0],
        AgentClass::Static => [110, 110, 110],
        AgentClass::Other => [150, 140, 80],
    }
}

pub(super) fn faded(c: [u8; 3], t: f32) -> [u8; 3] {
    c.map(|x| (x as f32 + (255.0 - x as f32) * t).round() as u8)
}

/// Metres → pixels: rig (x, y) lands at (ox − y·scale, oy − x·scale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevFrame {
    pub scale: f64,
    pub ox: f64,
    pub oy: f64,
}

impl BevFrame {
    pub fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        (self.ox - y * self.scale, self.oy - x * self.scale)
    }

    /// Fit the ego's past and future, the overlays and a minimum window (15 m behind, 45 m
    /// ahead, ±20 m) into a `w × h` panel, keeping metres square.
    pub fn fit(clip: &Clip, overlays: &[Trajectory], w: usize, h: usize) -> Self {
        let (mut x0, mut x1, mut y0, mut y1) = (-15.0f64, 45.0f64, -20.0f64, 20.0f64);
        let pts = clip
            .history_poses()
            .into_iter()
            .chain(clip.future_poses())
            .chain(overlays.iter().flat_map(|o| o.poses.iter().copied()));
        for p in pts.filter(|p| p.x.is_finite() && p.y.is_finite()) {
            x0 = x0.min(p.x - 8.0);
            x1 = x1.max(p.x + 8.0);
            y0 = y0.min(p.y - 8.0);
            y1 = y1.max(p.y + 8.0);
        }
        let scale = (w as f64 / (y1 - y0)).min(h as f64 / (x1 - x0));
        // Centre the content box in the panel.
        let ox = w as f64 / 2.0 + (y0 + y1) / 2.0 * scale;
        let oy = h as f64 / 2.0 + (x0 + x1) / 2.0 * scale;
        BevFrame { scale, ox, oy }
    }
}

pub(super) fn box_px(f: &BevFrame, b: &OrientedBox) -> Vec<(f64, f64)> {
    b.corners().iter().map(|&(x, y)| f.to_px(x, y)).collect()
}

pub(super) fn outline(c: &mut Canvas, pts: &[(f64, f64)], width: f64, color: [u8; 3]) {
    let mut closed = pts.to_vec();
    closed.push(pts[0]);
    c.polyline(&closed, width, color);
}

/// A filled box with a dark outline and a heading tick from the centre to the front.
pub(super) fn draw_box(c: &mut Canvas, f: &BevFrame, b: &OrientedBox, fill: [u8; 3]) {
    let pts = box_px(f, b);
    c.fill_polygon(std::slice::from_ref(&pts), fill, 1.0);
    outline(c, &pts, 1.0, INK);
    let (s, co) = b.yaw.sin_cos();
    let centre = f.to_px(b.cx, b.cy);
    let front = f.to_px(b.cx + co * b.length / 2.0, b.cy + s * b.length / 2.0);
    c.polyline(&[centre, front], 1.0, INK);
}

/// The clip's drivable area (when it has a map).
pub(super) fn draw_map(c: &mut Canvas, clip: &Clip, f: &BevFrame) {
    for p in clip.map.iter().flat_map(|m| &m.polygons) {
        let rings: Vec<Vec<(f64, f64)>> = std::iter::once(&p.exterior)
            .chain(&p.holes)
            .map(|r| r.iter().map(|&(x, y)| f.to_px(x, y)).collect())
            .collect();
        c.fill_polygon(&rings, ROAD, 1.0);
    }
}

/// Draw the BEV of `clip` on a `w × h` canvas; returns the canvas and its metric frame.
pub fn bev_plot(clip: &Clip, overlays: &[Trajectory], w: usize, h: usize) -> (Canvas, BevFrame) {
    let f = BevFrame::fit(clip, overlays, w, h);
    let mut c = Canvas::new(w, h, BACKGROUND);
    draw_map(&mut c, clip, &f);
    // Agents: faded past and future centre tracks and future boxes, then the t0 box on top.
    for a in &clip.agents {
        let col = class_color(a.class);
        let track = |range: std::ops::Range<usize>| -> Vec<(f64, f64)> {
            range
                .filter(|&t| a.valid[t])
                .map(|t| f.to_px(a.states[t][0] as f64, a.states[t][1] as f64))
                .collect()
        };
        c.polyline(&track(0..T0 + 1), 2.0, faded(col, 0.55));
        c.polyline(&track(T0..STEPS), 1.0, faded(col, 0.45));
        for t in (T0 + 20..STEPS).step_by(20) {
            if let Some(b) = a.box_at(t) {
                outline(&mut c, &box_px(&f, &b), 1.0, faded(col, 0.5));
            }
        }
    }
    for a in &clip.agents {
        if let Some(b) = a.box_at(T0) {
            draw_box(&mut c, &f, &b, class_color(a.class));
        }
    }
    // Ego: history, the ground-truth future with 1 s dots, overlays, then the ego box.
    let hist: Vec<(f64, f64)> = clip.history_poses().iter().map(|p| f.to_px(p.x, p.y)).collect();
    c.polyline(&hist, 3.0, EGO_HISTORY);
    let fut: Vec<(f64, f64)> =
        std::iter::once(Pose2::IDENTITY).chain(clip.future_poses()).map(|p| f.to_px(p.x, p.y)).collect();
    c.polyline(&fut, 3.0, GT_FUTURE);
    for p in fut.iter().skip(10).step_by(10) {
        c.disc(p.0, p.1, 3.5, GT_FUTURE, 1.0);
    }
    for o in overlays {
        let pts: Vec<(f64, f64)> = std::iter::once(Pose2::IDENTITY)
            .chain(o.poses.iter().copied())
            .map(|p| f.to_px(p.x, p.y))
            .collect();
        c.polyline(&pts, 2.0, o.color);
    }
    let ego = clip.ego_dims.footprint(&Pose2::IDENTITY);
    draw_box(&mut c, &f, &ego, EGO);
    legend(&mut c, &f, overlays);
    (c, f)
}

/// Legend (top-left) and a 10 m scale bar (bottom-left).
fn legend(c: &mut Canvas, f: &BevFrame, overlays: &[Trajectory]) {
    let entries = vec![("ego", EGO), ("history", EGO_HISTORY), ("gt future (1 s dots)", GT_FUTURE)];
    legend_with(c, f, entries, overlays);
}

/// [`legend`] with its own fixed entries first.
pub(super) fn legend_with<'a>(
    c: &mut Canvas,
    f: &BevFrame,
    mut entries: Vec<(&'a str, [u8; 3])>,
    overlays: &'a [Trajectory],
) {
    // Unlabelled overlays (e.g. the other samples of one labelled group) get no entry of their own.
    entries.extend(overlays.iter().filter(|o| !o.label.is_empty()).map(|o| (o.label.as_str(), o.color)));
    let wmax = entries.iter().map(|e| text_width(e.0, 1)).max().unwrap_or(0);
    c.fill_rect(4, 4, wmax + 24, entries.len() as i64 * 11 + 6, [255, 255, 255], 0.8);
    for (k, (label, col)) in entries.iter().enumerate() {
        let y = 8 + k as i64 * 11;
        c.fill_rect(8, y + 1, 10, 5, *col, 1.0);
        c.text(22, y, label, 1, INK);
    }
    let bar = (10.0 * f.scale).round() as i64;
    let y = c.height as i64 - 12;
    c.fill_rect(8, y, bar, 3, INK, 1.0);
    c.text(12 + bar, y - 3, "10 m", 1, INK);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;

    #[test]
    fn bev_draws_agents_ego_and_overlays_where_they_are() {
        let clip = toy_clip("c0", 8.0, 0.0, None);
        let curve: Vec<Pose2> =
            (1..=64).map(|i| Pose2::new(i as f64 * 0.5, -(i as f64 * 0.15), 0.0)).collect();
        let overlay = Trajectory { label: "proposal".into(), color: [200, 0, 200], poses: curve.clone() };
        let (c, f) = bev_plot(&clip, std::slice::from_ref(&overlay), 300, 400);
        let at = |x: f64, y: f64| {
            let (u, v) = f.to_px(x, y);
            c.get(u as usize, v as usize)
        };
        // The lead vehicle's t0 box is centred 20 m ahead, 3 m into its 4.5 m length; the
        // pedestrian stands at (30, 7.15); the ego box at the origin.
        assert_eq!(at(18.5, 0.5), class_color(AgentClass::Vehicle));
        let ped = clip.agents[1].states[T0];
        assert_eq!(at(ped[0] as f64 + 0.1, ped[1] as f64 - 0.1), class_color(AgentClass::Pedestrian));
        assert_eq!(at(2.5, 0.6), EGO);
        // The ground truth drives straight at 8 m/s: 6.4 s later it is 51.2 m ahead.
        assert_eq!(at(45.0, 0.0), GT_FUTURE);
        assert_eq!(at(20.0, -3.0), ROAD);
        assert_eq!(at(20.0, -12.0), BACKGROUND);
        let p = curve[50];
        assert_eq!(at(p.x, p.y), [200, 0, 200]);
        // Forward is up and left is left.
        assert!(f.to_px(10.0, 0.0).1 < f.to_px(0.0, 0.0).1);
        assert!(f.to_px(0.0, 5.0).0 < f.to_px(0.0, 0.0).0);
    }
}
