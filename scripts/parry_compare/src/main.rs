//! lcdrive's hand-written 2-D geometry vs parry2d-f64 (and parry2d, f32): agreement and timing.
//!
//! `parry_compare agree` | `parry_compare poly` | `parry_compare bench [repeats]` | `parry_compare all`
//! Everything is seeded (ChaCha8), so every run prints the same agreement counts.
//!
//! The code under test is lcdrive's own `src/geometry.rs`, compiled into this binary by path (no
//! copy). `variants` below holds the only box tests that are NOT lcdrive code (the same SAT without
//! the reject, the SAT gap, a trig-cached box), there to explain the figures; `overlaps_no_reject`
//! is checked against `OrientedBox::overlaps` on every agreement pair (column `rej!=`), and every
//! timing row prints its overlap count, which must match the lcdrive row.

// lcdrive's file, verbatim. Its `#[cfg(test)] mod tests` uses only `super::*` and std.
#[allow(dead_code)]
#[path = "../../../src/geometry.rs"]
mod geometry;

use geometry::{DrivableArea, OrientedBox, Polygon};
use variants::{CachedBox, SatVariants};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use std::hint::black_box;
use std::time::Instant;

// ---------------------------------------------------------------- non-lcdrive variants

mod variants {
    use super::OrientedBox;

    /// Variants of `OrientedBox::overlaps` (NOT in lcdrive): the same axes and formula.
    pub trait SatVariants {
        /// `overlaps` without the early circumradius reject.
        fn overlaps_no_reject(&self, other: &OrientedBox) -> bool;
        /// The SAT gap, max over the 4 axes of |d.u| - (pa + pb) (> 0: apart).
        fn sat_gap(&self, other: &OrientedBox) -> f64;
    }

    impl SatVariants for OrientedBox {
        fn overlaps_no_reject(&self, other: &OrientedBox) -> bool {
            let (dx, dy) = (other.cx - self.cx, other.cy - self.cy);
            let (sa, ca) = self.yaw.sin_cos();
            let (sb, cb) = other.yaw.sin_cos();
            let (ha, wa) = (self.length / 2.0, self.width / 2.0);
            let (hb, wb) = (other.length / 2.0, other.width / 2.0);
            for (ux, uy) in [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)] {
                let pa = ha * (ca * ux + sa * uy).abs() + wa * (-sa * ux + ca * uy).abs();
                let pb = hb * (cb * ux + sb * uy).abs() + wb * (-sb * ux + cb * uy).abs();
                if (dx * ux + dy * uy).abs() > pa + pb {
                    return false;
                }
            }
            true
        }

        fn sat_gap(&self, other: &OrientedBox) -> f64 {
            let (dx, dy) = (other.cx - self.cx, other.cy - self.cy);
            let (sa, ca) = self.yaw.sin_cos();
            let (sb, cb) = other.yaw.sin_cos();
            let (ha, wa) = (self.length / 2.0, self.width / 2.0);
            let (hb, wb) = (other.length / 2.0, other.width / 2.0);
            let mut g = f64::NEG_INFINITY;
            for (ux, uy) in [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)] {
                let pa = ha * (ca * ux + sa * uy).abs() + wa * (-sa * ux + ca * uy).abs();
                let pb = hb * (cb * ux + sb * uy).abs() + wb * (-sb * ux + cb * uy).abs();
                g = g.max((dx * ux + dy * uy).abs() - (pa + pb));
            }
            g
        }
    }

    /// An OrientedBox with its trig cached, to separate the cost of the two `sin_cos` per call from
    /// the SAT arithmetic itself (the same reject, axes and formula as `overlaps`).
    #[derive(Debug, Clone, Copy)]
    pub struct CachedBox {
        cx: f64,
        cy: f64,
        c: f64,
        s: f64,
        hl: f64,
        hw: f64,
        r: f64,
    }

    impl CachedBox {
        pub fn new(b: &OrientedBox) -> Self {
            let (s, c) = b.yaw.sin_cos();
            CachedBox { cx: b.cx, cy: b.cy, c, s, hl: b.length / 2.0, hw: b.width / 2.0, r: b.circumradius() }
        }

        pub fn overlaps(&self, o: &CachedBox) -> bool {
            let (dx, dy) = (o.cx - self.cx, o.cy - self.cy);
            let r = self.r + o.r;
            if dx * dx + dy * dy > r * r * (1.0 + 1e-9) {
                return false;
            }
            let (sa, ca, sb, cb) = (self.s, self.c, o.s, o.c);
            for (ux, uy) in [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)] {
                let pa = self.hl * (ca * ux + sa * uy).abs() + self.hw * (-sa * ux + ca * uy).abs();
                let pb = o.hl * (cb * ux + sb * uy).abs() + o.hw * (-sb * ux + cb * uy).abs();
                if (dx * ux + dy * uy).abs() > pa + pb {
                    return false;
                }
            }
            true
        }
    }
}

