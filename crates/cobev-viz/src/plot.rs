//! Line plots with numeric axes, a legend, and optional bars on a secondary (right) axis, e.g.
//! AP against range with the number of ground-truth boxes per range bin, or loss curves.
//!
//! Non-finite points are skipped and break a line; empty plots render axes only. Ranges are taken
//! from the data unless fixed with `x_range` / `y_range` / `bar_range`.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::color::series_color;
use crate::draw::{fill_disc, fill_rect, line, polyline, rect_outline, Stroke};
use crate::text::{draw_text, draw_text_vertical, text_size, Anchor};

/// One named curve (or the bar values when used as [`LinePlot::bars`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Bars on the secondary axis (right), drawn behind the curves; `bars.label` names that axis.
    pub bars: Option<Series>,
    /// Fixed x range; `None` = from the data.
    pub x_range: Option<(f64, f64)>,
    /// Fixed y range of the curves; `None` = from the data.
    pub y_range: Option<(f64, f64)>,
    /// Fixed range of the bar axis; `None` = 0 to 110 % of the largest bar.
    pub bar_range: Option<(f64, f64)>,
    /// Mark every data point with a dot.
    pub markers: bool,
}

const BG: Rgb<u8> = Rgb([255, 255, 255]);
const FG: Rgb<u8> = Rgb([30, 30, 30]);
const GRID: Rgb<u8> = Rgb([228, 228, 228]);
const BAR: Rgb<u8> = Rgb([200, 208, 222]);
const BAR_TEXT: Rgb<u8> = Rgb([110, 125, 150]);

/// "Nice" tick positions (multiples of 1, 2 or 5 × 10^k) covering `[lo, hi]`, about `n` of them.
pub fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return Vec::new();
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    // The multiple nearest to the raw step (in log terms), so that about `n` ticks result.
    let f = raw / mag;
    let step = mag
        * if f < 1.5 {
            1.0
        } else if f < 3.0 {
            2.0
        } else if f < 7.0 {
            5.0
        } else {
            10.0
        };
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// Tick label with just enough decimals for the tick spacing.
fn tick_label(v: f64, step: f64) -> String {
    let dec = if step > 0.0 && step.is_finite() {
        (-step.log10().floor()).clamp(0.0, 6.0) as usize
    } else {
        2
    };
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    if v.abs() >= 1e5 {
        format!("{v:.1e}")
    } else {
        format!("{v:.dec$}")
    }
}

fn finite_range(vals: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let mut r: Option<(f64, f64)> = None;
    for v in vals.filter(|v| v.is_finite()) {
        r = Some(match r {
            None => (v, v),
            Some((a, b)) => (a.min(v), b.max(v)),
        });
    }
    r
}

/// Widens a degenerate or invalid range so that it can be drawn.
fn usable(r: Option<(f64, f64)>, pad: f64) -> (f64, f64) {
    match r {
        Some((a, b)) if a.is_finite() && b.is_finite() && b > a => {
            let p = (b - a) * pad;
            (a - p, b + p)
        }
        Some((a, _)) if a.is_finite() => {
            let d = if a == 0.0 { 1.0 } else { a.abs() * 0.1 };
            (a - d, a + d)
        }
        _ => (0.0, 1.0),
    }
}

