//! Planar geometry in the rig frame: SE(2) poses, Δ-poses, oriented boxes, polygons.
//!
//! Conventions (ARCHITECTURE.md): x forward, y left, yaw counter-clockwise, metres and radians.
//! A Δ-pose is the motion from step i−1 to step i expressed in the ego frame of step i−1;
//! trajectories are decoded by composing Δ-poses from the t0 pose.

use serde::{Deserialize, Serialize};

/// Wrap an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = a % two_pi;
    if r <= -std::f64::consts::PI {
        r += two_pi;
    } else if r > std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// An SE(2) pose (or a Δ-pose: the same group element read as a local increment).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose2 {
    pub const IDENTITY: Pose2 = Pose2 { x: 0.0, y: 0.0, yaw: 0.0 };

    pub fn new(x: f64, y: f64, yaw: f64) -> Self {
        Self { x, y, yaw }
    }

    /// `self ∘ other`: apply `other` expressed in `self`'s frame.
    pub fn compose(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        Pose2 {
            x: self.x + c * other.x - s * other.y,
            y: self.y + s * other.x + c * other.y,
            yaw: wrap_angle(self.yaw + other.yaw),
        }
    }

    pub fn inverse(&self) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        Pose2 { x: -(c * self.x + s * self.y), y: s * self.x - c * self.y, yaw: wrap_angle(-self.yaw) }
    }

    /// The Δ-pose taking `self` to `next`, in `self`'s frame: `self⁻¹ ∘ next`.
    pub fn delta_to(&self, next: &Pose2) -> Pose2 {
        self.inverse().compose(next)
    }

    /// A world point expressed in this pose's frame.
    pub fn to_local(&self, px: f64, py: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (px - self.x, py - self.y);
        (c * dx + s * dy, -s * dx + c * dy)
    }

    /// A point in this pose's frame expressed in the parent frame.
    pub fn to_world(&self, lx: f64, ly: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (self.x + c * lx - s * ly, self.y + s * lx + c * ly)
    }
}

/// Δ-poses between consecutive poses, starting from `start`: `out[i] = p[i-1]⁻¹ p[i]`, p[-1]=start.
pub fn deltas(start: &Pose2, poses: &[Pose2]) -> Vec<Pose2> {
    let mut prev = *start;
    poses
        .iter()
        .map(|p| {
            let d = prev.delta_to(p);
            prev = *p;
            d
        })
        .collect()
}

/// Integrate Δ-poses from `start` by composition.
pub fn integrate(start: &Pose2, deltas: &[Pose2]) -> Vec<Pose2> {
    let mut cur = *start;
    deltas
        .iter()
        .map(|d| {
            cur = cur.compose(d);
            cur
        })
        .collect()
}

/// ADE (m): mean XY distance over corresponding steps (the shorter length; 0 for none). The one
/// definition behind the metric, the GRPO reward, reasoning horizons and codebook reconstruction.
pub fn ade(pred: &[Pose2], gt: &[Pose2]) -> f64 {
    let n = pred.len().min(gt.len()).max(1);
    pred.iter().zip(gt).map(|(p, g)| (p.x - g.x).hypot(p.y - g.y)).sum::<f64>() / n as f64
}

/// An oriented rectangle: centre, heading, length along heading, width across.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub cx: f64,
    pub cy: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

/// The ego vehicle's footprint relative to its rear axle, which is where its pose is. Defaults
/// follow NAVSIM's ego box: 5.176 × 2.297 m, centre 1.461 m ahead of the rear axle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EgoBox {
    /// Footprint length (m).
    pub length: f64,
    /// Footprint width (m).
    pub width: f64,
    /// Distance from the rear axle forward to the footprint's centre (m).
    pub rear_axle_to_center: f64,
}

impl Default for EgoBox {
    fn default() -> Self {
        Self { length: 5.176, width: 2.297, rear_axle_to_center: 1.461 }
    }
}

impl EgoBox {
    /// The footprint at a rear-axle pose.
    pub fn footprint(&self, pose: &Pose2) -> OrientedBox {
        let (cx, cy) = pose.to_world(self.rear_axle_to_center, 0.0);
        OrientedBox { cx, cy, yaw: pose.yaw, length: self.length, width: self.width }
    }

    /// Distance from the rear axle to the front bumper.
    pub fn front(&self) -> f64 {
        self.rear_axle_to_center + self.length / 2.0
    }

    /// Whether two boxes agree to within 1 mm in every dimension (boxes read from f32 shards
    /// carry rounding that is not a real difference).
    pub fn same_as(&self, o: &EgoBox) -> bool {
        (self.length - o.length).abs() <= 1e-3
            && (self.width - o.width).abs() <= 1e-3
            && (self.rear_axle_to_center - o.rear_axle_to_center).abs() <= 1e-3
    }
}

impl std::fmt::Display for EgoBox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.3} × {:.3} m, centre {:.3} m ahead of the rear axle",
            self.length, self.width, self.rear_axle_to_center
        )
    }
}

