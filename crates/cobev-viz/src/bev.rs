//! Bird's-eye-view plots of ego-frame boxes: ego x (forward) points up, ego y (left) points left,
//! one metric grid, optional range rings and camera field-of-view wedge. Ground truth is drawn
//! filled with a solid outline, predictions as a dashed outline, both with a heading tick from the
//! box centre to the middle of its front edge.

use std::path::Path;

use cobev_data::frames::EgoBox;
use image::{Rgb, RgbImage};

use crate::color;
use crate::draw::{dashed_line, fill_disc, fill_polygon, line, polygon_outline, polyline, Stroke};
use crate::text::{draw_text, Anchor};

/// Ground truth or prediction: decides the drawing style.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoxKind {
    GroundTruth,
    Prediction,
    /// Ground truth the detector cannot see: outside its BEV grid (drawn dashed grey, so that a
    /// missing detection there is not read as a miss).
    OutOfRange,
}

#[derive(Debug, Clone, PartialEq)]
pub struct BevBox {
    pub ebox: EgoBox,
    pub color: Rgb<u8>,
    pub kind: BoxKind,
    /// Short text drawn next to the box (class, score), if any.
    pub label: Option<String>,
}

/// A camera seen from above: position (ego x, y), yaw of its optical axis about +z from +x, and
/// horizontal field of view, all drawn as a wedge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevCamera {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub hfov_deg: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct BevPlot {
    pub title: String,
    /// Ego x range (forward), drawn bottom to top.
    pub x_range: (f64, f64),
    /// Ego y range (left), drawn right to left.
    pub y_range: (f64, f64),
    pub px_per_m: f64,
    /// Grid spacing in metres (lines and axis labels).
    pub grid_step: f64,
    /// Radii (metres, around the ego origin) of labelled range rings.
    pub range_rings: Vec<f64>,
    pub camera: Option<BevCamera>,
    pub boxes: Vec<BevBox>,
    /// Extra points (e.g. LiDAR returns) drawn as single pixels under the boxes.
    pub points: Vec<(f64, f64, Rgb<u8>)>,
}

const BG: Rgb<u8> = Rgb([22, 24, 28]);
const GRID: Rgb<u8> = Rgb([52, 56, 62]);
const AXIS_TEXT: Rgb<u8> = Rgb([170, 175, 180]);
const RING: Rgb<u8> = Rgb([90, 100, 120]);
const MARGIN_L: f64 = 40.0;
const MARGIN_T: f64 = 34.0;
const MARGIN_B: f64 = 22.0;
const MARGIN_R: f64 = 10.0;

impl BevPlot {
    /// An empty plot over the given ego ranges with 4 px per metre, a 10 m grid, no rings.
    pub fn new(x_range: (f64, f64), y_range: (f64, f64)) -> Self {
        BevPlot {
            title: String::new(),
            x_range,
            y_range,
            px_per_m: 4.0,
            grid_step: 10.0,
            range_rings: Vec::new(),
            camera: None,
            boxes: Vec::new(),
            points: Vec::new(),
        }
    }

    pub fn add_box(&mut self, ebox: EgoBox, color: Rgb<u8>, kind: BoxKind, label: Option<String>) {
        self.boxes.push(BevBox {
            ebox,
            color,
            kind,
            label,
        });
    }

    fn scale(&self) -> f64 {
        if self.px_per_m.is_finite() && self.px_per_m > 0.0 {
            self.px_per_m
        } else {
            4.0
        }
    }

    fn ranges(&self) -> ((f64, f64), (f64, f64)) {
        let fix = |r: (f64, f64), d: (f64, f64)| {
            if r.0.is_finite() && r.1.is_finite() && r.1 > r.0 {
                r
            } else {
                d
            }
        };
        (
            fix(self.x_range, (0.0, 100.0)),
            fix(self.y_range, (-50.0, 50.0)),
        )
    }

    /// Pixels above and below the plotted area (title, legend, axis labels).
    pub const VERTICAL_MARGIN: f64 = MARGIN_T + MARGIN_B;

    /// Image size the plot renders at.
    pub fn size(&self) -> (u32, u32) {
        let ((x0, x1), (y0, y1)) = self.ranges();
        let s = self.scale();
        let w = ((y1 - y0) * s + MARGIN_L + MARGIN_R).ceil().min(8192.0);
        let h = ((x1 - x0) * s + MARGIN_T + MARGIN_B).ceil().min(8192.0);
        (w as u32, h as u32)
    }

