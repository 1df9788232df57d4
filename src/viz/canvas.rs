//! An RGB canvas with the few primitives the pictures need: filled polygons (with holes),
//! thick polylines, discs, scaled image blits and a 5×7 bitmap font for short labels.
use std::path::Path;

use anyhow::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    /// `height × width × 3`, row-major.
    pub pixels: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize, bg: [u8; 3]) -> Self {
        Canvas { width, height, pixels: bg.repeat(width * height) }
    }

    pub fn get(&self, i: usize, j: usize) -> [u8; 3] {
        let o = (j * self.width + i) * 3;
        [self.pixels[o], self.pixels[o + 1], self.pixels[o + 2]]
    }

    /// Blend `c` over pixel (i, j) with opacity `alpha`; off-canvas pixels are ignored.
    pub fn blend(&mut self, i: i64, j: i64, c: [u8; 3], alpha: f32) {
        if i < 0 || j < 0 || i >= self.width as i64 || j >= self.height as i64 {
            return;
        }
        let o = (j as usize * self.width + i as usize) * 3;
        for k in 0..3 {
            let old = self.pixels[o + k] as f32;
            self.pixels[o + k] = (old + (c[k] as f32 - old) * alpha).round() as u8;
        }
    }

    pub fn fill_rect(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: [u8; 3], alpha: f32) {
        for j in y0.max(0)..(y0 + h).min(self.height as i64) {
            for i in x0.max(0)..(x0 + w).min(self.width as i64) {
                self.blend(i, j, c, alpha);
            }
        }
    }

    /// Fill the even-odd interior of `rings` (pixel coordinates) at pixel centres.
    pub fn fill_polygon(&mut self, rings: &[Vec<(f64, f64)>], c: [u8; 3], alpha: f32) {
        let vmin = rings.iter().flatten().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let vmax = rings.iter().flatten().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        if !vmin.is_finite() || !vmax.is_finite() {
            return;
        }
        let j0 = (vmin - 0.5).ceil().max(0.0) as i64;
        let j1 = (vmax - 0.5).floor().min(self.height as f64 - 1.0) as i64;
        let mut xs = Vec::new();
        for j in j0..=j1 {
            let v = j as f64 + 0.5;
            xs.clear();
            for ring in rings {
                for k in 0..ring.len() {
                    let (p, q) = (ring[k], ring[(k + 1) % ring.len()]);
                    if (p.1 > v) != (q.1 > v) {
                        xs.push(p.0 + (v - p.1) * (q.0 - p.0) / (q.1 - p.1));
                    }
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                let i0 = (pair[0] - 0.5).ceil().max(0.0) as i64;
                let i1 = (pair[1] - 0.5).floor().min(self.width as f64 - 1.0) as i64;
                for i in i0..=i1 {
                    self.blend(i, j, c, alpha);
                }
            }
        }
    }

    pub fn disc(&mut self, cx: f64, cy: f64, r: f64, c: [u8; 3], alpha: f32) {
        let (j0, j1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
        let (i0, i1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
        for j in j0..=j1 {
            for i in i0..=i1 {
                let (du, dv) = (i as f64 + 0.5 - cx, j as f64 + 0.5 - cy);
                if du * du + dv * dv <= r * r {
                    self.blend(i, j, c, alpha);
                }
            }
        }
    }

    /// A polyline of the given width with round joints (opaque, so joints do not double-blend).
    pub fn polyline(&mut self, pts: &[(f64, f64)], width: f64, c: [u8; 3]) {
        let hw = (width / 2.0).max(0.5);
        for s in pts.windows(2) {
            let (p, q) = (s[0], s[1]);
            let (dx, dy) = (q.0 - p.0, q.1 - p.1);
            let len = (dx * dx + dy * dy).sqrt();
            if len > 1e-9 {
                let (nx, ny) = (-dy / len * hw, dx / len * hw);
                let quad = vec![
                    (p.0 + nx, p.1 + ny),
                    (q.0 + nx, q.1 + ny),
                    (q.0 - nx, q.1 - ny),
                    (p.0 - nx, p.1 - ny),
                ];
                self.fill_polygon(&[quad], c, 1.0);
            }
        }
        if width > 2.0 {
            for p in pts {
                self.disc(p.0, p.1, hw, c, 1.0);
            }
        }
    }

    /// Copy an `h × w × 3` image with its top-left at (x0, y0), each pixel as a `scale²` block.
    pub fn blit(&mut self, img: &[u8], w: usize, h: usize, x0: usize, y0: usize, scale: usize) {
        for j in 0..h * scale {
            let y = y0 + j;
            if y >= self.height {
                break;
            }
            for i in 0..(w * scale).min(self.width.saturating_sub(x0)) {
                let src = ((j / scale) * w + i / scale) * 3;
                let dst = (y * self.width + x0 + i) * 3;
                self.pixels[dst..dst + 3].copy_from_slice(&img[src..src + 3]);
            }
        }
    }

    /// Draw `text` with its top-left at (x, y); each font pixel is a `scale²` block. Lower case
    /// is drawn as upper case; characters without a glyph as '?'. Returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, c: [u8; 3]) -> i64 {
        let mut cx = x;
        for ch in text.chars() {
            let g = glyph(ch.to_ascii_uppercase());
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits >> (4 - col) & 1 == 1 {
                        self.fill_rect(cx + col * scale, y + row as i64 * scale, scale, scale, c, 1.0);
                    }
                }
            }
            cx += 6 * scale;
        }
        cx - x
    }

    pub fn write_png(&self, path: &Path) -> Result<()> {
        super::png_io::write_png(path, self.width, self.height, &self.pixels)
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub fn text_width(text: &str, scale: i64) -> i64 {
    text.chars().count() as i64 * 6 * scale
}

/// 5×7 glyphs, one byte per row, bit 4 the leftmost column.
fn glyph(c: char) -> [u8; 7] {
    match c {
        ' ' => [0; 7],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        ';' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x04, 0x08],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '*' => [0x00, 0x04, 0x15, 0x0E, 0x15, 0x04, 0x00],
        '!' => [0x04, 0x04, 0x04, 0x04, 0x04, 0x00, 0x04],
        '\'' => [0x04, 0x04, 0x08, 0x00, 0x00, 0x00, 0x00],
        '|' => [0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_fill_respects_holes() {
        let mut c = Canvas::new(20, 20, [0, 0, 0]);
        let outer = vec![(2.0, 2.0), (18.0, 2.0), (18.0, 18.0), (2.0, 18.0)];
        let hole = vec![(8.0, 8.0), (12.0, 8.0), (12.0, 12.0), (8.0, 12.0)];
        c.fill_polygon(&[outer, hole], [255, 255, 255], 1.0);
        assert_eq!(c.get(3, 3), [255; 3]);
        assert_eq!(c.get(10, 10), [0; 3]);
        assert_eq!(c.get(1, 10), [0; 3]);
        assert_eq!(c.get(17, 17), [255; 3]);
        assert_eq!(c.get(18, 18), [0; 3]);
    }

    #[test]
    fn text_draws_glyph_pixels() {
        let mut c = Canvas::new(40, 10, [0, 0, 0]);
        let w = c.text(1, 1, "Hi", 1, [255, 0, 0]);
        assert_eq!(w, 12);
        // 'H' has both columns set on every row and the bar on row 3; 'I' its top bar.
        for row in 0..7 {
            assert_eq!(c.get(1, 1 + row), [255, 0, 0]);
            assert_eq!(c.get(5, 1 + row), [255, 0, 0]);
        }
        assert_eq!(c.get(3, 4), [255, 0, 0]);
        assert_eq!(c.get(3, 3), [0, 0, 0]);
        assert_eq!(c.get(8, 1), [255, 0, 0]);
        assert_eq!(c.get(20, 5), [0, 0, 0]);
    }
}