impl OrientedBox {
    /// Corners in order front-left, rear-left, rear-right, front-right (counter-clockwise).
    pub fn corners(&self) -> [(f64, f64); 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let p = |lx: f64, ly: f64| (self.cx + c * lx - s * ly, self.cy + s * lx + c * ly);
        [p(hl, hw), p(-hl, hw), p(-hl, -hw), p(hl, -hw)]
    }

    /// Radius of the circle through the corners.
    pub fn circumradius(&self) -> f64 {
        0.5 * self.length.hypot(self.width)
    }

    /// Separating-axis test for two oriented rectangles (touching counts as overlap, as shapely's
    /// `intersects`). Boxes whose circumscribed circles are apart are rejected before any trig.
    pub fn overlaps(&self, other: &OrientedBox) -> bool {
        let (dx, dy) = (other.cx - self.cx, other.cy - self.cy);
        let r = self.circumradius() + other.circumradius();
        // The relative slack keeps the cheap reject strictly conservative under rounding.
        if dx * dx + dy * dy > r * r * (1.0 + 1e-9) {
            return false;
        }
        let (sa, ca) = self.yaw.sin_cos();
        let (sb, cb) = other.yaw.sin_cos();
        let (ha, wa) = (self.length / 2.0, self.width / 2.0);
        let (hb, wb) = (other.length / 2.0, other.width / 2.0);
        for (ux, uy) in [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)] {
            // Half-extent of each box along the axis vs the distance of the centres along it.
            let pa = ha * (ca * ux + sa * uy).abs() + wa * (-sa * ux + ca * uy).abs();
            let pb = hb * (cb * ux + sb * uy).abs() + wb * (-sb * ux + cb * uy).abs();
            if (dx * ux + dy * uy).abs() > pa + pb {
                return false;
            }
        }
        true
    }
}

/// A polygon with holes: `exterior` and each hole are closed rings given without repeating the
/// first vertex.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Polygon {
    pub exterior: Vec<(f64, f64)>,
    pub holes: Vec<Vec<(f64, f64)>>,
}