    /// Pixel position of ego point (x, y).
    pub fn to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        let ((_, x1), (_, y1)) = self.ranges();
        let s = self.scale();
        (MARGIN_L + (y1 - y) * s, MARGIN_T + (x1 - x) * s)
    }

    pub fn render(&self) -> RgbImage {
        let (w, h) = self.size();
        let mut img = RgbImage::from_pixel(w, h, BG);
        let ((x0, x1), (y0, y1)) = self.ranges();
        let grid = Stroke::new(GRID, 1.0).aliased();
        let step = if self.grid_step.is_finite() && self.grid_step > 0.0 {
            self.grid_step
        } else {
            10.0
        };
        // Grid lines at multiples of the step, labelled on the left (x) and bottom (y) axes.
        let mut gx = (x0 / step).ceil() * step;
        while gx <= x1 + 1e-9 {
            let (a, b) = (self.to_pixel(gx, y1), self.to_pixel(gx, y0));
            line(&mut img, a, b, grid);
            let t = format!("{gx:.0}");
            draw_text(
                &mut img,
                a.0 - 3.0,
                a.1,
                &t,
                AXIS_TEXT,
                1,
                Anchor::CenterRight,
            );
            gx += step;
        }
        let mut gy = (y0 / step).ceil() * step;
        while gy <= y1 + 1e-9 {
            let (a, b) = (self.to_pixel(x1, gy), self.to_pixel(x0, gy));
            line(&mut img, a, b, grid);
            let t = format!("{gy:.0}");
            draw_text(
                &mut img,
                b.0,
                b.1 + 3.0,
                &t,
                AXIS_TEXT,
                1,
                Anchor::TopCenter,
            );
            gy += step;
        }
        let title = if self.title.is_empty() {
            "BEV (x fwd, y left, m)"
        } else {
            &self.title
        };
        draw_text(
            &mut img,
            MARGIN_L,
            6.0,
            title,
            AXIS_TEXT,
            1,
            Anchor::TopLeft,
        );
        for &r in &self.range_rings {
            if !(r.is_finite() && r > 0.0) {
                continue;
            }
            let pts: Vec<(f64, f64)> = (0..=180)
                .map(|i| {
                    let a = i as f64 / 180.0 * std::f64::consts::TAU;
                    self.to_pixel(r * a.cos(), r * a.sin())
                })
                .collect();
            polyline(&mut img, &pts, Stroke::new(RING, 1.0));
            let (lx, ly) = self.to_pixel(
                r * std::f64::consts::FRAC_1_SQRT_2,
                r * std::f64::consts::FRAC_1_SQRT_2,
            );
            draw_text(
                &mut img,
                lx + 2.0,
                ly,
                &format!("{r:.0}m"),
                RING,
                1,
                Anchor::BottomLeft,
            );
        }
        if let Some(c) = self.camera {
            let o = self.to_pixel(c.x, c.y);
            let reach = (x1 - x0).max(y1 - y0) * 2.0;
            for s in [-1.0, 1.0] {
                let a = c.yaw + s * c.hfov_deg.to_radians() / 2.0;
                let e = self.to_pixel(c.x + reach * a.cos(), c.y + reach * a.sin());
                dashed_line(&mut img, o, e, Stroke::new(RING, 1.0), 6.0, 4.0);
            }
            fill_disc(&mut img, o, 3.5, Rgb([255, 255, 255]));
        }
        for &(x, y, c) in &self.points {
            let (u, v) = self.to_pixel(x, y);
            crate::draw::blend_pixel(&mut img, u.floor() as i64, v.floor() as i64, c, 0.8);
        }
        // Ground truth first so that predictions stay visible on top of it.
        let mut order: Vec<&BevBox> = self.boxes.iter().collect();
        order.sort_by_key(|b| match b.kind {
            BoxKind::OutOfRange => 0,
            BoxKind::GroundTruth => 1,
            BoxKind::Prediction => 2,
        });
        for b in order {
            self.draw_box(&mut img, b);
        }
        self.draw_legend(&mut img);
        img
    }

    fn draw_box(&self, img: &mut RgbImage, b: &BevBox) {
        let e = &b.ebox;
        if ![e.center.x, e.center.y, e.l, e.w, e.yaw]
            .iter()
            .all(|v| v.is_finite())
        {
            return;
        }
        let c = e.corners();
        let pts: Vec<(f64, f64)> = c[..4].iter().map(|p| self.to_pixel(p.x, p.y)).collect();
        let centre = self.to_pixel(e.center.x, e.center.y);
        let front = {
            let m = (c[0] + c[1]) / 2.0;
            self.to_pixel(m.x, m.y)
        };
        match b.kind {
            BoxKind::GroundTruth => {
                fill_polygon(img, &pts, b.color, 0.35);
                polygon_outline(img, &pts, Stroke::new(b.color, 1.5));
                line(img, centre, front, Stroke::new(b.color, 1.5));
            }
            BoxKind::Prediction => {
                for i in 0..4 {
                    dashed_line(
                        img,
                        pts[i],
                        pts[(i + 1) % 4],
                        Stroke::new(b.color, 1.5),
                        3.0,
                        2.0,
                    );
                }
                line(img, centre, front, Stroke::new(b.color, 1.0));
            }
            BoxKind::OutOfRange => {
                for i in 0..4 {
                    dashed_line(
                        img,
                        pts[i],
                        pts[(i + 1) % 4],
                        Stroke::new(color::OUT_OF_RANGE, 1.0),
                        2.0,
                        3.0,
                    );
                }
            }
        }
        if let Some(t) = &b.label {
            let right = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
            draw_text(
                img,
                right + 2.0,
                centre.1,
                t,
                b.color,
                1,
                Anchor::CenterLeft,
            );
        }
    }

    fn draw_legend(&self, img: &mut RgbImage) {
        let has = |k| self.boxes.iter().any(|b| b.kind == k);
        let mut x = img.width() as f64 - MARGIN_R - 4.0;
        let y = 24.0;
        for (kind, name) in [
            (BoxKind::OutOfRange, "GT out of range"),
            (BoxKind::Prediction, "prediction"),
            (BoxKind::GroundTruth, "ground truth"),
        ] {
            if !has(kind) {
                continue;
            }
            let col = self
                .boxes
                .iter()
                .find(|b| b.kind == kind)
                .map(|b| b.color)
                .unwrap_or(AXIS_TEXT);
            draw_text(img, x, y, name, AXIS_TEXT, 1, Anchor::CenterRight);
            x -= name.len() as f64 * 8.0 + 14.0;
            let sq = [
                (x, y - 4.0),
                (x + 8.0, y - 4.0),
                (x + 8.0, y + 4.0),
                (x, y + 4.0),
            ];
            if kind == BoxKind::GroundTruth {
                fill_polygon(img, &sq, col, 0.5);
            }
            polygon_outline(img, &sq, Stroke::new(col, 1.0));
            x -= 12.0;
        }
    }

    /// Renders and writes the plot as a PNG (atomically).
    pub fn save_png(&self, path: impl AsRef<Path>) -> cobev_data::Result<()> {
        crate::save_png(&self.render(), path)
    }
}