// ---------------------------------------------------------------- parry adapters

mod p64 {
    use super::OrientedBox;
    use parry2d_f64::math::{Pose, Vector};
    use parry2d_f64::query;
    use parry2d_f64::shape::Cuboid;

    #[inline]
    pub fn pose(b: &OrientedBox) -> Pose {
        Pose::new(Vector::new(b.cx, b.cy), b.yaw)
    }
    #[inline]
    pub fn cuboid(b: &OrientedBox) -> Cuboid {
        Cuboid::new(Vector::new(b.length / 2.0, b.width / 2.0))
    }
    /// Drop-in: build Pose + Cuboid from the box and go through the public, dyn-dispatched API.
    #[inline]
    pub fn overlap(a: &OrientedBox, b: &OrientedBox) -> bool {
        query::intersection_test(&pose(a), &cuboid(a), &pose(b), &cuboid(b)).unwrap().intersecting
    }
    /// The same plus lcdrive's circumradius reject in front.
    #[inline]
    pub fn overlap_reject(a: &OrientedBox, b: &OrientedBox) -> bool {
        let (dx, dy) = (b.cx - a.cx, b.cy - a.cy);
        let r = a.circumradius() + b.circumradius();
        if dx * dx + dy * dy > r * r * (1.0 + 1e-9) {
            return false;
        }
        overlap(a, b)
    }
    /// Shapes already held in parry form (Pose, Cuboid): dyn-dispatched public API.
    #[inline]
    pub fn overlap_pre(a: &(Pose, Cuboid), b: &(Pose, Cuboid)) -> bool {
        query::intersection_test(&a.0, &a.1, &b.0, &b.1).unwrap().intersecting
    }
    /// Shapes in parry form, the cuboid–cuboid routine called directly (no dispatcher).
    #[inline]
    pub fn overlap_direct(a: &(Pose, Cuboid), b: &(Pose, Cuboid)) -> bool {
        query::details::intersection_test_cuboid_cuboid(&a.0.inv_mul(&b.0), &a.1, &b.1)
    }
}

mod p32 {
    use super::OrientedBox;
    use parry2d::math::{Pose, Vector};
    use parry2d::query;
    use parry2d::shape::Cuboid;

    #[inline]
    fn pose(b: &OrientedBox) -> Pose {
        Pose::new(Vector::new(b.cx as f32, b.cy as f32), b.yaw as f32)
    }
    #[inline]
    fn cuboid(b: &OrientedBox) -> Cuboid {
        Cuboid::new(Vector::new((b.length / 2.0) as f32, (b.width / 2.0) as f32))
    }
    #[inline]
    pub fn overlap(a: &OrientedBox, b: &OrientedBox) -> bool {
        query::intersection_test(&pose(a), &cuboid(a), &pose(b), &cuboid(b)).unwrap().intersecting
    }
}

// ---------------------------------------------------------------- box cases

fn rand_box(rng: &mut ChaCha8Rng, lo: f64, hi: f64, span: f64) -> OrientedBox {
    OrientedBox {
        cx: rng.random_range(0.0..span),
        cy: rng.random_range(0.0..span),
        yaw: rng.random_range(-PI..PI),
        length: rng.random_range(lo..hi),
        width: rng.random_range(lo..hi),
    }
}

