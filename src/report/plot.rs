//! Figures drawn on the crate's own canvas: a small x/y plot with error bars, and the App.-C
//! efficiency curve (reasoning tokens per completion vs ADE over the (K, B) sweep).
use anyhow::Result;

use super::{reasoning_tokens, Results, RowKind, Table1Row};
use crate::viz::canvas::{text_width, Canvas};

/// One plotted point: position, half-height of its error bar, label.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub err: Option<f64>,
    pub label: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub points: Vec<Point>,
    /// Join the points (in the given order) with a line.
    pub line: bool,
}

/// Axis ticks: a "nice" step (1, 2 or 5 × 10^n) giving about `n` intervals over [lo, hi].
pub fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    // The 1, 2 or 5 × 10^n step nearest the raw one (in ratio).
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .min_by(|a, b| (a / raw).ln().abs().total_cmp(&(b / raw).ln().abs()))
        .expect("candidates");
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    format!("{v:.decimals$}")
}

const INK: [u8; 3] = [30, 30, 34];
const GRID: [u8; 3] = [225, 225, 230];

/// Data → pixel mapping of a plot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotFrame {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    l: f64,
    t: f64,
    pw: f64,
    ph: f64,
}

impl PlotFrame {
    pub fn to_px(&self, x: f64, y: f64) -> (f64, f64) {
        (
            self.l + (x - self.x0) / (self.x1 - self.x0) * self.pw,
            self.t + (1.0 - (y - self.y0) / (self.y1 - self.y0)) * self.ph,
        )
    }
}

