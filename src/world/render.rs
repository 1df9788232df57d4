//! The camera rasterizer: a small software renderer for the level front pinhole cameras.
//!
//! Camera frame: origin at the lens, a forward, b left, z up (world z is height above the road).
//! Image: u right, v down, pixel (i, j) covers [i, i+1) × [j, j+1), principal point at the image
//! centre, square pixels, focal length f = (W/2) / tan(hfov/2). A point (a, b, z) projects to
//! u = W/2 − f·b/a, v = H/2 − f·(z − mount_height)/a, so the horizon is the line v = H/2.
//!
//! Two passes. The ground (sky, grass, asphalt, paint) is scan-converted analytically: every
//! image row is a line of constant forward distance on the road plane, so polygons and paint
//! become exact horizontal intervals per sub-scanline (anti-aliased, which keeps 15 cm lines
//! visible at 64×40). Objects and traffic lights are flat-shaded convex faces, clipped at the
//! near plane and rasterized with a z-buffer of 1/depth; the ground is always behind them.

use super::scene::{CameraKind, LightState, Marking, PinholeCamera, Scene, SceneObject, TrafficLight};
use crate::config::CameraConfig;
use crate::data::AgentClass;
use crate::geometry::Pose2;

/// Near clipping plane (m in front of the lens).
const NEAR: f64 = 0.1;
/// Ground beyond this forward distance is plain haze (nothing is modelled that far).
const FAR: f64 = 800.0;
/// Distance over which colours fade 63 % towards the horizon haze.
const HAZE_M: f64 = 350.0;
/// Dash pattern of dashed markings (m), anchored at the polyline start so it moves with the world.
const DASH_ON: f64 = 3.0;
const DASH_OFF: f64 = 6.0;

const SKY_HORIZON: [f32; 3] = [206.0, 219.0, 236.0];
const SKY_ZENITH: [f32; 3] = [92.0, 138.0, 206.0];
const GRASS: [f32; 3] = [84.0, 124.0, 60.0];
const ASPHALT: [f32; 3] = [70.0, 71.0, 76.0];
const TYRE: [f32; 3] = [28.0, 28.0, 30.0];
const GLASS: [f32; 3] = [40.0, 52.0, 68.0];
const SKIN: [f32; 3] = [222.0, 186.0, 152.0];
const POLE: [f32; 3] = [92.0, 94.0, 98.0];
const HOUSING: [f32; 3] = [26.0, 26.0, 24.0];
const TAIL_LIGHT: [f32; 3] = [190.0, 18.0, 22.0];
const HEADLIGHT: [f32; 3] = [240.0, 236.0, 210.0];

/// The camera pose in the world and its intrinsics.
struct View {
    pose: Pose2,
    height: f64,
    f: f64,
    cx: f64,
    cy: f64,
    w: usize,
    h: usize,
}

impl View {
    fn new(cam: &PinholeCamera) -> Self {
        View {
            pose: cam.ego.compose(&Pose2::new(cam.mount_forward, 0.0, 0.0)),
            height: cam.mount_height,
            f: focal_px(cam),
            cx: cam.width as f64 / 2.0,
            cy: cam.height as f64 / 2.0,
            w: cam.width,
            h: cam.height,
        }
    }

    /// World point → camera frame (a forward, b left, z up relative to the lens).
    fn to_cam(&self, x: f64, y: f64, z: f64) -> [f64; 3] {
        let (a, b) = self.pose.to_local(x, y);
        [a, b, z - self.height]
    }

    fn project(&self, p: [f64; 3]) -> (f64, f64) {
        (self.cx - self.f * p[1] / p[0], self.cy - self.f * p[2] / p[0])
    }
}

/// Focal length in pixels.
pub fn focal_px(cam: &PinholeCamera) -> f64 {
    cam.width as f64 / 2.0 / (cam.hfov_rad / 2.0).tan()
}

/// Continuous pixel coordinates (u, v) of a world point, or `None` behind the near plane.
pub fn project_point(cam: &PinholeCamera, x: f64, y: f64, z: f64) -> Option<(f64, f64)> {
    let view = View::new(cam);
    let p = view.to_cam(x, y, z);
    (p[0] >= NEAR).then(|| view.project(p))
}

/// The camera of `kind` on an ego at rear-axle pose `ego`, as configured.
pub fn camera_for(kind: CameraKind, ego: Pose2, cfg: &CameraConfig) -> PinholeCamera {
    let hfov_deg = match kind {
        CameraKind::Wide => cfg.wide_hfov_deg,
        CameraKind::Tele => cfg.tele_hfov_deg,
    };
    PinholeCamera {
        ego,
        hfov_rad: hfov_deg.to_radians(),
        width: cfg.width,
        height: cfg.height,
        mount_forward: cfg.mount_forward,
        mount_height: cfg.mount_height,
    }
}

/// Render one frame: `height × width × 3` u8, row-major. Deterministic (no randomness, no threads).
pub fn render_camera(scene: &Scene, cam: &PinholeCamera) -> Vec<u8> {
    let view = View::new(cam);
    let mut img = vec![0f32; view.w * view.h * 3];
    draw_ground(scene, &view, &mut img);
    let mut zbuf = vec![0f32; view.w * view.h];
    let mut faces = Vec::new();
    for o in &scene.objects {
        object_faces(o, &mut faces);
    }
    for l in &scene.lights {
        light_faces(l, &mut faces);
    }
    for face in &faces {
        draw_face(&view, face, &mut img, &mut zbuf);
    }
    for l in &scene.lights {
        draw_lamp_glow(&view, l, &mut img, &mut zbuf);
    }
    // `as u8` saturates; +0.5 rounds (values are never negative).
    img.iter().map(|&c| (c + 0.5) as u8).collect()
}