/// `b` placed against `a` so that, along one of `a`'s face normals, the SAT gap is `gap`
/// (0: touching). `b` is either parallel to `a` (face–face) or at a random yaw (corner–face).
fn placed(rng: &mut ChaCha8Rng, gap: f64, parallel: bool, dyadic: bool) -> (OrientedBox, OrientedBox) {
    let mut a = rand_box(rng, 0.5, 20.0, 30.0);
    let mut b = rand_box(rng, 0.5, 20.0, 30.0);
    if dyadic {
        // Axis-aligned, quarter-metre sizes and centres: every sum below is exact in f64.
        let q = |x: f64| (x * 4.0).round() / 4.0;
        a = OrientedBox { cx: q(a.cx), cy: q(a.cy), yaw: 0.0, length: q(a.length).max(0.5), width: q(a.width).max(0.5) };
        b = OrientedBox { yaw: 0.0, length: q(b.length).max(0.5), width: q(b.width).max(0.5), ..b };
    } else if parallel {
        b.yaw = a.yaw + (rng.random_range(0..4) as f64) * PI / 2.0;
    }
    let (sa, ca) = a.yaw.sin_cos();
    let (sb, cb) = b.yaw.sin_cos();
    // Pick one of a's 4 faces: outward normal n, tangent t, a's half-extent along n and t.
    let k = rng.random_range(0..4);
    let (n, t, ha_n, ha_t) = match k {
        0 => ((ca, sa), (-sa, ca), a.length / 2.0, a.width / 2.0),
        1 => ((-ca, -sa), (sa, -ca), a.length / 2.0, a.width / 2.0),
        2 => ((-sa, ca), (ca, sa), a.width / 2.0, a.length / 2.0),
        _ => ((sa, -ca), (-ca, -sa), a.width / 2.0, a.length / 2.0),
    };
    // b's half-extents along n and t.
    let hb = |u: (f64, f64)| {
        b.length / 2.0 * (cb * u.0 + sb * u.1).abs() + b.width / 2.0 * (-sb * u.0 + cb * u.1).abs()
    };
    let (hb_n, hb_t) = (hb(n), hb(t));
    let dist = ha_n + hb_n + gap;
    // Lateral offset inside the band where the faces still face each other.
    let lat = if dyadic {
        let m = ((ha_t + hb_t) * 4.0).floor() as i64;
        rng.random_range(-m..=m) as f64 / 4.0
    } else {
        rng.random_range(-(ha_t + hb_t) * 0.999..(ha_t + hb_t) * 0.999)
    };
    b.cx = a.cx + dist * n.0 + lat * t.0;
    b.cy = a.cy + dist * n.1 + lat * t.1;
    (a, b)
}

struct Tally {
    name: String,
    n: usize,
    hw_true: usize,
    reject_mismatch: usize,
    dis64: usize,
    dis64_max_gap: f64,
    dis32: usize,
    dis32_max_gap: f64,
    dis64_examples: Vec<(OrientedBox, OrientedBox, bool, f64)>,
}

fn tally(name: &str, pairs: &[(OrientedBox, OrientedBox)]) -> Tally {
    let mut t = Tally {
        name: name.into(),
        n: pairs.len(),
        hw_true: 0,
        reject_mismatch: 0,
        dis64: 0,
        dis64_max_gap: 0.0,
        dis32: 0,
        dis32_max_gap: 0.0,
        dis64_examples: vec![],
    };
    for (a, b) in pairs {
        let h = a.overlaps(b);
        t.hw_true += h as usize;
        if h != a.overlaps_no_reject(b) {
            t.reject_mismatch += 1;
        }
        let g = a.sat_gap(b);
        if h != p64::overlap(a, b) {
            t.dis64 += 1;
            t.dis64_max_gap = t.dis64_max_gap.max(g.abs());
            if t.dis64_examples.len() < 2 {
                t.dis64_examples.push((*a, *b, h, g));
            }
        }
        if h != p32::overlap(a, b) {
            t.dis32 += 1;
            t.dis32_max_gap = t.dis32_max_gap.max(g.abs());
        }
    }
    t
}