/// An x/y plot of `series` on a `w × h` canvas.
pub fn xy_plot(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    w: usize,
    h: usize,
) -> (Canvas, PlotFrame) {
    let mut c = Canvas::new(w, h, [255, 255, 255]);
    let (l, r, t, b) = (70.0, 70.0, 40.0, 60.0);
    let (pw, ph) = (w as f64 - l - r, h as f64 - t - b);
    let pts: Vec<&Point> = series.iter().flat_map(|s| &s.points).collect();
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in &pts {
        let e = p.err.unwrap_or(0.0);
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(p.y - e);
        y1 = y1.max(p.y + e);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    // Pad the ranges so points do not sit on the frame.
    let (dx, dy) = ((x1 - x0).max(1.0) * 0.08, (y1 - y0).max(1e-3) * 0.12);
    let (x0, x1, y0, y1) = ((x0 - dx).max(0.0), x1 + dx, y0 - dy, y1 + dy);
    let f = PlotFrame { x0, x1, y0, y1, l, t, pw, ph };
    let px = |x: f64| f.to_px(x, y0).0;
    let py = |y: f64| f.to_px(x0, y).1;
    let xt = ticks(x0, x1, 6);
    let yt = ticks(y0, y1, 5);
    let xs = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
    let ys = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
    for &v in &xt {
        c.fill_rect(px(v) as i64, t as i64, 1, ph as i64, GRID, 1.0);
        let s = fmt_tick(v, xs);
        c.text(px(v) as i64 - text_width(&s, 1) / 2, (t + ph + 6.0) as i64, &s, 1, INK);
    }
    for &v in &yt {
        c.fill_rect(l as i64, py(v) as i64, pw as i64, 1, GRID, 1.0);
        let s = fmt_tick(v, ys);
        c.text(l as i64 - 6 - text_width(&s, 1), py(v) as i64 - 3, &s, 1, INK);
    }
    c.fill_rect(l as i64, (t + ph) as i64, pw as i64 + 1, 1, INK, 1.0);
    c.fill_rect(l as i64, t as i64, 1, ph as i64 + 1, INK, 1.0);
    c.text(l as i64, 12, title, 2, INK);
    c.text(l as i64 + (pw as i64 - text_width(x_label, 1)) / 2, (t + ph + 22.0) as i64, x_label, 1, INK);
    c.text(6, t as i64 - 14, y_label, 1, INK);
    for s in series {
        if s.line && s.points.len() > 1 {
            let line: Vec<(f64, f64)> = s.points.iter().map(|p| (px(p.x), py(p.y))).collect();
            c.polyline(&line, 2.0, s.color);
        }
        for p in &s.points {
            let (u, v) = (px(p.x), py(p.y));
            if let Some(e) = p.err.filter(|e| *e > 0.0) {
                c.polyline(&[(u, py(p.y - e)), (u, py(p.y + e))], 1.0, s.color);
                c.polyline(&[(u - 4.0, py(p.y - e)), (u + 4.0, py(p.y - e))], 1.0, s.color);
                c.polyline(&[(u - 4.0, py(p.y + e)), (u + 4.0, py(p.y + e))], 1.0, s.color);
            }
            c.disc(u, v, 4.5, s.color, 1.0);
            c.text(u as i64 + 7, v as i64 - 10, &p.label, 1, INK);
        }
    }
    // Legend, top right (ADE falls with the budget, so that corner is usually empty).
    let lw = series.iter().map(|s| text_width(&s.name, 1)).max().unwrap_or(0) + 26;
    let (lx, mut ly) = ((l + pw) as i64 - lw - 4, t as i64 + 8);
    c.fill_rect(lx - 4, ly - 4, lw + 6, 12 * series.len() as i64 + 6, [255, 255, 255], 0.85);
    for s in series {
        c.fill_rect(lx, ly + 1, 12, 5, s.color, 1.0);
        c.text(lx + 18, ly, &s.name, 1, INK);
        ly += 12;
    }
    (c, f)
}

/// App. C's efficiency curve: the sweep's latent rows (GT LWM, no RL) at their reasoning-token
/// cost, plus the LWM0-only* point; `None` when there is no sweep point.
pub fn efficiency_curve(res: &Results) -> Result<Option<Canvas>> {
    let sweep = res.sweep();
    if sweep.is_empty() {
        return Ok(None);
    }
    let mut by_b: std::collections::BTreeMap<usize, Vec<Point>> = Default::default();
    for r in &sweep {
        if let RowKind::Model { k, b, .. } = r.kind {
            let a = r.ade();
            by_b.entry(b).or_default().push(Point {
                x: reasoning_tokens(r) as f64,
                y: a.mean(),
                err: a.sd(),
                label: format!("K={k} B={b}"),
            });
        }
    }
    let colors = [[200, 60, 40], [40, 110, 200], [40, 150, 70], [150, 80, 180]];
    let mut series: Vec<Series> = by_b
        .into_iter()
        .enumerate()
        .map(|(i, (b, points))| Series {
            name: format!("latent CoT*, B = {b}"),
            color: colors[i % colors.len()],
            points,
            line: true,
        })
        .collect();
    if let Some(base) = res.table1(Table1Row::Lwm0Star) {
        let a = base.ade();
        series.push(Series {
            name: "LWM0-only* (no reasoning)".into(),
            color: [90, 90, 90],
            points: vec![Point {
                x: reasoning_tokens(base) as f64,
                y: a.mean(),
                err: a.sd(),
                label: "LWM0".into(),
            }],
            line: false,
        });
    }
    let (c, _) = xy_plot(
        "Efficiency curve (GT LWM, no RL)",
        "reasoning tokens per completion",
        "ADE (m)",
        &series,
        720,
        480,
    );
    Ok(Some(c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_inside() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(1.23, 1.61, 5);
        assert_eq!(t.len(), 4, "{t:?}");
        assert!((t[0] - 1.3).abs() < 1e-9 && (t[3] - 1.6).abs() < 1e-9, "{t:?}");
        assert!(ticks(0.0, 130.0, 6).iter().all(|v| v % 20.0 == 0.0));
    }

    #[test]
    fn points_land_where_their_values_say() {
        let s = Series {
            name: "s".into(),
            color: [255, 0, 0],
            points: vec![
                Point { x: 10.0, y: 2.0, err: None, label: String::new() },
                Point { x: 110.0, y: 1.0, err: Some(0.1), label: String::new() },
            ],
            line: false,
        };
        let (c, f) = xy_plot("t", "x", "y", std::slice::from_ref(&s), 400, 300);
        let at = |x: f64, y: f64| {
            let (u, v) = f.to_px(x, y);
            c.get(u as usize, v as usize)
        };
        assert_eq!(at(10.0, 2.0), [255, 0, 0]);
        assert_eq!(at(110.0, 1.0), [255, 0, 0]);
        // The error bar reaches 1.0 ± 0.1, the disc alone would not.
        assert_eq!(at(110.0, 1.09), [255, 0, 0]);
        assert_ne!(at(60.0, 1.5), [255, 0, 0]);
        // Higher ADE is drawn higher up; more tokens further right.
        assert!(f.to_px(10.0, 2.0).1 < f.to_px(110.0, 1.0).1);
        assert!(f.to_px(10.0, 2.0).0 < f.to_px(110.0, 1.0).0);
    }
}