/// The default colour of a box kind when a plot is not coloured by class.
pub fn kind_color(kind: BoxKind) -> Rgb<u8> {
    match kind {
        BoxKind::GroundTruth => color::GT,
        BoxKind::Prediction => color::PRED,
        BoxKind::OutOfRange => color::OUT_OF_RANGE,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cobev_data::frames::Vec3;

    #[test]
    fn boxes_land_where_the_axes_say() {
        let mut p = BevPlot::new((0.0, 60.0), (-20.0, 20.0));
        p.range_rings = vec![20.0, 40.0];
        p.camera = Some(BevCamera {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            hfov_deg: 50.0,
        });
        let gt = EgoBox {
            center: Vec3::new(30.0, 10.0, 0.8),
            l: 4.5,
            w: 2.0,
            h: 1.6,
            yaw: 0.3,
        };
        p.add_box(gt, color::GT, BoxKind::GroundTruth, Some("car".into()));
        let pred = EgoBox {
            center: Vec3::new(45.0, -8.0, 0.8),
            ..gt
        };
        p.add_box(pred, color::PRED, BoxKind::Prediction, None);
        let img = p.render();
        assert_eq!(img.dimensions(), p.size());
        // x forward is up and y left is left: the GT box (x 30, y +10) is left of centre.
        let (u, v) = p.to_pixel(30.0, 10.0);
        assert!(u < img.width() as f64 / 2.0);
        let px = img.get_pixel(u as u32, v as u32);
        assert!(px.0[1] > BG.0[1] + 30, "GT centre not filled: {px:?}");
        // The prediction's outline passes through its front edge midpoint.
        let c = pred.corners();
        let m = (c[0] + c[1]) / 2.0;
        let (u, v) = p.to_pixel(m.x, m.y);
        let near: u32 = (-1i64..=1)
            .flat_map(|dx| (-1i64..=1).map(move |dy| (dx, dy)))
            .map(|(dx, dy)| {
                img.get_pixel((u as i64 + dx) as u32, (v as i64 + dy) as u32)
                    .0[0] as u32
            })
            .max()
            .unwrap();
        assert!(near > 150, "prediction heading not drawn: {near}");
    }

    #[test]
    fn degenerate_input_does_not_panic() {
        let mut p = BevPlot::new((f64::NAN, 1.0), (5.0, -5.0));
        p.px_per_m = 0.0;
        p.grid_step = -1.0;
        p.range_rings = vec![f64::NAN, -3.0];
        let b = EgoBox {
            center: Vec3::new(f64::NAN, 0.0, 0.0),
            l: 1.0,
            w: 1.0,
            h: 1.0,
            yaw: 0.0,
        };
        p.add_box(b, color::GT, BoxKind::GroundTruth, None);
        let img = p.render();
        assert!(img.width() > 0 && img.height() > 0);
    }
}