fn agree() {
    println!("== OrientedBox::overlaps vs parry intersection_test(Cuboid, Cuboid) ==");
    println!("(hw = lcdrive src/geometry.rs OrientedBox::overlaps; rej!= counts pairs where dropping its circumradius reject changes the result)");
    println!("(gap = hand-written SAT gap max_axis |d.u|-(pa+pb) in metres; >0 apart, 0 touching)");
    let mut rng = ChaCha8Rng::seed_from_u64(20260512);
    let mut sets: Vec<(String, Vec<(OrientedBox, OrientedBox)>)> = vec![];
    sets.push((
        "random: sizes 0.5-20 m, centres in 30 m square, any yaw".into(),
        (0..200_000).map(|_| (rand_box(&mut rng, 0.5, 20.0, 30.0), rand_box(&mut rng, 0.5, 20.0, 30.0))).collect(),
    ));
    sets.push(("touching, exact (axis-aligned, dyadic, gap 0)".into(), (0..20_000).map(|_| placed(&mut rng, 0.0, true, true)).collect()));
    sets.push(("touching face-face, any yaw (gap 0 +- rounding)".into(), (0..20_000).map(|_| placed(&mut rng, 0.0, true, false)).collect()));
    sets.push(("touching corner-face, any yaw (gap 0 +- rounding)".into(), (0..20_000).map(|_| placed(&mut rng, 0.0, false, false)).collect()));
    for gap in [1e-12, 1e-9, 1e-6, 1e-3] {
        for s in [1.0, -1.0] {
            let g = gap * s;
            sets.push((
                format!("near-touching corner-face, gap {g:+e} m"),
                (0..20_000).map(|_| placed(&mut rng, g, false, false)).collect(),
            ));
        }
    }
    // Degenerate: identical, nested, concentric crossed.
    let mut deg = vec![];
    for _ in 0..5_000 {
        let a = rand_box(&mut rng, 0.5, 20.0, 30.0);
        deg.push((a, a));
        deg.push((a, OrientedBox { length: a.length * 0.3, width: a.width * 0.3, ..a }));
        deg.push((a, OrientedBox { yaw: a.yaw + PI / 2.0, ..a }));
        deg.push((a, OrientedBox { length: 1e-3, width: 1e-3, ..a }));
    }
    sets.push(("degenerate: identical / nested / crossed / 1 mm box at centre".into(), deg));

    println!("{:<62} {:>7} {:>7} {:>7} {:>9} {:>10} {:>9} {:>10}", "set", "pairs", "hw=T", "rej!=", "dis f64", "max|gap|", "dis f32", "max|gap|");
    let mut total = (0usize, 0usize, 0usize, 0usize);
    for (name, pairs) in &sets {
        let t = tally(name, pairs);
        println!(
            "{:<62} {:>7} {:>7} {:>7} {:>9} {:>10.1e} {:>9} {:>10.1e}",
            t.name, t.n, t.hw_true, t.reject_mismatch, t.dis64, t.dis64_max_gap, t.dis32, t.dis32_max_gap
        );
        for (a, b, h, g) in &t.dis64_examples {
            println!("    e.g. hw={h} gap={g:+.3e} a={a:?} b={b:?}");
        }
        total.0 += t.n;
        total.1 += t.reject_mismatch;
        total.2 += t.dis64;
        total.3 += t.dis32;
    }
    println!(
        "TOTAL pairs {}  early-reject changed a result: {}  disagree parry2d-f64: {}  disagree parry2d(f32): {}",
        total.0, total.1, total.2, total.3
    );
}

// ---------------------------------------------------------------- polygons

mod ppoly {
    use parry2d_f64::math::{Vector, Vector2};
    use parry2d_f64::query::PointQuery;
    use parry2d_f64::shape::{Polyline, PolylineFlags};
    use parry2d_f64::utils::point_in_poly2d;

    fn ring(r: &[(f64, f64)]) -> Vec<Vector2> {
        r.iter().map(|&(x, y)| Vector2::new(x, y)).collect()
    }
    fn signed_area(r: &[(f64, f64)]) -> f64 {
        let n = r.len();
        (0..n).map(|i| r[i].0 * r[(i + 1) % n].1 - r[(i + 1) % n].0 * r[i].1).sum::<f64>() / 2.0
    }

    /// Polygon as parry rings (for `point_in_poly2d`): exterior and holes.
    pub struct Rings {
        pub ext: Vec<Vector2>,
        pub holes: Vec<Vec<Vector2>>,
    }
    impl Rings {
        pub fn new(p: &super::Polygon) -> Self {
            Rings { ext: ring(&p.exterior), holes: p.holes.iter().map(|h| ring(h)).collect() }
        }
        /// `point_in_poly2d(exterior) && !any(point_in_poly2d(hole))`.
        #[inline]
        pub fn covers(&self, x: f64, y: f64) -> bool {
            let p = Vector2::new(x, y);
            point_in_poly2d(p, &self.ext) && !self.holes.iter().any(|h| point_in_poly2d(p, h))
        }
    }