fn rgb(c: [u8; 3]) -> [f32; 3] {
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn haze(d: f64) -> f32 {
    (1.0 - (-d / HAZE_M).exp()) as f32
}

// ---------------------------------------------------------------------------------------------
// Ground pass.

/// A polygon edge in camera-frame ground coordinates, with the sub-scanlines it may cross.
struct Edge {
    a0: f64,
    b0: f64,
    a1: f64,
    b1: f64,
    /// +1 for edges running towards larger a, −1 otherwise (nonzero winding).
    dir: i32,
    k0: usize,
    k1: usize,
}

/// A convex painted quad (a marking segment or dash) in camera-frame ground coordinates.
struct Quad {
    pts: [(f64, f64); 4],
    color: [f32; 3],
    k0: usize,
    k1: usize,
}

/// Sub-scanlines per pixel row: enough vertical anti-aliasing for thin paint at low resolution.
fn subrows(h: usize) -> usize {
    if h <= 128 {
        4
    } else {
        2
    }
}

/// Sub-scanline index range [k0, k1] that can see ground at forward distance in [amin, amax].
fn k_range(view: &View, s: usize, amin: f64, amax: f64) -> Option<(usize, usize)> {
    if amax <= 0.0 {
        return None;
    }
    let hf = view.height * view.f;
    let n = (view.h * s) as f64;
    let v_lo = view.cy + hf / amax;
    let v_hi = if amin <= 1e-9 { f64::INFINITY } else { view.cy + hf / amin };
    // Sub-scanline k samples v = (k + 0.5) / s; widen by one for rounding.
    let k0 = ((v_lo * s as f64 - 0.5).floor() - 1.0).max(0.0);
    let k1 = ((v_hi * s as f64 - 0.5).ceil() + 1.0).min(n - 1.0);
    (k0 <= k1).then_some((k0 as usize, k1 as usize))
}

fn ring_edges(view: &View, s: usize, ring: &[(f64, f64)], reverse: bool, out: &mut Vec<Edge>) {
    let n = ring.len();
    if n < 3 {
        return;
    }
    let local: Vec<(f64, f64)> = ring.iter().map(|&(x, y)| view.pose.to_local(x, y)).collect();
    for i in 0..n {
        let (mut p, mut q) = (local[i], local[(i + 1) % n]);
        if reverse {
            std::mem::swap(&mut p, &mut q);
        }
        if p.0 == q.0 {
            continue; // parallel to every scanline: never crossed
        }
        if let Some((k0, k1)) = k_range(view, s, p.0.min(q.0), p.0.max(q.0)) {
            out.push(Edge {
                a0: p.0,
                b0: p.1,
                a1: q.0,
                b1: q.1,
                dir: if q.0 > p.0 { 1 } else { -1 },
                k0,
                k1,
            });
        }
    }
}

fn signed_area(ring: &[(f64, f64)]) -> f64 {
    let n = ring.len();
    (0..n).map(|i| ring[i].0 * ring[(i + 1) % n].1 - ring[(i + 1) % n].0 * ring[i].1).sum::<f64>() / 2.0
}

/// Road edges, oriented exterior counter-clockwise and holes clockwise, so that the nonzero
/// winding rule yields the union of all polygons minus their holes.
fn road_edges(scene: &Scene, view: &View, s: usize) -> Vec<Edge> {
    let mut edges = Vec::new();
    for poly in &scene.road.polygons {
        ring_edges(view, s, &poly.exterior, signed_area(&poly.exterior) < 0.0, &mut edges);
        for hole in &poly.holes {
            ring_edges(view, s, hole, signed_area(hole) > 0.0, &mut edges);
        }
    }
    edges.sort_by_key(|e| e.k0);
    edges
}

/// Painted quads of every marking: each solid segment, or each dash piece, widened to the
/// marking width (segments overlap by half a width so bends have no gaps).
fn marking_quads(scene: &Scene, view: &View, s: usize) -> Vec<Quad> {
    let mut quads = Vec::new();
    let mut push = |m: &Marking, p: (f64, f64), q: (f64, f64), ext: f64| {
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len < 1e-9 {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        let hw = m.width / 2.0;
        let (nx, ny) = (-uy * hw, ux * hw);
        let (p, q) = ((p.0 - ux * ext, p.1 - uy * ext), (q.0 + ux * ext, q.1 + uy * ext));
        let world = [(p.0 + nx, p.1 + ny), (q.0 + nx, q.1 + ny), (q.0 - nx, q.1 - ny), (p.0 - nx, p.1 - ny)];
        let pts = world.map(|(x, y)| view.pose.to_local(x, y));
        let amin = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
        let amax = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
        if amin > FAR {
            return;
        }
        if let Some((k0, k1)) = k_range(view, s, amin, amax) {
            quads.push(Quad { pts, color: rgb(m.color), k0, k1 });
        }
    };
    for m in &scene.markings {
        let mut arc = 0.0; // arc length at the start of the current segment
        for seg in m.points.windows(2) {
            let (p, q) = (seg[0], seg[1]);
            let len = ((q.0 - p.0).powi(2) + (q.1 - p.1).powi(2)).sqrt();
            if len < 1e-9 {
                continue;
            }
            if !m.dashed {
                push(m, p, q, m.width / 2.0);
            } else {
                // Painted stretches [n·period, n·period + DASH_ON) intersected with this segment.
                let period = DASH_ON + DASH_OFF;
                let mut start = (arc / period).floor() * period;
                while start < arc + len {
                    let (s0, s1) = ((start - arc).max(0.0), (start + DASH_ON - arc).min(len));
                    if s1 > s0 {
                        let at = |t: f64| (p.0 + (q.0 - p.0) * t / len, p.1 + (q.1 - p.1) * t / len);
                        push(m, at(s0), at(s1), 0.0);
                    }
                    start += period;
                }
            }
            arc += len;
        }
    }
    quads.sort_by_key(|q| q.k0);
    quads
}

/// Blend `color` over `line` on the continuous pixel interval [u0, u1) with exact coverage.
fn paint_interval(line: &mut [[f32; 3]], u0: f64, u1: f64, color: [f32; 3]) {
    let w = line.len() as f64;
    let (u0, u1) = (u0.max(0.0), u1.min(w));
    if u1 <= u0 {
        return;
    }
    let (i0, i1) = (u0.floor() as usize, (u1.ceil() as usize).min(line.len()));
    // Partial coverage only at the two ends; the inside is a plain fill.
    let edge = |px: &mut [f32; 3], i: usize| {
        let cov = (u1.min(i as f64 + 1.0) - u0.max(i as f64)) as f32;
        *px = mix(*px, color, cov.clamp(0.0, 1.0));
    };
    edge(&mut line[i0], i0);
    if i1 > i0 + 1 {
        line[i0 + 1..i1 - 1].fill(color);
        edge(&mut line[i1 - 1], i1 - 1);
    }
}

/// Drop entries of a k-sorted active list that end before sub-scanline `k`, add those starting.
fn update_active<T>(
    items: &[T],
    next: &mut usize,
    active: &mut Vec<usize>,
    k: usize,
    range: impl Fn(&T) -> (usize, usize),
) {
    active.retain(|&i| range(&items[i]).1 >= k);
    while *next < items.len() && range(&items[*next]).0 <= k {
        if range(&items[*next]).1 >= k {
            active.push(*next);
        }
        *next += 1;
    }
}

/// Sky gradient position at image row coordinate `v`: it follows elevation, so both cameras
/// agree on the colour at a given angle.
fn sky_t(view: &View, v: f64) -> f32 {
    let elev = ((view.cy - v) / view.f).atan();
    (elev / 0.6).clamp(0.0, 1.0) as f32
}

fn draw_ground(scene: &Scene, view: &View, img: &mut [f32]) {
    let s = subrows(view.h);
    let edges = road_edges(scene, view, s);
    let quads = marking_quads(scene, view, s);
    let (mut next_e, mut next_q) = (0, 0);
    let (mut act_e, mut act_q) = (Vec::new(), Vec::new());
    let mut crossings: Vec<(f64, i32)> = Vec::new();
    let mut line = vec![[0f32; 3]; view.w];
    let mut acc = vec![[0f32; 3]; view.w];
    let hf = view.height * view.f;
    let wgt = 1.0 / s as f32;
    for j in 0..view.h {
        let row = &mut img[j * view.w * 3..(j + 1) * view.w * 3];
        if (j + 1) as f64 <= view.cy {
            // A row entirely above the horizon is one colour: average its sub-scanline samples.
            let mut c = [0f32; 3];
            for sub in 0..s {
                let t = sky_t(view, ((j * s + sub) as f64 + 0.5) / s as f64);
                let m = mix(SKY_HORIZON, SKY_ZENITH, t);
                (0..3).for_each(|k| c[k] += m[k] * wgt);
            }
            row.chunks_exact_mut(3).for_each(|p| p.copy_from_slice(&c));
            continue;
        }
        acc.iter_mut().for_each(|p| *p = [0.0; 3]);
        for sub in 0..s {
            let k = j * s + sub;
            let v = (k as f64 + 0.5) / s as f64;
            let dv = v - view.cy;
            if dv <= 0.0 {
                let c = mix(SKY_HORIZON, SKY_ZENITH, sky_t(view, v));
                line.iter_mut().for_each(|p| *p = c);
            } else {
                let d = hf / dv;
                line.iter_mut().for_each(|p| *p = GRASS);
                if d <= FAR {
                    // Road: crossings of a = d with the road edges, filled by nonzero winding.
                    update_active(&edges, &mut next_e, &mut act_e, k, |e| (e.k0, e.k1));
                    crossings.clear();
                    for &i in &act_e {
                        let e = &edges[i];
                        if (e.a0 > d) != (e.a1 > d) {
                            let b = e.b0 + (d - e.a0) * (e.b1 - e.b0) / (e.a1 - e.a0);
                            crossings.push((view.cx - view.f * b / d, e.dir));
                        }
                    }
                    crossings.sort_by(|x, y| x.0.total_cmp(&y.0));
                    let mut wind = 0;
                    for c in 0..crossings.len() {
                        wind += crossings[c].1;
                        if wind != 0 && c + 1 < crossings.len() {
                            paint_interval(&mut line, crossings[c].0, crossings[c + 1].0, ASPHALT);
                        }
                    }
                    // Paint: each convex quad meets the scanline in one interval.
                    update_active(&quads, &mut next_q, &mut act_q, k, |q| (q.k0, q.k1));
                    for &i in &act_q {
                        let q = &quads[i];
                        let (mut bmin, mut bmax) = (f64::INFINITY, f64::NEG_INFINITY);
                        for e in 0..4 {
                            let (p0, p1) = (q.pts[e], q.pts[(e + 1) % 4]);
                            if (p0.0 > d) != (p1.0 > d) {
                                let b = p0.1 + (d - p0.0) * (p1.1 - p0.1) / (p1.0 - p0.0);
                                bmin = bmin.min(b);
                                bmax = bmax.max(b);
                            }
                        }
                        if bmin < bmax {
                            paint_interval(
                                &mut line,
                                view.cx - view.f * bmax / d,
                                view.cx - view.f * bmin / d,
                                q.color,
                            );
                        }
                    }
                }
                let t = haze(d);
                line.iter_mut().for_each(|p| *p = mix(*p, SKY_HORIZON, t));
            }
            for (a, p) in acc.iter_mut().zip(&line) {
                for c in 0..3 {
                    a[c] += p[c] * wgt;
                }
            }
        }
        for (i, a) in acc.iter().enumerate() {
            row[i * 3..i * 3 + 3].copy_from_slice(a);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Object pass.

/// A planar convex face in world coordinates (x, y, z), counter-clockwise seen from outside.
struct Face {
    pts: Vec<[f64; 3]>,
    normal: [f64; 3],
    color: [f32; 3],
    /// Lamps emit: no shading, no haze. Their visor hides the light more than 60° off-axis,
    /// where the face shows this unlit colour instead.
    emissive: Option<[f32; 3]>,
}

/// A lamp reads as lit only within this cosine of its axis (visors).
const VISOR_COS: f64 = 0.5;

/// Sunlight direction (towards the sun), world frame; high, so no face goes black.
const SUN: [f64; 3] = [-0.3, 0.5, 0.812];

/// An axis-aligned box in a local frame (x forward along `pose.yaw`, y left, z up), pushed as
/// its six faces in world coordinates.
#[allow(clippy::too_many_arguments)]
fn push_box(pose: &Pose2, x: (f64, f64), y: (f64, f64), z: (f64, f64), color: [f32; 3], out: &mut Vec<Face>) {
    let (s, c) = pose.yaw.sin_cos();
    let w = |lx: f64, ly: f64, lz: f64| {
        let (wx, wy) = pose.to_world(lx, ly);
        [wx, wy, lz]
    };
    let rot = |nx: f64, ny: f64, nz: f64| [c * nx - s * ny, s * nx + c * ny, nz];
    let (x0, x1, y0, y1, z0, z1) = (x.0, x.1, y.0, y.1, z.0, z.1);
    let faces: [([f64; 3], [[f64; 3]; 4]); 6] = [
        (rot(1.0, 0.0, 0.0), [w(x1, y0, z0), w(x1, y1, z0), w(x1, y1, z1), w(x1, y0, z1)]),
        (rot(-1.0, 0.0, 0.0), [w(x0, y1, z0), w(x0, y0, z0), w(x0, y0, z1), w(x0, y1, z1)]),
        (rot(0.0, 1.0, 0.0), [w(x1, y1, z0), w(x0, y1, z0), w(x0, y1, z1), w(x1, y1, z1)]),
        (rot(0.0, -1.0, 0.0), [w(x0, y0, z0), w(x1, y0, z0), w(x1, y0, z1), w(x0, y0, z1)]),
        (rot(0.0, 0.0, 1.0), [w(x0, y0, z1), w(x1, y0, z1), w(x1, y1, z1), w(x0, y1, z1)]),
        (rot(0.0, 0.0, -1.0), [w(x0, y1, z0), w(x1, y1, z0), w(x1, y0, z0), w(x0, y0, z0)]),
    ];
    for (normal, pts) in faces {
        out.push(Face { pts: pts.to_vec(), normal, color, emissive: None });
    }
}

/// An object as a few boxes so that classes read at a glance: cars have a glass cabin on a
/// body over dark tyres, trucks a cab and a cargo box, pedestrians legs/torso/head, cyclists a
/// rider on a bike.
fn object_faces(o: &SceneObject, out: &mut Vec<Face>) {
    let b = &o.footprint;
    let pose = Pose2::new(b.cx, b.cy, b.yaw);
    let (hl, hw, h) = (b.length / 2.0, b.width / 2.0, o.height.max(0.05));
    let col = rgb(o.color);
    match o.class {
        AgentClass::Vehicle => {
            push_box(&pose, (-hl * 0.96, hl * 0.96), (-hw * 0.94, hw * 0.94), (0.0, 0.22 * h), TYRE, out);
            push_box(&pose, (-hl, hl), (-hw, hw), (0.22 * h, 0.62 * h), col, out);
            push_box(
                &pose,
                (-0.62 * hl, 0.3 * hl),
                (-hw * 0.86, hw * 0.86),
                (0.62 * h, 0.94 * h),
                GLASS,
                out,
            );
            push_box(&pose, (-0.58 * hl, 0.26 * hl), (-hw * 0.82, hw * 0.82), (0.94 * h, h), col, out);
            push_lights(&pose, hl, hw, (0.44 * h, 0.56 * h), out);
        }
        AgentClass::Truck => {
            push_box(&pose, (-hl * 0.97, hl * 0.97), (-hw * 0.95, hw * 0.95), (0.0, 0.16 * h), TYRE, out);
            push_box(&pose, (-hl, 0.6 * hl), (-hw, hw), (0.16 * h, h), col, out);
            push_box(&pose, (0.64 * hl, hl), (-hw, hw), (0.16 * h, 0.55 * h), mix(col, TYRE, 0.35), out);
            push_box(&pose, (0.64 * hl, 0.9 * hl), (-hw * 0.95, hw * 0.95), (0.55 * h, 0.78 * h), GLASS, out);
            push_lights(&pose, hl, hw, (0.2 * h, 0.28 * h), out);
        }
        AgentClass::Pedestrian => {
            let (lx, ly) = (hl.min(0.2), hw.min(0.25));
            push_box(
                &pose,
                (-lx * 0.7, lx * 0.7),
                (-ly * 0.75, ly * 0.75),
                (0.0, 0.48 * h),
                mix(col, TYRE, 0.6),
                out,
            );
            push_box(&pose, (-lx, lx), (-ly, ly), (0.48 * h, 0.85 * h), col, out);
            push_box(&pose, (-lx * 0.6, lx * 0.6), (-ly * 0.5, ly * 0.5), (0.86 * h, h), SKIN, out);
        }
        AgentClass::Cyclist => {
            push_box(&pose, (-hl, hl), (-0.05, 0.05), (0.0, 0.5 * h), TYRE, out);
            push_box(
                &pose,
                (-0.3 * hl, 0.1 * hl),
                (-hw.min(0.22), hw.min(0.22)),
                (0.5 * h, 0.86 * h),
                col,
                out,
            );
            push_box(&pose, (-0.22 * hl, 0.0), (-0.1, 0.1), (0.87 * h, h), SKIN, out);
        }
        AgentClass::Static | AgentClass::Other => {
            push_box(&pose, (-hl, hl), (-hw, hw), (0.0, h), col, out);
        }
    }
}

/// Red tail lights at the rear corners and pale headlights at the front, as flat panels 2 cm
/// proud of the body ends: they tell a leading vehicle from an oncoming one.
fn push_lights(pose: &Pose2, hl: f64, hw: f64, z: (f64, f64), out: &mut Vec<Face>) {
    let lw = (0.25 * hw).min(0.3);
    let (s, c) = pose.yaw.sin_cos();
    for (x, sign, color) in [(-hl - 0.02, -1.0, TAIL_LIGHT), (hl + 0.02, 1.0, HEADLIGHT)] {
        for (y0, y1) in [(hw - 0.05 - lw, hw - 0.05), (-hw + 0.05, -hw + 0.05 + lw)] {
            let p = |ly: f64, lz: f64| {
                let (wx, wy) = pose.to_world(x, ly);
                [wx, wy, lz]
            };
            out.push(Face {
                pts: vec![p(y0, z.0), p(y1, z.0), p(y1, z.1), p(y0, z.1)],
                normal: [sign * c, sign * s, 0.0],
                color,
                emissive: None,
            });
        }
    }
}

/// Lamp offsets above/below the housing centre: red on top, green at the bottom.
fn lamp_offset(state: LightState) -> f64 {
    match state {
        LightState::Red => 0.33,
        LightState::Yellow => 0.0,
        LightState::Green => -0.33,
    }
}

fn lamp_color(state: LightState, lit: bool) -> [f32; 3] {
    match (state, lit) {
        (LightState::Red, true) => [255.0, 40.0, 30.0],
        (LightState::Yellow, true) => [255.0, 200.0, 20.0],
        (LightState::Green, true) => [40.0, 255.0, 90.0],
        (LightState::Red, false) => [60.0, 24.0, 22.0],
        (LightState::Yellow, false) => [60.0, 50.0, 18.0],
        (LightState::Green, false) => [20.0, 52.0, 30.0],
    }
}

/// A traffic light: a pole, a dark housing, three lamps on the side it faces (lit one bright).
fn light_faces(l: &TrafficLight, out: &mut Vec<Face>) {
    let pose = Pose2::new(l.x, l.y, l.facing_yaw);
    push_box(&pose, (-0.2, -0.06), (-0.07, 0.07), (0.0, l.z - 0.5), POLE, out);
    push_box(&pose, (-0.15, 0.15), (-0.2, 0.2), (l.z - 0.55, l.z + 0.55), HOUSING, out);
    for state in [LightState::Red, LightState::Yellow, LightState::Green] {
        let zc = l.z + lamp_offset(state);
        let r = 0.12;
        let corner = |ly: f64, lz: f64| {
            let (x, y) = pose.to_world(0.16, ly);
            [x, y, lz]
        };
        let (s, c) = pose.yaw.sin_cos();
        out.push(Face {
            pts: vec![corner(-r, zc - r), corner(r, zc - r), corner(r, zc + r), corner(-r, zc + r)],
            normal: [c, s, 0.0],
            color: lamp_color(state, state == l.state),
            emissive: Some(lamp_color(state, false)),
        });
    }
}

/// Clip a polygon (camera frame) to a ≥ NEAR (Sutherland–Hodgman).
fn clip_near(pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(pts.len() + 2);
    for i in 0..pts.len() {
        let (p, q) = (pts[i], pts[(i + 1) % pts.len()]);
        let (pin, qin) = (p[0] >= NEAR, q[0] >= NEAR);
        if pin {
            out.push(p);
        }
        if pin != qin {
            let t = (NEAR - p[0]) / (q[0] - p[0]);
            out.push([NEAR, p[1] + t * (q[1] - p[1]), p[2] + t * (q[2] - p[2])]);
        }
    }
    out
}

fn draw_face(view: &View, face: &Face, img: &mut [f32], zbuf: &mut [f32]) {
    let cam: Vec<[f64; 3]> = face.pts.iter().map(|p| view.to_cam(p[0], p[1], p[2])).collect();
    // Back-face culling: the camera (origin) must be on the outer side of the face plane.
    let (s, c) = view.pose.yaw.sin_cos();
    let n =
        [c * face.normal[0] + s * face.normal[1], -s * face.normal[0] + c * face.normal[1], face.normal[2]];
    if n[0] * cam[0][0] + n[1] * cam[0][1] + n[2] * cam[0][2] >= 0.0 {
        return;
    }
    let clipped = clip_near(&cam);
    if clipped.len() < 3 {
        return;
    }
    let mut color = face.color;
    if let Some(off) = face.emissive {
        let dist = (cam[0][0].powi(2) + cam[0][1].powi(2) + cam[0][2].powi(2)).sqrt();
        if -(n[0] * cam[0][0] + n[1] * cam[0][1] + n[2] * cam[0][2]) < VISOR_COS * dist {
            color = off;
        }
    } else {
        let lambert = (face.normal[0] * SUN[0] + face.normal[1] * SUN[1] + face.normal[2] * SUN[2]).max(0.0);
        let shade = (0.62 + 0.38 * lambert) as f32;
        color = color.map(|x| x * shade);
        let centre = clipped.iter().fold(0.0, |acc, p| acc + p[0]) / clipped.len() as f64;
        color = mix(color, SKY_HORIZON, haze(centre));
    }
    let proj: Vec<(f64, f64, f64)> = clipped
        .iter()
        .map(|&p| {
            let (u, v) = view.project(p);
            (u, v, 1.0 / p[0])
        })
        .collect();
    for i in 1..proj.len() - 1 {
        draw_triangle(view, [proj[0], proj[i], proj[i + 1]], color, img, zbuf);
    }
}

/// Fill a screen triangle (u, v, 1/depth) at pixel centres, keeping the nearest surface.
fn draw_triangle(view: &View, t: [(f64, f64, f64); 3], color: [f32; 3], img: &mut [f32], zbuf: &mut [f32]) {
    let area = (t[1].0 - t[0].0) * (t[2].1 - t[0].1) - (t[1].1 - t[0].1) * (t[2].0 - t[0].0);
    if area.abs() < 1e-12 {
        return;
    }
    let vmin = t.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let vmax = t.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let j0 = (vmin - 0.5).ceil().max(0.0);
    let j1 = (vmax - 0.5).floor().min(view.h as f64 - 1.0);
    if j0 > j1 {
        return;
    }
    // Barycentric weight k as an affine function of the pixel centre, w_k = A_k·u + B_k·v + C_k,
    // normalised so the three sum to one and are ≥ 0 inside (either winding).
    let inv_area = 1.0 / area;
    let coef = |p: (f64, f64, f64), q: (f64, f64, f64)| {
        let (a, b) = (-(q.1 - p.1) * inv_area, (q.0 - p.0) * inv_area);
        (a, b, -(a * p.0 + b * p.1))
    };
    let e = [coef(t[1], t[2]), coef(t[2], t[0]), coef(t[0], t[1])];
    // 1/depth is affine on the screen as well: its coefficients are the weighted sums.
    let dz = (0..3).fold((0.0, 0.0, 0.0), |acc, k| {
        (acc.0 + e[k].0 * t[k].2, acc.1 + e[k].1 * t[k].2, acc.2 + e[k].2 * t[k].2)
    });
    const EPS: f64 = 1e-9;
    let wmax = view.w as f64 - 1.0;
    for j in j0 as usize..=j1 as usize {
        let v = j as f64 + 0.5;
        // Each weight bounds u on one side; their intersection is this row's span.
        let (mut ulo, mut uhi) = (f64::NEG_INFINITY, f64::INFINITY);
        for &(a, b, c) in &e {
            let rest = b * v + c;
            if a > 0.0 {
                ulo = ulo.max((-EPS - rest) / a);
            } else if a < 0.0 {
                uhi = uhi.min((-EPS - rest) / a);
            } else if rest < -EPS {
                uhi = f64::NEG_INFINITY;
            }
        }
        let i0 = (ulo - 0.5).ceil().max(0.0);
        let i1 = (uhi - 0.5).floor().min(wmax);
        if i0 > i1 {
            continue;
        }
        let row = j * view.w;
        for i in i0 as usize..=i1 as usize {
            let u = i as f64 + 0.5;
            let inv = (dz.0 * u + dz.1 * v + dz.2) as f32;
            let p = row + i;
            if inv > zbuf[p] {
                zbuf[p] = inv;
                img[p * 3..p * 3 + 3].copy_from_slice(&color);
            }
        }
    }
}

/// The lit lamp also covers at least the pixel it falls in, so the light state survives very
/// low resolutions where the 24 cm lamp is far below a pixel.
fn draw_lamp_glow(view: &View, l: &TrafficLight, img: &mut [f32], zbuf: &mut [f32]) {
    let (s, c) = l.facing_yaw.sin_cos();
    let (lx, ly) = (l.x + 0.17 * c, l.y + 0.17 * s);
    let z = l.z + lamp_offset(l.state);
    // Only from within the visor's cone around the lamp axis.
    let (dx, dy, dz) = (view.pose.x - lx, view.pose.y - ly, view.height - z);
    if dx * c + dy * s < VISOR_COS * (dx * dx + dy * dy + dz * dz).sqrt() {
        return;
    }
    let p = view.to_cam(lx, ly, z);
    if p[0] < NEAR {
        return;
    }
    let (u, v) = view.project(p);
    if u < 0.0 || v < 0.0 || u >= view.w as f64 || v >= view.h as f64 {
        return;
    }
    let (i, j) = (u as usize, v as usize);
    let px = j * view.w + i;
    let inv = (1.0 / p[0]) as f32;
    // Slack: the lamp sits on the housing's front face, which may own this pixel already.
    if inv * 1.02 >= zbuf[px] {
        zbuf[px] = zbuf[px].max(inv);
        img[px * 3..px * 3 + 3].copy_from_slice(&lamp_color(l.state, true));
    }
}

/// A hand-built scene for tests and benches: a straight 3-lane road (lanes 3.5 m,
/// y ∈ [−5.25, 5.25]) with edge lines and dashed dividers, a crossing road at x ∈ [55, 70] with a
/// stop line, a red light, a lead car, two more vehicles, a truck and a pedestrian on the verge.
/// Built with `cfg(test)` or the `fixtures` feature, like `data::fixtures`.
#[cfg(any(test, feature = "fixtures"))]
pub fn demo_scene() -> Scene {
    use crate::geometry::{DrivableArea, OrientedBox, Polygon};
    let white = [235, 235, 235];
    let line = |y: f64, dashed: bool, color: [u8; 3]| Marking {
        points: vec![(-40.0, y), (55.0, y)],
        width: 0.15,
        dashed,
        color,
    };
    let far = |y: f64, dashed: bool| Marking {
        points: vec![(70.0, y), (300.0, y)],
        width: 0.15,
        dashed,
        color: white,
    };
    let mut markings = vec![
        line(5.1, false, white),
        line(-5.1, false, white),
        line(1.75, true, white),
        line(-1.75, true, white),
        far(5.1, false),
        far(-5.1, false),
        far(1.75, true),
        far(-1.75, true),
    ];
    markings.push(Marking {
        points: vec![(54.0, -5.25), (54.0, 5.25)],
        width: 0.45,
        dashed: false,
        color: white,
    });
    let car = |cx: f64, cy: f64, yaw: f64, color: [u8; 3]| SceneObject {
        footprint: OrientedBox { cx, cy, yaw, length: 4.6, width: 1.9 },
        height: 1.5,
        color,
        class: AgentClass::Vehicle,
    };
    Scene {
        road: DrivableArea {
            polygons: vec![
                Polygon::rect(-40.0, -5.25, 300.0, 5.25),
                Polygon::rect(55.0, -200.0, 70.0, 200.0),
            ],
        },
        markings,
        objects: vec![
            car(16.0, 0.0, 0.0, [200, 30, 30]),
            car(28.0, 3.5, 0.02, [40, 90, 200]),
            car(62.0, -20.0, std::f64::consts::FRAC_PI_2, [230, 200, 60]),
            SceneObject {
                footprint: OrientedBox { cx: 40.0, cy: -3.5, yaw: 0.0, length: 9.0, width: 2.5 },
                height: 3.4,
                color: [225, 225, 220],
                class: AgentClass::Truck,
            },
            SceneObject {
                footprint: OrientedBox { cx: 12.0, cy: 6.5, yaw: -1.2, length: 0.5, width: 0.6 },
                height: 1.75,
                color: [230, 120, 30],
                class: AgentClass::Pedestrian,
            },
        ],
        lights: vec![TrafficLight {
            x: 54.5,
            y: -6.5,
            z: 4.5,
            facing_yaw: std::f64::consts::PI,
            state: LightState::Red,
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{DrivableArea, OrientedBox, Polygon};

    /// 64×40, 90° HFOV ⇒ f = 32 px, principal point (32, 20); the lens sits at the world origin,
    /// 1.5 m above the road, looking along +x.
    fn cam90() -> PinholeCamera {
        PinholeCamera {
            ego: Pose2::new(-1.8, 0.0, 0.0),
            hfov_rad: std::f64::consts::FRAC_PI_2,
            width: 64,
            height: 40,
            mount_forward: 1.8,
            mount_height: 1.5,
        }
    }

    fn px(img: &[u8], w: usize, i: usize, j: usize) -> [u8; 3] {
        let o = (j * w + i) * 3;
        [img[o], img[o + 1], img[o + 2]]
    }

    fn block(cx: f64, cy: f64, length: f64, width: f64, height: f64, color: [u8; 3]) -> SceneObject {
        SceneObject {
            footprint: OrientedBox { cx, cy, yaw: 0.0, length, width },
            height,
            color,
            class: AgentClass::Static,
        }
    }

    fn magenta(p: [u8; 3]) -> bool {
        p[0] > 120 && p[1] < 60 && p[2] > 120
    }

    fn road_scene() -> Scene {
        Scene {
            road: DrivableArea { polygons: vec![Polygon::rect(-10.0, -20.0, 200.0, 20.0)] },
            ..Default::default()
        }
    }

    #[test]
    fn projection_matches_hand_computed_pixels() {
        let cam = cam90();
        assert!((focal_px(&cam) - 32.0).abs() < 1e-9);
        // Ground point 6 m ahead, 2 m left: u = 32 − 32·2/6, v = 20 + 32·1.5/6 = 28.
        let (u, v) = project_point(&cam, 6.0, 2.0, 0.0).unwrap();
        assert!((u - (32.0 - 64.0 / 6.0)).abs() < 1e-9 && (v - 28.0).abs() < 1e-9, "{u} {v}");
        assert!(project_point(&cam, -1.0, 0.0, 0.0).is_none());
        // A 2 m wide, 3 m tall face 10 m ahead spans u ∈ [28.8, 35.2], v ∈ [15.2, 24.8]: pixel
        // centres of columns 29..=34 and rows 15..=24 are inside, their neighbours are not.
        let scene =
            Scene { objects: vec![block(10.5, 0.0, 1.0, 2.0, 3.0, [255, 0, 255])], ..Default::default() };
        let img = render_camera(&scene, &cam);
        assert_eq!(img.len(), 64 * 40 * 3);
        for j in 0..40 {
            for i in 0..64 {
                let inside = (29..=34).contains(&i) && (15..=24).contains(&j);
                assert_eq!(magenta(px(&img, 64, i, j)), inside, "pixel ({i}, {j}): {:?}", px(&img, 64, i, j));
            }
        }
    }

    #[test]
    fn ground_paint_lands_on_the_computed_row() {
        // A stop line across the road at a ∈ [5.497, 5.797] projects to v ∈ [28.28, 28.73]:
        // only row 28 gets paint. Row 28's centre (v = 28.5) sees the ground at a = 48 / 8.5.
        let mut scene = road_scene();
        let a = 48.0 / 8.5;
        scene.markings.push(Marking {
            points: vec![(a, -10.0), (a, 10.0)],
            width: 0.3,
            dashed: false,
            color: [255, 255, 255],
        });
        let img = render_camera(&scene, &cam90());
        let road = px(&img, 64, 32, 35);
        let lum = |p: [u8; 3]| p.iter().map(|&c| c as u32).sum::<u32>();
        assert!(lum(px(&img, 64, 32, 28)) > lum(road) + 150, "{:?} vs {road:?}", px(&img, 64, 32, 28));
        for j in [26, 27, 29, 30] {
            assert!(lum(px(&img, 64, 32, j)).abs_diff(lum(road)) < 12, "row {j}: {:?}", px(&img, 64, 32, j));
        }
        // A line along x, 2 m left: at row 28 it passes u ≈ 32 − 32·2/a = 20.67 ⇒ column 20 is
        // the brightest of that row.
        let mut scene = road_scene();
        scene.markings.push(Marking {
            points: vec![(3.0, 2.0), (100.0, 2.0)],
            width: 0.2,
            dashed: false,
            color: [255, 255, 255],
        });
        let img = render_camera(&scene, &cam90());
        let best = (0..64).max_by_key(|&i| lum(px(&img, 64, i, 28))).unwrap();
        assert_eq!(best, 20);
    }

    #[test]
    fn horizon_splits_sky_and_ground() {
        for kind in CameraKind::ALL {
            for (w, h) in [(64, 40), (48, 30)] {
                let cfg = CameraConfig { width: w, height: h, ..Default::default() };
                let cam = camera_for(kind, Pose2::new(3.0, -2.0, 0.7), &cfg);
                let img = render_camera(&Scene::default(), &cam);
                let horizon = h / 2;
                for i in [0, w / 2, w - 1] {
                    let sky = px(&img, w, i, horizon - 1);
                    let ground = px(&img, w, i, horizon);
                    assert!(sky[2] > sky[1] && sky[1] > sky[0], "{kind:?} sky {sky:?}");
                    assert!(ground[1] > ground[0] && ground[1] > ground[2], "{kind:?} ground {ground:?}");
                }
            }
        }
    }

    #[test]
    fn near_box_occludes_far_box_in_any_order() {
        let near = block(8.0, 0.0, 2.0, 2.0, 2.0, [255, 0, 0]);
        let far = block(20.0, 0.0, 2.0, 6.0, 6.0, [0, 0, 255]);
        let a = render_camera(
            &Scene { objects: vec![near.clone(), far.clone()], ..Default::default() },
            &cam90(),
        );
        let b = render_camera(&Scene { objects: vec![far, near], ..Default::default() }, &cam90());
        assert_eq!(a, b, "draw order must not matter");
        // Centre column: the near (red) box covers the image centre; the far one shows above it.
        let c = px(&a, 64, 32, 22);
        assert!(c[0] > 120 && c[2] < 60, "centre {c:?}");
        let top = px(&a, 64, 32, 14);
        assert!(top[2] > 120 && top[0] < 60, "above the near box {top:?}");
    }

    #[test]
    fn near_plane_clipping_keeps_boxes_beside_the_camera() {
        // A bus alongside the ego, from 10 m behind to 10 m ahead, 2.5 m to the left.
        let bus = block(0.0, 3.75, 20.0, 2.5, 3.0, [255, 0, 255]);
        let img = render_camera(&Scene { objects: vec![bus], ..Default::default() }, &cam90());
        // Its right side runs from the left image edge towards the vanishing point.
        assert!(magenta(px(&img, 64, 0, 20)) && magenta(px(&img, 64, 10, 20)));
        assert!(!magenta(px(&img, 64, 40, 20)));
    }

    #[test]
    fn road_union_and_holes() {
        // Two overlapping rectangles and a hole: overlap is road, the hole is grass.
        let mut p = Polygon::rect(0.0, -10.0, 50.0, 10.0);
        p.holes.push(vec![(8.0, -1.0), (8.0, 1.0), (12.0, 1.0), (12.0, -1.0)]);
        let q = Polygon { exterior: vec![(5.0, 0.0), (5.0, 20.0), (30.0, 20.0), (30.0, 0.0)], holes: vec![] };
        let scene = Scene { road: DrivableArea { polygons: vec![p, q] }, ..Default::default() };
        let cam = PinholeCamera { width: 256, height: 160, ..cam90() };
        let img = render_camera(&scene, &cam);
        let at = |x: f64, y: f64| {
            let (u, v) = project_point(&cam, x, y, 0.0).unwrap();
            px(&img, 256, u as usize, v as usize)
        };
        let grassy = |p: [u8; 3]| p[1] as i32 > p[0] as i32 + 20;
        assert!(!grassy(at(20.0, 5.0)), "overlap of two polygons is road");
        assert!(!grassy(at(20.0, -5.0)));
        assert!(grassy(at(10.0, 0.0)), "hole is not road");
        assert!(grassy(at(20.0, -15.0)), "outside");
    }

    #[test]
    fn dashes_follow_the_3_on_6_off_pattern() {
        let cam = PinholeCamera { width: 256, height: 160, ..cam90() };
        let mut scene = road_scene();
        scene.markings.push(Marking {
            points: vec![(2.0, -1.0), (60.0, -1.0)],
            width: 0.3,
            dashed: true,
            color: [255, 255, 255],
        });
        let img = render_camera(&scene, &cam);
        let lum = |x: f64| {
            let (u, v) = project_point(&cam, x, -1.0, 0.0).unwrap();
            px(&img, 256, u as usize, v as usize).iter().map(|&c| c as u32).sum::<u32>()
        };
        // Painted [2 + 9n, 5 + 9n): sample mid-dash and mid-gap.
        for n in 1..4 {
            let (on, off) = (lum(3.5 + 9.0 * n as f64), lum(8.0 + 9.0 * n as f64));
            assert!(on > off + 100, "dash {n}: on {on} off {off}");
        }
    }

    #[test]
    fn traffic_light_state_is_visible_only_inside_the_visor_cone() {
        let states = [LightState::Red, LightState::Yellow, LightState::Green];
        for kind in CameraKind::ALL {
            for (w, h) in [(64, 40), (512, 320)] {
                let cfg = CameraConfig { width: w, height: h, ..Default::default() };
                let cam = camera_for(kind, Pose2::IDENTITY, &cfg);
                for state in states {
                    // Head-on, 52° off-axis (inside the visor), 90° off-axis and from behind.
                    let pi = std::f64::consts::PI;
                    for (facing, visible) in [(pi, true), (pi - 0.9, true), (pi / 2.0, false), (0.0, false)] {
                        let light = TrafficLight { x: 40.0, y: -1.0, z: 5.0, facing_yaw: facing, state };
                        let img = render_camera(&Scene { lights: vec![light], ..road_scene() }, &cam);
                        for other in states {
                            let lit = rgb_u8(lamp_color(other, true));
                            let n = img.chunks(3).filter(|p| *p == lit).count();
                            let expect = visible && other == state;
                            assert_eq!(
                                n > 0,
                                expect,
                                "{kind:?} {w}×{h} {state:?} facing {facing}: {other:?} {n}"
                            );
                        }
                    }
                }
            }
        }
    }

    fn rgb_u8(c: [f32; 3]) -> [u8; 3] {
        c.map(|x| x as u8)
    }

    #[test]
    fn rendering_is_deterministic_and_follows_the_ego() {
        let scene = demo_scene();
        let cfg = CameraConfig::default();
        for kind in CameraKind::ALL {
            let cam = camera_for(kind, Pose2::IDENTITY, &cfg);
            let a = render_camera(&scene, &cam);
            assert_eq!(a, render_camera(&scene.clone(), &cam));
            let moved = camera_for(kind, Pose2::new(2.0, 0.0, 0.0), &cfg);
            assert_ne!(a, render_camera(&scene, &moved));
        }
    }
}