impl LinePlot {
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        LinePlot {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            markers: true,
            ..Default::default()
        }
    }

    pub fn with_series(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }

    pub fn with_bars(mut self, s: Series) -> Self {
        self.bars = Some(s);
        self
    }

    fn ranges(&self) -> ((f64, f64), (f64, f64), (f64, f64)) {
        let xs = self
            .series
            .iter()
            .chain(self.bars.iter())
            .flat_map(|s| s.points.iter().filter(|p| p.1.is_finite()).map(|p| p.0));
        let x = match self.x_range {
            Some(r) => usable(Some(r), 0.0),
            None => usable(finite_range(xs), 0.03),
        };
        let ys = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().filter(|p| p.0.is_finite()).map(|p| p.1));
        let y = match self.y_range {
            Some(r) => usable(Some(r), 0.0),
            None => usable(finite_range(ys), 0.05),
        };
        let bmax = self
            .bars
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        let b = match self.bar_range {
            Some(r) => usable(Some(r), 0.0),
            None => usable(Some((0.0, if bmax > 0.0 { bmax * 1.1 } else { 1.0 })), 0.0),
        };
        (x, y, b)
    }

    /// Renders the plot into a `width × height` image (at least 120 × 90).
    pub fn render(&self, width: u32, height: u32) -> RgbImage {
        let (w, h) = (width.max(120), height.max(90));
        let ts = if w >= 1200 { 2 } else { 1 };
        let ch = 8.0 * ts as f64;
        let mut img = RgbImage::from_pixel(w, h, BG);
        let ((x0, x1), (y0, y1), (b0, b1)) = self.ranges();
        let xt = nice_ticks(x0, x1, (w / 110).max(2) as usize);
        let yt = nice_ticks(y0, y1, (h / 70).max(2) as usize);
        let bt = if self.bars.is_some() {
            nice_ticks(b0, b1, (h / 70).max(2) as usize)
        } else {
            Vec::new()
        };
        let step = |t: &[f64]| if t.len() > 1 { t[1] - t[0] } else { 1.0 };
        let ylabels: Vec<String> = yt.iter().map(|v| tick_label(*v, step(&yt))).collect();
        let blabels: Vec<String> = bt.iter().map(|v| tick_label(*v, step(&bt))).collect();
        let widest =
            |ls: &[String]| ls.iter().map(|l| text_size(l, ts).0).max().unwrap_or(0) as f64;
        let ml = 10.0 + ch + 6.0 + widest(&ylabels) + 6.0;
        let mr = if self.bars.is_some() {
            10.0 + ch + 6.0 + widest(&blabels) + 6.0
        } else {
            16.0
        };
        let mt = if self.title.is_empty() {
            12.0
        } else {
            12.0 + ch + 8.0
        };
        let mb = 8.0 + ch + 8.0 + ch + 10.0;
        let (pl, pr, pt, pb) = (ml, w as f64 - mr, mt, h as f64 - mb);
        if pr - pl < 10.0 || pb - pt < 10.0 {
            return img;
        }
        let px = |x: f64| pl + (x - x0) / (x1 - x0) * (pr - pl);
        let py = |y: f64| pb - (y - y0) / (y1 - y0) * (pb - pt);
        let pyb = |y: f64| pb - (y - b0) / (b1 - b0) * (pb - pt);

        // Plot area drawn on its own canvas, so that curves leaving the range are clipped to it.
        let (aw, ah) = ((pr - pl).ceil() as u32, (pb - pt).ceil() as u32);
        let mut area = RgbImage::from_pixel(aw, ah, BG);
        let local = |p: (f64, f64)| (p.0 - pl, p.1 - pt);
        for &t in &xt {
            line(
                &mut area,
                local((px(t), pt)),
                local((px(t), pb)),
                Stroke::new(GRID, 1.0).aliased(),
            );
        }
        for &t in &yt {
            line(
                &mut area,
                local((pl, py(t))),
                local((pr, py(t))),
                Stroke::new(GRID, 1.0).aliased(),
            );
        }
        if let Some(bars) = &self.bars {
            let mut bx: Vec<f64> = bars
                .points
                .iter()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .map(|p| px(p.0))
                .collect();
            bx.sort_by(|a, b| a.total_cmp(b));
            let gap = bx
                .windows(2)
                .map(|w| w[1] - w[0])
                .filter(|d| *d > 0.5)
                .fold(f64::INFINITY, f64::min);
            let bw = if gap.is_finite() { gap * 0.7 } else { 20.0 }.clamp(2.0, 80.0);
            for &(x, v) in &bars.points {
                if x.is_finite() && v.is_finite() {
                    let (u, top) = (px(x), pyb(v).max(pt));
                    fill_rect(
                        &mut area,
                        [u - bw / 2.0 - pl, top - pt, u + bw / 2.0 - pl, pb - pt],
                        BAR,
                        1.0,
                    );
                }
            }
        }
        for (i, s) in self.series.iter().enumerate() {
            let c = series_color(i);
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .map(|&(x, y)| {
                    if x.is_finite() && y.is_finite() {
                        local((px(x), py(y)))
                    } else {
                        (f64::NAN, f64::NAN)
                    }
                })
                .collect();
            polyline(&mut area, &pts, Stroke::new(c, 2.0));
            if self.markers {
                for p in pts.iter().filter(|p| p.0.is_finite()) {
                    fill_disc(&mut area, *p, 3.0, c);
                }
            }
        }
        image::imageops::replace(&mut img, &area, pl as i64, pt as i64);
        rect_outline(&mut img, [pl, pt, pr, pb], Stroke::new(FG, 1.0).aliased());

        // Axes: ticks and labels.
        for &t in &xt {
            let u = px(t);
            line(
                &mut img,
                (u, pb),
                (u, pb + 4.0),
                Stroke::new(FG, 1.0).aliased(),
            );
            draw_text(
                &mut img,
                u,
                pb + 7.0,
                &tick_label(t, step(&xt)),
                FG,
                ts,
                Anchor::TopCenter,
            );
        }
        for (t, l) in yt.iter().zip(&ylabels) {
            let v = py(*t);
            line(
                &mut img,
                (pl - 4.0, v),
                (pl, v),
                Stroke::new(FG, 1.0).aliased(),
            );
            draw_text(&mut img, pl - 7.0, v, l, FG, ts, Anchor::CenterRight);
        }
        for (t, l) in bt.iter().zip(&blabels) {
            let v = pyb(*t);
            line(
                &mut img,
                (pr, v),
                (pr + 4.0, v),
                Stroke::new(BAR_TEXT, 1.0).aliased(),
            );
            draw_text(&mut img, pr + 7.0, v, l, BAR_TEXT, ts, Anchor::CenterLeft);
        }
        if !self.title.is_empty() {
            draw_text(
                &mut img,
                (pl + pr) / 2.0,
                10.0,
                &self.title,
                FG,
                ts,
                Anchor::TopCenter,
            );
        }
        draw_text(
            &mut img,
            (pl + pr) / 2.0,
            h as f64 - 8.0 - ch,
            &self.x_label,
            FG,
            ts,
            Anchor::TopCenter,
        );
        draw_text_vertical(
            &mut img,
            10.0 + ch / 2.0,
            (pt + pb) / 2.0,
            &self.y_label,
            FG,
            ts,
        );
        if let Some(b) = &self.bars {
            draw_text_vertical(
                &mut img,
                w as f64 - 10.0 - ch / 2.0,
                (pt + pb) / 2.0,
                &b.label,
                BAR_TEXT,
                ts,
            );
        }
        self.draw_legend(&mut img, (pl, pt, pr, pb), ts);
        img
    }

    fn draw_legend(&self, img: &mut RgbImage, (_pl, pt, pr, _pb): (f64, f64, f64, f64), ts: u32) {
        let mut entries: Vec<(&str, Rgb<u8>, bool)> = self
            .series
            .iter()
            .enumerate()
            .filter(|(_, s)| !s.label.is_empty())
            .map(|(i, s)| (s.label.as_str(), series_color(i), false))
            .collect();
        if let Some(b) = self.bars.as_ref().filter(|b| !b.label.is_empty()) {
            entries.push((b.label.as_str(), BAR, true));
        }
        if entries.is_empty() {
            return;
        }
        let ch = 8.0 * ts as f64;
        let row = ch + 6.0;
        let tw = entries
            .iter()
            .map(|e| text_size(e.0, ts).0)
            .max()
            .unwrap_or(0) as f64;
        let (bw, bh) = (tw + 34.0, row * entries.len() as f64 + 6.0);
        let (x0, y0) = (pr - bw - 6.0, pt + 6.0);
        fill_rect(img, [x0, y0, x0 + bw, y0 + bh], BG, 0.85);
        rect_outline(
            img,
            [x0, y0, x0 + bw, y0 + bh],
            Stroke::new(GRID, 1.0).aliased(),
        );
        for (i, (label, c, is_bar)) in entries.iter().enumerate() {
            let yc = y0 + 3.0 + row * (i as f64 + 0.5);
            if *is_bar {
                fill_rect(img, [x0 + 6.0, yc - 4.0, x0 + 24.0, yc + 4.0], *c, 1.0);
            } else {
                line(img, (x0 + 6.0, yc), (x0 + 24.0, yc), Stroke::new(*c, 2.0));
            }
            draw_text(img, x0 + 28.0, yc, label, FG, ts, Anchor::CenterLeft);
        }
    }

    /// Renders and writes the plot as a PNG (atomically).
    pub fn save_png(
        &self,
        path: impl AsRef<Path>,
        width: u32,
        height: u32,
    ) -> cobev_data::Result<()> {
        crate::save_png(&self.render(width, height), path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_cover_the_range() {
        assert_eq!(
            nice_ticks(0.0, 1.0, 5),
            vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
        );
        let t = nice_ticks(3.0, 147.0, 6);
        assert_eq!(t.first(), Some(&20.0));
        assert_eq!(t.last(), Some(&140.0));
        assert!(nice_ticks(1.0, 1.0, 5).is_empty());
        assert!(nice_ticks(f64::NAN, 1.0, 5).is_empty());
        assert_eq!(tick_label(0.2, 0.2), "0.2");
        assert_eq!(tick_label(40.0, 20.0), "40");
    }

    fn count_color(img: &RgbImage, c: Rgb<u8>) -> usize {
        img.pixels().filter(|p| **p == c).count()
    }

    #[test]
    fn curve_and_bars_are_drawn() {
        let p = LinePlot::new("AP vs range", "range (m)", "AP")
            .with_series(Series::new(
                "Car",
                vec![(10.0, 0.9), (30.0, 0.7), (50.0, 0.5)],
            ))
            .with_series(Series::new(
                "Ped",
                vec![(10.0, 0.4), (30.0, f64::NAN), (50.0, 0.1)],
            ))
            .with_bars(Series::new(
                "GT boxes",
                vec![(10.0, 120.0), (30.0, 80.0), (50.0, 40.0)],
            ));
        let img = p.render(640, 400);
        assert_eq!(img.dimensions(), (640, 400));
        assert!(count_color(&img, series_color(0)) > 100);
        assert!(count_color(&img, series_color(1)) > 20);
        assert!(count_color(&img, BAR) > 1000);
        assert!(count_color(&img, FG) > 500, "axes and labels");
    }

    #[test]
    fn empty_nan_and_constant_plots_do_not_panic() {
        LinePlot::default().render(10, 10);
        LinePlot::new("t", "x", "y")
            .with_series(Series::new("nan", vec![(f64::NAN, f64::NAN)]))
            .with_series(Series::new("empty", vec![]))
            .render(300, 200);
        let mut p = LinePlot::new("t", "x", "y")
            .with_series(Series::new("const", vec![(1.0, 5.0), (1.0, 5.0)]))
            .with_bars(Series::new("n", vec![(1.0, f64::INFINITY)]));
        p.y_range = Some((3.0, 3.0));
        p.render(300, 200);
        p.x_range = Some((f64::NAN, 2.0));
        p.render(2000, 1200);
    }

    #[test]
    fn save_png_writes_a_decodable_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/loss.png");
        LinePlot::new("loss", "step", "loss")
            .with_series(Series::new(
                "train",
                (0..50)
                    .map(|i| (i as f64, 1.0 / (1.0 + i as f64)))
                    .collect(),
            ))
            .save_png(&path, 400, 300)
            .unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (400, 300));
    }
}