    /// One ORIENTED Polyline holding the exterior (made CCW) and every hole (made CW), so that the
    /// solid is on the left of each segment; `contains_point` is the nearest-feature pseudo-normal test.
    pub fn oriented_polyline(p: &super::Polygon) -> Polyline {
        let mut verts: Vec<Vector> = vec![];
        let mut idx: Vec<[u32; 2]> = vec![];
        let mut push = |r: &[(f64, f64)], want_ccw: bool| {
            let mut r = r.to_vec();
            if (signed_area(&r) > 0.0) != want_ccw {
                r.reverse();
            }
            let base = verts.len() as u32;
            let n = r.len() as u32;
            for &(x, y) in &r {
                verts.push(Vector::new(x, y));
            }
            for i in 0..n {
                idx.push([base + i, base + (i + 1) % n]);
            }
        };
        push(&p.exterior, true);
        for h in &p.holes {
            push(h, false);
        }
        Polyline::with_flags(verts, Some(idx), PolylineFlags::ORIENTED)
    }

    #[inline]
    pub fn polyline_covers(pl: &Polyline, x: f64, y: f64) -> bool {
        pl.contains_local_point(Vector::new(x, y))
    }
}

/// Star-shaped exterior (radius in [0.6R, R]) with up to 3 star-shaped holes well inside it.
fn rand_polygon(rng: &mut ChaCha8Rng) -> Polygon {
    let star = |rng: &mut ChaCha8Rng, cx: f64, cy: f64, r: f64, n: usize, ccw: bool| {
        let mut v: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                let a = (i as f64 + rng.random_range(0.0..0.8)) * 2.0 * PI / n as f64;
                let rr = r * rng.random_range(0.6..1.0);
                (cx + rr * a.cos(), cy + rr * a.sin())
            })
            .collect();
        if !ccw {
            v.reverse();
        }
        v
    };
    let r = rng.random_range(10.0..30.0);
    let (cx, cy) = (rng.random_range(-100.0..100.0), rng.random_range(-100.0..100.0));
    let n = rng.random_range(8..40);
    let ccw = rng.random_bool(0.5);
    let exterior = star(rng, cx, cy, r, n, ccw);
    let nh = rng.random_range(0..=3);
    let holes = (0..nh)
        .map(|k| {
            let a = k as f64 * 2.0 * PI / 3.0 + 0.3;
            let hn = rng.random_range(3..12);
            let ccw = rng.random_bool(0.5);
            star(rng, cx + 0.3 * r * a.cos(), cy + 0.3 * r * a.sin(), 0.12 * r, hn, ccw)
        })
        .collect();
    Polygon { exterior, holes }
}

/// Axis-aligned integer rectangle with integer rectangular holes: boundary points are exact.
fn grid_polygon(rng: &mut ChaCha8Rng) -> Polygon {
    let (x0, y0) = (rng.random_range(-50..50) as f64, rng.random_range(-50..50) as f64);
    let mut p = Polygon::rect(x0, y0, x0 + 20.0, y0 + 20.0);
    if rng.random_bool(0.5) {
        p.exterior.reverse();
    }
    for (hx, hy) in [(2.0, 2.0), (12.0, 12.0)] {
        let mut h = vec![(x0 + hx, y0 + hy), (x0 + hx + 6.0, y0 + hy), (x0 + hx + 6.0, y0 + hy + 6.0), (x0 + hx, y0 + hy + 6.0)];
        if rng.random_bool(0.5) {
            h.reverse();
        }
        p.holes.push(h);
    }
    p
}

/// Distance from a point to the nearest edge of any ring of `p`.
fn dist_to_boundary(p: &Polygon, x: f64, y: f64) -> f64 {
    let mut best = f64::INFINITY;
    for r in rings_of(p) {
        for i in 0..r.len() {
            let (a, b) = (r[i], r[(i + 1) % r.len()]);
            let (ex, ey) = (b.0 - a.0, b.1 - a.1);
            let t = (((x - a.0) * ex + (y - a.1) * ey) / (ex * ex + ey * ey)).clamp(0.0, 1.0);
            best = best.min((x - a.0 - t * ex).hypot(y - a.1 - t * ey));
        }
    }
    best
}

fn rings_of(p: &Polygon) -> Vec<&Vec<(f64, f64)>> {
    std::iter::once(&p.exterior).chain(p.holes.iter()).collect()
}

