//! Raster primitives on [`RgbImage`]: blended pixels, thick (optionally anti-aliased) line
//! segments, dashed lines, rectangles, filled polygons and discs.
//!
//! Coordinates are continuous pixel coordinates: pixel `(i, j)` covers `[i, i+1) × [j, j+1)` and
//! its centre is `(i + 0.5, j + 0.5)`. Everything is clipped to the image, so callers may pass
//! points far outside it (or non-finite ones, which are ignored).

use image::{Rgb, RgbImage};

/// How a line is stroked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stroke {
    pub color: Rgb<u8>,
    /// Line width in pixels (> 0).
    pub width: f64,
    /// Anti-aliasing: edge pixels are blended by their coverage.
    pub antialias: bool,
}

impl Stroke {
    pub fn new(color: Rgb<u8>, width: f64) -> Self {
        Stroke {
            color,
            width,
            antialias: true,
        }
    }

    pub fn aliased(mut self) -> Self {
        self.antialias = false;
        self
    }
}

/// Blends `color` over pixel `(x, y)` with opacity `alpha` ∈ [0, 1]; out-of-image is a no-op.
pub fn blend_pixel(img: &mut RgbImage, x: i64, y: i64, color: Rgb<u8>, alpha: f64) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 || alpha <= 0.0 {
        return;
    }
    let a = alpha.min(1.0);
    let p = img.get_pixel_mut(x as u32, y as u32);
    for c in 0..3 {
        let v = p.0[c] as f64 * (1.0 - a) + color.0[c] as f64 * a;
        p.0[c] = v.round().clamp(0.0, 255.0) as u8;
    }
}

/// Distance from `p` to the segment `a`–`b`.
fn dist_to_segment(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (qx, qy) = (a.0 + t * dx - p.0, a.1 + t * dy - p.1);
    (qx * qx + qy * qy).sqrt()
}

/// Liang–Barsky clip of a segment to the rectangle `[x0, x1] × [y0, y1]`.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (x0, y0, x1, y1): (f64, f64, f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - x0),
        (dx, x1 - a.0),
        (-dy, a.1 - y0),
        (dy, y1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return None;
            }
        }
    }
    Some((
        (a.0 + t0 * dx, a.1 + t0 * dy),
        (a.0 + t1 * dx, a.1 + t1 * dy),
    ))
}