/// Even-odd ray casting; points on the boundary count as inside (shapely `covers`).
fn ring_contains(ring: &[(f64, f64)], px: f64, py: f64) -> bool {
    let n = ring.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (xi, yi) = ring[i];
        let (xj, yj) = ring[j];
        // On-segment check (boundary counts as covered).
        let cross = (xj - xi) * (py - yi) - (yj - yi) * (px - xi);
        if cross.abs() <= 1e-12 * (1.0 + (xj - xi).abs() + (yj - yi).abs())
            && px >= xi.min(xj) - 1e-12
            && px <= xi.max(xj) + 1e-12
            && py >= yi.min(yj) - 1e-12
            && py <= yi.max(yj) + 1e-12
        {
            return true;
        }
        if (yi > py) != (yj > py) && px < (xj - xi) * (py - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

impl Polygon {
    pub fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Self {
        Polygon { exterior: vec![(x0, y0), (x1, y0), (x1, y1), (x0, y1)], holes: vec![] }
    }

    /// True when the point is in the exterior ring (or on its boundary) and not strictly inside a hole.
    pub fn covers(&self, px: f64, py: f64) -> bool {
        if !ring_contains(&self.exterior, px, py) {
            return false;
        }
        !self.holes.iter().any(|h| strictly_inside(h, px, py))
    }

    /// Axis-aligned bounds (xmin, ymin, xmax, ymax).
    pub fn bounds(&self) -> (f64, f64, f64, f64) {
        self.exterior.iter().fold(
            (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY),
            |(a, b, c, d), &(x, y)| (a.min(x), b.min(y), c.max(x), d.max(y)),
        )
    }

    /// Transform every vertex by `f`.
    pub fn map(&self, f: impl Fn(f64, f64) -> (f64, f64)) -> Polygon {
        Polygon {
            exterior: self.exterior.iter().map(|&(x, y)| f(x, y)).collect(),
            holes: self.holes.iter().map(|h| h.iter().map(|&(x, y)| f(x, y)).collect()).collect(),
        }
    }
}

fn strictly_inside(ring: &[(f64, f64)], px: f64, py: f64) -> bool {
    // Inside and not on the boundary: a point on a hole's edge is still covered by the polygon.
    let n = ring.len();
    for i in 0..n {
        let (xi, yi) = ring[i];
        let (xj, yj) = ring[(i + 1) % n];
        let cross = (xj - xi) * (py - yi) - (yj - yi) * (px - xi);
        if cross.abs() <= 1e-12 * (1.0 + (xj - xi).abs() + (yj - yi).abs())
            && px >= xi.min(xj) - 1e-12
            && px <= xi.max(xj) + 1e-12
            && py >= yi.min(yj) - 1e-12
            && py <= yi.max(yj) + 1e-12
        {
            return false;
        }
    }
    ring_contains(ring, px, py)
}

/// A drivable area: the union of its polygons.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct DrivableArea {
    pub polygons: Vec<Polygon>,
}

impl DrivableArea {
    pub fn covers(&self, px: f64, py: f64) -> bool {
        self.polygons.iter().any(|p| p.covers(px, py))
    }

    /// True when every corner of the box is covered (NAVSIM DAC: no tolerance).
    pub fn covers_box(&self, b: &OrientedBox) -> bool {
        b.corners().iter().all(|&(x, y)| self.covers(x, y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn close(a: &Pose2, b: &Pose2) -> bool {
        (a.x - b.x).abs() < 1e-9 && (a.y - b.y).abs() < 1e-9 && wrap_angle(a.yaw - b.yaw).abs() < 1e-9
    }

    #[test]
    fn compose_inverse_round_trip() {
        let poses = [Pose2::new(1.0, 2.0, 0.3), Pose2::new(-4.0, 0.5, -2.9), Pose2::new(0.0, 0.0, PI)];
        for a in &poses {
            assert!(close(&a.compose(&a.inverse()), &Pose2::IDENTITY));
            assert!(close(&a.inverse().compose(a), &Pose2::IDENTITY));
            for b in &poses {
                assert!(close(&a.compose(&a.delta_to(b)), b));
                let (lx, ly) = a.to_local(b.x, b.y);
                let (wx, wy) = a.to_world(lx, ly);
                assert!((wx - b.x).abs() < 1e-9 && (wy - b.y).abs() < 1e-9);
            }
        }
        // Hand-computed: rotate (1,0) by 90° then translate (1,2).
        let p = Pose2::new(1.0, 2.0, PI / 2.0).compose(&Pose2::new(1.0, 0.0, 0.0));
        assert!(close(&p, &Pose2::new(1.0, 3.0, PI / 2.0)));
    }

    #[test]
    fn deltas_integrate_round_trip() {
        let start = Pose2::new(0.5, -0.2, 0.1);
        let traj: Vec<Pose2> = (1..=64)
            .map(|i| Pose2::new(i as f64 * 0.9, (i as f64 * 0.1).sin() * 3.0, i as f64 * 0.05))
            .collect();
        let d = deltas(&start, &traj);
        let back = integrate(&start, &d);
        for (a, b) in back.iter().zip(&traj) {
            assert!(close(a, b), "{a:?} vs {b:?}");
        }
        // A straight 10 m/s drive gives Δ = (1, 0, 0) per 0.1 s step.
        let straight: Vec<Pose2> = (1..=5).map(|i| Pose2::new(i as f64, 0.0, 0.0)).collect();
        for d in deltas(&Pose2::IDENTITY, &straight) {
            assert!(close(&d, &Pose2::new(1.0, 0.0, 0.0)));
        }
    }

    #[test]
    fn wrap_angle_range() {
        for k in -10..10 {
            let a = wrap_angle(0.3 + k as f64 * 2.0 * PI);
            assert!((a - 0.3).abs() < 1e-9);
        }
        assert!((wrap_angle(PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
    }

    #[test]
    fn box_overlap_sat() {
        let a = OrientedBox { cx: 0.0, cy: 0.0, yaw: 0.0, length: 4.0, width: 2.0 };
        let b = OrientedBox { cx: 3.9, cy: 0.0, yaw: 0.0, length: 4.0, width: 2.0 };
        let c = OrientedBox { cx: 4.1, cy: 0.0, yaw: 0.0, length: 4.0, width: 2.0 };
        assert!(a.overlaps(&b) && !a.overlaps(&c));
        // A 45° box whose corner pokes in vs one that is separated only along a diagonal axis.
        let d = OrientedBox { cx: 3.3, cy: 2.3, yaw: PI / 4.0, length: 2.0, width: 2.0 };
        assert!(!a.overlaps(&d));
        let e = OrientedBox { cx: 2.5, cy: 1.5, yaw: PI / 4.0, length: 2.0, width: 2.0 };
        assert!(a.overlaps(&e));
    }

    #[test]
    fn ego_footprint_corners() {
        let b = EgoBox { length: 4.0, width: 2.0, rear_axle_to_center: 1.0 }.footprint(&Pose2::new(
            0.0,
            0.0,
            PI / 2.0,
        ));
        let c = b.corners();
        // Centre at (0, 1); front-left corner at (−1, 3).
        assert!((b.cx).abs() < 1e-12 && (b.cy - 1.0).abs() < 1e-12);
        assert!((c[0].0 + 1.0).abs() < 1e-12 && (c[0].1 - 3.0).abs() < 1e-12);
    }

    #[test]
    fn polygon_with_hole() {
        let mut p = Polygon::rect(0.0, 0.0, 10.0, 10.0);
        p.holes.push(vec![(4.0, 4.0), (6.0, 4.0), (6.0, 6.0), (4.0, 6.0)]);
        assert!(p.covers(1.0, 1.0));
        assert!(p.covers(0.0, 5.0)); // boundary
        assert!(!p.covers(5.0, 5.0)); // in hole
        assert!(p.covers(4.0, 5.0)); // hole boundary is still covered
        assert!(!p.covers(11.0, 5.0));
    }
}