fn poly() {
    println!("== Polygon::covers (boundary-inclusive, holes) vs parry2d-f64 ==");
    println!("A = point_in_poly2d(ext) && !any(point_in_poly2d(hole));  B = ORIENTED Polyline(ext CCW + holes CW).contains_point");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    #[derive(Default)]
    struct C {
        n: usize,
        hw_true: usize,
        dis_a: usize,
        dis_b: usize,
        a_false_on_bdry: usize,
        b_false_on_bdry: usize,
        a_max_d: f64,
        b_max_d: f64,
    }
    let report = |name: &str, polys: &[Polygon], pts: &dyn Fn(&mut ChaCha8Rng, &Polygon) -> Vec<(f64, f64)>, rng: &mut ChaCha8Rng| {
        let mut c = C::default();
        for p in polys {
            let rings = ppoly::Rings::new(p);
            let pl = ppoly::oriented_polyline(p);
            for (x, y) in pts(rng, p) {
                let h = p.covers(x, y);
                let a = rings.covers(x, y);
                let b = ppoly::polyline_covers(&pl, x, y);
                c.n += 1;
                c.hw_true += h as usize;
                c.dis_a += (h != a) as usize;
                c.dis_b += (h != b) as usize;
                c.a_false_on_bdry += (h && !a) as usize;
                c.b_false_on_bdry += (h && !b) as usize;
                if h != a {
                    c.a_max_d = c.a_max_d.max(dist_to_boundary(p, x, y));
                }
                if h != b {
                    c.b_max_d = c.b_max_d.max(dist_to_boundary(p, x, y));
                }
            }
        }
        println!(
            "{:<52} pts {:>6} hw=T {:>6} | A dis {:>5} (A=F,hw=T {:>5}) max dist {:>7.1e} | B dis {:>5} (B=F,hw=T {:>5}) max dist {:>7.1e}",
            name, c.n, c.hw_true, c.dis_a, c.a_false_on_bdry, c.a_max_d, c.dis_b, c.b_false_on_bdry, c.b_max_d
        );
    };
    let stars: Vec<Polygon> = (0..500).map(|_| rand_polygon(&mut rng)).collect();
    let grids: Vec<Polygon> = (0..500).map(|_| grid_polygon(&mut rng)).collect();
    let in_bbox = |rng: &mut ChaCha8Rng, p: &Polygon| {
        let (a, b, c, d) = p.bounds();
        (0..400).map(|_| (rng.random_range(a..c), rng.random_range(b..d))).collect::<Vec<_>>()
    };
    let on_vertices = |_: &mut ChaCha8Rng, p: &Polygon| rings_of(p).into_iter().flatten().copied().collect::<Vec<_>>();
    let on_edges = |rng: &mut ChaCha8Rng, p: &Polygon| {
        let mut v = vec![];
        for r in rings_of(p) {
            for i in 0..r.len() {
                let (a, b) = (r[i], r[(i + 1) % r.len()]);
                for _ in 0..4 {
                    let t = rng.random_range(0.0..1.0);
                    v.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
                }
            }
        }
        v
    };
    let grid_edges = |rng: &mut ChaCha8Rng, p: &Polygon| {
        // Exact integer/quarter points on the axis-aligned edges.
        let mut v = vec![];
        for r in rings_of(p) {
            for i in 0..r.len() {
                let (a, b) = (r[i], r[(i + 1) % r.len()]);
                for _ in 0..4 {
                    let t = rng.random_range(0..=24) as f64 / 24.0;
                    let q = |x: f64| (x * 4.0).round() / 4.0;
                    v.push((q(a.0 + t * (b.0 - a.0)), q(a.1 + t * (b.1 - a.1))));
                }
            }
        }
        v
    };
    report("star polygons+holes: random points in bbox", &stars, &in_bbox, &mut rng);
    report("star polygons+holes: on vertices (exact)", &stars, &on_vertices, &mut rng);
    report("star polygons+holes: on edges (a+t(b-a), rounded)", &stars, &on_edges, &mut rng);
    report("grid rect+2 holes: random points in bbox", &grids, &in_bbox, &mut rng);
    report("grid rect+2 holes: on vertices (exact)", &grids, &on_vertices, &mut rng);
    report("grid rect+2 holes: on edges (exact quarter points)", &grids, &grid_edges, &mut rng);
    println!("(no parry type takes a polygon WITH holes; a DrivableArea union still needs any() over polygons)");
}

// ---------------------------------------------------------------- timing