/// Strokes the segment `a`–`b` with round caps. Pixels whose centre lies within `width / 2` of
/// the segment are painted; with anti-aliasing the boundary is blended over one pixel.
pub fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), s: Stroke) {
    if ![a.0, a.1, b.0, b.1, s.width].iter().all(|v| v.is_finite()) || s.width <= 0.0 {
        return;
    }
    let half = s.width / 2.0;
    // Pixels up to `reach` from the segment can receive paint.
    let reach = if s.antialias {
        half + 0.5
    } else {
        half.max(0.5)
    };
    let (w, h) = (img.width() as f64, img.height() as f64);
    let Some((a, b)) = clip_segment(a, b, (-reach, -reach, w + reach, h + reach)) else {
        return;
    };
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let coverage = |d: f64| -> f64 {
        if s.antialias {
            (half + 0.5 - d).clamp(0.0, 1.0)
        } else if d <= reach {
            1.0
        } else {
            0.0
        }
    };
    // Walk the major axis; for each column (row) visit the band of rows (columns) that the
    // stroke can reach, so a long line costs O(length × width), not its bounding box.
    let steep = dy.abs() > dx.abs();
    let (ma0, ma1, len) = if steep {
        (a.1.min(b.1), a.1.max(b.1), dy)
    } else {
        (a.0.min(b.0), a.0.max(b.0), dx)
    };
    let slope = if len != 0.0 {
        if steep {
            dx / dy
        } else {
            dy / dx
        }
    } else {
        0.0
    };
    let band = reach * (1.0 + slope * slope).sqrt() + 1.0;
    let lo = (ma0 - reach).floor() as i64;
    let hi = (ma1 + reach).ceil() as i64;
    for m in lo..=hi {
        let mc = m as f64 + 0.5;
        // Minor coordinate of the centre line at this major coordinate (clamped to the ends).
        let t = if len != 0.0 {
            ((mc - if steep { a.1 } else { a.0 }) / len).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let minor = if steep { a.0 + t * dx } else { a.1 + t * dy };
        for n in (minor - band).floor() as i64..=(minor + band).ceil() as i64 {
            let (px, py) = if steep { (n, m) } else { (m, n) };
            let d = dist_to_segment((px as f64 + 0.5, py as f64 + 0.5), a, b);
            let c = coverage(d);
            if c > 0.0 {
                blend_pixel(img, px, py, s.color, c);
            }
        }
    }
}

/// A polyline through `pts`; non-finite points break it into separate pieces.
pub fn polyline(img: &mut RgbImage, pts: &[(f64, f64)], s: Stroke) {
    for w in pts.windows(2) {
        let ok = |p: (f64, f64)| p.0.is_finite() && p.1.is_finite();
        if ok(w[0]) && ok(w[1]) {
            line(img, w[0], w[1], s);
        }
    }
}

/// A dashed segment: `dash` pixels drawn, `gap` pixels skipped, starting at `a`.
pub fn dashed_line(
    img: &mut RgbImage,
    a: (f64, f64),
    b: (f64, f64),
    s: Stroke,
    dash: f64,
    gap: f64,
) {
    let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
    if !len.is_finite() || len == 0.0 || dash <= 0.0 || gap < 0.0 {
        line(img, a, b, s);
        return;
    }
    // Clip first so that a segment reaching far outside the image does not loop for ever.
    let (w, h) = (img.width() as f64, img.height() as f64);
    let r = s.width + 1.0;
    if clip_segment(a, b, (-r, -r, w + r, h + r)).is_none() {
        return;
    }
    let (ux, uy) = ((b.0 - a.0) / len, (b.1 - a.1) / len);
    let mut t = 0.0;
    let max_dashes = 100_000;
    for _ in 0..max_dashes {
        if t >= len {
            break;
        }
        let e = (t + dash).min(len);
        line(
            img,
            (a.0 + ux * t, a.1 + uy * t),
            (a.0 + ux * e, a.1 + uy * e),
            s,
        );
        t = e + gap;
    }
}

/// Closed outline through `pts`.
pub fn polygon_outline(img: &mut RgbImage, pts: &[(f64, f64)], s: Stroke) {
    if pts.len() < 2 {
        return;
    }
    for i in 0..pts.len() {
        line(img, pts[i], pts[(i + 1) % pts.len()], s);
    }
}

/// Fills a polygon (even-odd rule, sampled at pixel centres) blending `color` with `alpha`.
pub fn fill_polygon(img: &mut RgbImage, pts: &[(f64, f64)], color: Rgb<u8>, alpha: f64) {
    if pts.len() < 3 || pts.iter().any(|p| !p.0.is_finite() || !p.1.is_finite()) {
        return;
    }
    let (w, h) = (img.width() as i64, img.height() as i64);
    let ymin = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let ymax = pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let y0 = (ymin - 0.5).ceil().max(0.0) as i64;
    let y1 = ((ymax - 0.5).floor() as i64).min(h - 1);
    let mut xs = Vec::new();
    for y in y0..=y1 {
        let yc = y as f64 + 0.5;
        xs.clear();
        for i in 0..pts.len() {
            let (p, q) = (pts[i], pts[(i + 1) % pts.len()]);
            if (p.1 <= yc) != (q.1 <= yc) {
                xs.push(p.0 + (yc - p.1) / (q.1 - p.1) * (q.0 - p.0));
            }
        }
        xs.sort_by(|a, b| a.total_cmp(b));
        for pair in xs.chunks_exact(2) {
            let xa = (pair[0] - 0.5).ceil().max(0.0) as i64;
            let xb = ((pair[1] - 0.5).floor() as i64).min(w - 1);
            for x in xa..=xb {
                blend_pixel(img, x, y, color, alpha);
            }
        }
    }
}

/// Axis-aligned rectangle outline with corners `(x1, y1)`–`(x2, y2)`.
pub fn rect_outline(img: &mut RgbImage, b: [f64; 4], s: Stroke) {
    let pts = [(b[0], b[1]), (b[2], b[1]), (b[2], b[3]), (b[0], b[3])];
    polygon_outline(img, &pts, s);
}

/// Filled axis-aligned rectangle.
pub fn fill_rect(img: &mut RgbImage, b: [f64; 4], color: Rgb<u8>, alpha: f64) {
    let pts = [(b[0], b[1]), (b[2], b[1]), (b[2], b[3]), (b[0], b[3])];
    fill_polygon(img, &pts, color, alpha);
}

/// Filled disc (anti-aliased edge).
pub fn fill_disc(img: &mut RgbImage, c: (f64, f64), r: f64, color: Rgb<u8>) {
    if !(c.0.is_finite() && c.1.is_finite() && r.is_finite()) || r <= 0.0 {
        return;
    }
    let (w, h) = (img.width() as f64, img.height() as f64);
    if c.0 + r < 0.0 || c.1 + r < 0.0 || c.0 - r > w || c.1 - r > h {
        return;
    }
    for y in (c.1 - r - 1.0).floor() as i64..=(c.1 + r + 1.0).ceil() as i64 {
        for x in (c.0 - r - 1.0).floor() as i64..=(c.0 + r + 1.0).ceil() as i64 {
            let d = ((x as f64 + 0.5 - c.0).powi(2) + (y as f64 + 0.5 - c.1).powi(2)).sqrt();
            blend_pixel(img, x, y, color, (r + 0.5 - d).clamp(0.0, 1.0));
        }
    }
}

/// Places images side by side (top-aligned) on a background of `bg`.
pub fn hconcat(images: &[&RgbImage], bg: Rgb<u8>) -> RgbImage {
    let w: u32 = images.iter().map(|i| i.width()).sum();
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbImage::from_pixel(w.max(1), h.max(1), bg);
    let mut x0 = 0;
    for im in images {
        image::imageops::replace(&mut out, *im, x0 as i64, 0);
        x0 += im.width();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const BG: Rgb<u8> = Rgb([0, 0, 0]);
    const RED: Rgb<u8> = Rgb([255, 0, 0]);

    #[test]
    fn line_colours_pixels_on_it_and_nothing_far_away() {
        let mut img = RgbImage::from_pixel(100, 100, BG);
        line(
            &mut img,
            (10.0, 10.0),
            (90.0, 60.0),
            Stroke::new(RED, 1.0).aliased(),
        );
        for t in [0.01, 0.25, 0.5, 0.75, 0.99] {
            let x = 10.0 + 80.0 * t;
            let y = 10.0 + 50.0 * t;
            assert_eq!(img.get_pixel(x as u32, y as u32).0[0], 255, "t={t}");
        }
        assert_eq!(*img.get_pixel(80, 10), BG);
        assert_eq!(*img.get_pixel(10, 60), BG);
        // Continuity: every column between the ends has a painted pixel.
        for x in 10..90 {
            assert!((0..100).any(|y| img.get_pixel(x, y).0[0] > 0), "gap at {x}");
        }
    }

    #[test]
    fn antialiased_thick_line_is_full_in_the_middle() {
        let mut img = RgbImage::from_pixel(50, 50, BG);
        line(&mut img, (5.0, 25.0), (45.0, 25.0), Stroke::new(RED, 4.0));
        assert_eq!(img.get_pixel(25, 24).0[0], 255);
        assert_eq!(img.get_pixel(25, 25).0[0], 255);
        assert_eq!(*img.get_pixel(25, 30), BG);
    }

    #[test]
    fn far_and_non_finite_segments_are_clipped_or_ignored() {
        let mut img = RgbImage::from_pixel(20, 20, BG);
        line(
            &mut img,
            (-1e12, 10.0),
            (1e12, 10.0),
            Stroke::new(RED, 1.0).aliased(),
        );
        assert!((0..20).all(|x| img.get_pixel(x, 10).0[0] == 255));
        line(&mut img, (f64::NAN, 0.0), (5.0, 5.0), Stroke::new(RED, 1.0));
        dashed_line(
            &mut img,
            (-1e9, 3.0),
            (1e9, 3.0),
            Stroke::new(RED, 1.0),
            4.0,
            4.0,
        );
        polyline(
            &mut img,
            &[(0.0, 0.0), (f64::NAN, 1.0), (3.0, 3.0)],
            Stroke::new(RED, 1.0),
        );
    }

    #[test]
    fn polygon_fill_covers_inside_only() {
        let mut img = RgbImage::from_pixel(40, 40, BG);
        fill_polygon(
            &mut img,
            &[(10.0, 10.0), (30.0, 10.0), (30.0, 30.0), (10.0, 30.0)],
            RED,
            1.0,
        );
        assert_eq!(img.get_pixel(20, 20).0[0], 255);
        assert_eq!(img.get_pixel(10, 10).0[0], 255);
        assert_eq!(*img.get_pixel(30, 30), BG);
        assert_eq!(*img.get_pixel(5, 20), BG);
        let filled = img.pixels().filter(|p| p.0[0] == 255).count();
        assert_eq!(filled, 400);
    }

    #[test]
    fn hconcat_sizes() {
        let a = RgbImage::new(10, 5);
        let b = RgbImage::new(7, 9);
        let c = hconcat(&[&a, &b], RED);
        assert_eq!(c.dimensions(), (17, 9));
        assert_eq!(*c.get_pixel(2, 8), RED);
    }
}