/// Best-of-`repeats` ns per call of `f` over `items` (cycled `inner` times per repeat).
fn time<T>(items: &[T], inner: usize, repeats: usize, f: impl Fn(&T) -> bool) -> (f64, usize) {
    let mut best = f64::INFINITY;
    let mut count = 0;
    for _ in 0..repeats {
        let t0 = Instant::now();
        let mut c = 0usize;
        for _ in 0..inner {
            for it in items {
                c += f(black_box(it)) as usize;
            }
        }
        let dt = t0.elapsed().as_secs_f64() * 1e9 / (inner * items.len()) as f64;
        best = best.min(dt);
        count = black_box(c) / inner;
    }
    (best, count)
}

fn bench(repeats: usize) {
    let inner = 100; // 100 x 4096 = 409 600 calls per repeat
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let uniform: Vec<(OrientedBox, OrientedBox)> =
        (0..4096).map(|_| (rand_box(&mut rng, 0.5, 20.0, 30.0), rand_box(&mut rng, 0.5, 20.0, 30.0))).collect();
    // Metrics-like: lcdrive's default ego footprint vs car/truck-sized agents within 50 m.
    let ego = OrientedBox { cx: 1.461, cy: 0.0, yaw: 0.0, length: 5.176, width: 2.297 };
    let metrics: Vec<(OrientedBox, OrientedBox)> = (0..4096)
        .map(|_| {
            let truck = rng.random_bool(0.15);
            let (l, w) = if truck { (rng.random_range(8.0..15.0), 2.5) } else { (rng.random_range(3.5..5.5), rng.random_range(1.7..2.2)) };
            let e = OrientedBox { yaw: rng.random_range(-0.3..0.3), ..ego };
            (e, OrientedBox { cx: rng.random_range(-50.0..50.0), cy: rng.random_range(-50.0..50.0), yaw: rng.random_range(-PI..PI), length: l, width: w })
        })
        .collect();
    println!("== ns per overlap test: single thread, best of {repeats} x {} calls ==", inner * 4096);
    println!("(hand-written = lcdrive src/geometry.rs as compiled here; \"(not lcdrive)\" rows are the variants module)");
    for (name, pairs) in [("uniform30 (agreement distribution)", &uniform), ("metrics-like (ego vs agents within 50 m)", &metrics)] {
        let pre: Vec<_> = pairs.iter().map(|(a, b)| ((p64::pose(a), p64::cuboid(a)), (p64::pose(b), p64::cuboid(b)))).collect();
        let cached: Vec<_> = pairs.iter().map(|(a, b)| (CachedBox::new(a), CachedBox::new(b))).collect();
        let rows: Vec<(&str, (f64, usize))> = vec![
            ("hand-written overlaps (with circumradius reject)", time(pairs, inner, repeats, |(a, b)| a.overlaps(b))),
            ("(not lcdrive) same SAT, no early reject", time(pairs, inner, repeats, |(a, b)| a.overlaps_no_reject(b))),
            ("(not lcdrive) same SAT + reject, trig cached in the box", time(&cached, inner, repeats, |(a, b)| a.overlaps(b))),
            ("parry2d-f64 intersection_test, from OrientedBox", time(pairs, inner, repeats, |(a, b)| p64::overlap(a, b))),
            ("parry2d-f64 same + circumradius reject", time(pairs, inner, repeats, |(a, b)| p64::overlap_reject(a, b))),
            ("parry2d-f64 intersection_test, prebuilt Pose/Cuboid", time(&pre, inner, repeats, |(a, b)| p64::overlap_pre(a, b))),
            ("parry2d-f64 intersection_test_cuboid_cuboid, prebuilt", time(&pre, inner, repeats, |(a, b)| p64::overlap_direct(a, b))),
            ("parry2d (f32) intersection_test, from OrientedBox", time(pairs, inner, repeats, |(a, b)| p32::overlap(a, b))),
        ];
        println!("-- {name}: {} pairs", pairs.len());
        for (r, (ns, c)) in rows {
            println!("   {r:<58} {ns:>7.2} ns   (overlapping {c})");
        }
    }

    // Point coverage.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let polys: Vec<Polygon> = (0..64).map(|_| rand_polygon(&mut rng)).collect();
    let qs: Vec<(usize, f64, f64)> = (0..4096)
        .map(|_| {
            let i = rng.random_range(0..polys.len());
            let (a, b, c, d) = polys[i].bounds();
            (i, rng.random_range(a..c), rng.random_range(b..d))
        })
        .collect();
    let rings: Vec<_> = polys.iter().map(ppoly::Rings::new).collect();
    let t0 = Instant::now();
    let pls: Vec<_> = polys.iter().map(ppoly::oriented_polyline).collect();
    let build_us = t0.elapsed().as_secs_f64() * 1e6 / polys.len() as f64;
    let nv: usize = polys.iter().map(|p| rings_of(p).iter().map(|r| r.len()).sum::<usize>()).sum::<usize>() / polys.len();
    let inner = 20;
    println!("== ns per point-in-polygon-with-holes query (star polygons, mean {nv} vertices, points in bbox) ==");
    for (r, (ns, c)) in [
        ("hand-written Polygon::covers", time(&qs, inner, repeats, |&(i, x, y)| polys[i].covers(x, y))),
        ("parry point_in_poly2d ext && !holes", time(&qs, inner, repeats, |&(i, x, y)| rings[i].covers(x, y))),
        ("parry ORIENTED Polyline contains_point (BVH)", time(&qs, inner, repeats, |&(i, x, y)| ppoly::polyline_covers(&pls[i], x, y))),
    ] {
        println!("   {r:<58} {ns:>7.2} ns   (covered {c})");
    }
    println!("   (building the ORIENTED Polyline: {build_us:.1} us per polygon, once per map)");

    println!("== size sweep: one star polygon (no holes), n exterior vertices, 4096 points in bbox ==");
    for n in [16usize, 64, 256, 1024] {
        let r = 30.0;
        let ext: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                let a = (i as f64 + rng.random_range(0.0..0.8)) * 2.0 * PI / n as f64;
                let rr = r * rng.random_range(0.6..1.0);
                (rr * a.cos(), rr * a.sin())
            })
            .collect();
        let p = Polygon { exterior: ext, holes: vec![] };
        let ri = ppoly::Rings::new(&p);
        let pl = ppoly::oriented_polyline(&p);
        let pts: Vec<(f64, f64)> = (0..4096).map(|_| (rng.random_range(-r..r), rng.random_range(-r..r))).collect();
        let inner = (20 * 64 / n).max(2);
        let (h, ch) = time(&pts, inner, repeats, |&(x, y)| p.covers(x, y));
        let (a, ca) = time(&pts, inner, repeats, |&(x, y)| ri.covers(x, y));
        let (b, cb) = time(&pts, inner, repeats, |&(x, y)| ppoly::polyline_covers(&pl, x, y));
        assert!(ch == ca && ch == cb);
        println!("   n={n:<5} hand-written {h:>8.1} ns   point_in_poly2d {a:>8.1} ns   ORIENTED Polyline {b:>8.1} ns");
    }

    // covers_box as metrics uses it: 4 corners against a drivable area of several polygons.
    let area = DrivableArea { polygons: polys[..8].to_vec() };
    let boxes: Vec<OrientedBox> = (0..4096)
        .map(|_| {
            let p = &area.polygons[rng.random_range(0..8)];
            let (a, b, c, d) = p.bounds();
            OrientedBox { cx: rng.random_range(a..c), cy: rng.random_range(b..d), yaw: rng.random_range(-PI..PI), length: 5.176, width: 2.297 }
        })
        .collect();
    let apl: Vec<_> = area.polygons.iter().map(ppoly::oriented_polyline).collect();
    let (ns_h, c_h) = time(&boxes, inner, repeats, |b| area.covers_box(b));
    let (ns_p, c_p) = time(&boxes, inner, repeats, |b| b.corners().iter().all(|&(x, y)| apl.iter().any(|pl| ppoly::polyline_covers(pl, x, y))));
    println!("== ns per DrivableArea::covers_box (8 polygons, no bbox index) ==");
    println!("   {:<58} {ns_h:>7.2} ns   (covered {c_h})", "hand-written covers_box");
    println!("   {:<58} {ns_p:>7.2} ns   (covered {c_p})", "parry ORIENTED Polyline per polygon, any()");
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let what = args.get(1).map(String::as_str).unwrap_or("all");
    let repeats = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(15);
    match what {
        "agree" => agree(),
        "poly" => poly(),
        "bench" => bench(repeats),
        _ => {
            agree();
            poly();
            bench(repeats);
        }
    }
}
