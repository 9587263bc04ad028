//! Whole-frame pictures: a camera image with every box projected into it, the matching BEV
//! plot, and both side by side (what `cobev inspect` writes). Boxes are given in the ego frame;
//! for Rope3D/KITTI-style camera boxes convert them with `CamBox::to_ego`, which reads `ry` in
//! the camera's ground-aligned frame, so the drawn corners are those of
//! `CamBox::corners(&calib.ground_tilt())`.

use cobev_data::frames::{CameraCalib, EgoBox};
use cobev_data::sample::Sample;
use image::{Rgb, RgbImage};

use crate::bev::{BevCamera, BevPlot, BoxKind};
use crate::box3d::{draw_ego_box, draw_tag, BoxStyle};
use crate::color::class_color;
use crate::draw::{dashed_line, hconcat, Stroke};

/// One annotation or detection of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameBox {
    /// The 3D box; `None` for 2D-only annotations, which are drawn as dashed 2D boxes.
    pub ebox: Option<EgoBox>,
    /// The 2D box (x1, y1, x2, y2), if any.
    pub bbox: Option<[f64; 4]>,
    pub class: String,
    pub kind: BoxKind,
    pub score: Option<f64>,
}

impl FrameBox {
    fn tag(&self) -> String {
        match self.score {
            Some(s) => format!("{} {s:.2}", self.class),
            None => self.class.clone(),
        }
    }
}

/// The ground-truth boxes of a sample (2D-only rows included).
pub fn sample_boxes(s: &Sample) -> Vec<FrameBox> {
    s.objects
        .iter()
        .map(|o| FrameBox {
            ebox: o.ego_box,
            bbox: Some(o.bbox),
            class: o.class_raw.clone(),
            kind: BoxKind::GroundTruth,
            score: None,
        })
        .collect()
}

/// Line width and text scale that read well at an image's size (1.2 px lines and 8 px text at
/// 640 px wide; 3 px and 16 px text at 1920).
fn scales(width: u32) -> (f64, u32) {
    let f = width as f64 / 640.0;
    ((f).clamp(1.2, 3.0), ((f * 0.67).round() as u32).clamp(1, 3))
}

/// A copy of `image` with every box drawn: 3D wireframes in the class colour, 2D-only boxes
/// dashed. Among detections ground truth is the background: predictions are drawn bold with
/// the front face crossed and a "class score" tag; ground truth thin, paler and untagged (tagged
/// when the frame has no predictions, as `cobev inspect` draws it); out-of-range ground truth
/// thin grey with an "out of range" tag.
pub fn draw_frame_boxes(image: &RgbImage, calib: &CameraCalib, boxes: &[FrameBox]) -> RgbImage {
    let mut img = image.clone();
    let (lw, ts) = scales(img.width());
    let with_predictions = boxes.iter().any(|b| b.kind == BoxKind::Prediction);
    for b in boxes {
        let class = class_color(&b.class);
        let pale = |c: image::Rgb<u8>| image::Rgb(c.0.map(|v| ((v as u16 + 255) / 2) as u8));
        let (color, width, front, tag) = match b.kind {
            BoxKind::Prediction => (class, lw, true, Some(b.tag())),
            BoxKind::GroundTruth if with_predictions => {
                (pale(class), (lw * 0.6).max(1.0), false, None)
            }
            BoxKind::GroundTruth => (class, lw, true, Some(b.tag())),
            BoxKind::OutOfRange => (
                crate::color::OUT_OF_RANGE,
                (lw * 0.6).max(1.0),
                false,
                Some("out of range".to_string()),
            ),
        };
        match b.ebox {
            Some(e) => {
                let style = BoxStyle {
                    mark_front: front,
                    ..BoxStyle::new(color, width)
                };
                if let (Some(ext), Some(t)) = (draw_ego_box(&mut img, calib, &e, style), tag) {
                    draw_tag(&mut img, ext[0], ext[1], &t, color, ts);
                }
            }
            None => {
                if let Some(r) = b.bbox {
                    let pts = [(r[0], r[1]), (r[2], r[1]), (r[2], r[3]), (r[0], r[3])];
                    for i in 0..4 {
                        dashed_line(
                            &mut img,
                            pts[i],
                            pts[(i + 1) % 4],
                            Stroke::new(color, width),
                            4.0 * ts as f64,
                            3.0 * ts as f64,
                        );
                    }
                }
            }
        }
    }
    img
}

/// The camera of `calib` seen from above.
pub fn bev_camera(calib: &CameraCalib) -> BevCamera {
    let z = calib.cam2ego.fixed_view::<3, 1>(0, 2).into_owned();
    BevCamera {
        x: calib.cam2ego[(0, 3)],
        y: calib.cam2ego[(1, 3)],
        yaw: z.y.atan2(z.x),
        hfov_deg: calib.hfov_deg(),
    }
}

/// A BEV plot of the boxes with the camera wedge, over ego x ∈ [0, X] and y ∈ [−Y, Y] where X
/// and Y cover every box (at least 60 m and 30 m, in 10 m steps), `height_px` tall.
pub fn frame_bev(calib: &CameraCalib, boxes: &[FrameBox], height_px: u32, title: &str) -> BevPlot {
    let (mut xmax, mut ymax) = (60.0f64, 30.0f64);
    for e in boxes.iter().filter_map(|b| b.ebox) {
        if e.center.x.is_finite() && e.center.y.is_finite() {
            xmax = xmax.max(e.center.x + e.l);
            ymax = ymax.max(e.center.y.abs() + e.l);
        }
    }
    let xmax = ((xmax / 10.0).ceil() * 10.0).min(300.0);
    let ymax = ((ymax / 10.0).ceil() * 10.0).min(150.0);
    let mut p = BevPlot::new((0.0, xmax), (-ymax, ymax));
    p.px_per_m = ((height_px as f64 - BevPlot::VERTICAL_MARGIN) / xmax).max(0.5);
    p.grid_step = if xmax > 120.0 { 20.0 } else { 10.0 };
    p.range_rings = (1..)
        .map(|k| k as f64 * 50.0)
        .take_while(|r| *r < xmax)
        .collect();
    p.camera = Some(bev_camera(calib));
    p.title = title.to_string();
    for b in boxes {
        if let Some(e) = b.ebox {
            let label = matches!(b.kind, BoxKind::Prediction)
                .then(|| b.score.map(|s| format!("{s:.2}")))
                .flatten();
            let color = match b.kind {
                BoxKind::OutOfRange => crate::color::OUT_OF_RANGE,
                _ => class_color(&b.class),
            };
            p.add_box(e, color, b.kind, label);
        }
    }
    p
}

/// LiDAR points `[x, y, z, intensity]` (ego frame, intensity 0–255) as grey BEV dots, brighter
/// for stronger returns.
pub fn bev_points(points: &[[f32; 4]]) -> Vec<(f64, f64, Rgb<u8>)> {
    points
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .map(|p| {
            let g = (70.0 + p[3].clamp(0.0, 255.0) * 0.7) as u8;
            (p[0] as f64, p[1] as f64, Rgb([g, g, g]))
        })
        .collect()
}

/// Panels are at least this tall: small images are enlarged by an integer factor first, so that
/// tags and the BEV stay legible.
pub const MIN_PANEL_HEIGHT: u32 = 480;

/// The image overlay and the BEV plot (with `points`, e.g. the frame's LiDAR cloud, under the
/// boxes) side by side, the BEV as tall as the image. Images lower
/// than [`MIN_PANEL_HEIGHT`] are enlarged by the smallest integer factor reaching it (K and the
/// image size scaled with them, so boxes land where they belong).
pub fn inspect_panel(
    image: &RgbImage,
    calib: &CameraCalib,
    boxes: &[FrameBox],
    points: &[[f32; 4]],
    title: &str,
) -> RgbImage {
    let f = MIN_PANEL_HEIGHT.div_ceil(image.height().max(1)).max(1);
    if f == 1 {
        return panel(image, calib, boxes, points, title);
    }
    let big = image::imageops::resize(
        image,
        image.width() * f,
        image.height() * f,
        image::imageops::FilterType::Triangle,
    );
    let mut c = calib.clone();
    let s = nalgebra::Matrix3::new(f as f64, 0.0, 0.0, 0.0, f as f64, 0.0, 0.0, 0.0, 1.0);
    c.k = s * c.k;
    c.image_size = (c.image_size.0 * f, c.image_size.1 * f);
    let boxes: Vec<FrameBox> = boxes
        .iter()
        .map(|b| FrameBox {
            bbox: b.bbox.map(|r| r.map(|v| v * f as f64)),
            ..b.clone()
        })
        .collect();
    panel(&big, &c, &boxes, points, title)
}

fn panel(
    image: &RgbImage,
    calib: &CameraCalib,
    boxes: &[FrameBox],
    points: &[[f32; 4]],
    title: &str,
) -> RgbImage {
    let overlay = draw_frame_boxes(image, calib, boxes);
    let mut bev = frame_bev(calib, boxes, image.height(), title);
    bev.points = bev_points(points);
    let bev = bev.render();
    hconcat(&[&overlay, &bev], Rgb([22, 24, 28]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cobev_data::frames::Vec3;
    use nalgebra::Matrix3;

    #[test]
    fn panel_has_both_halves_and_draws_the_boxes() {
        let calib = CameraCalib::roadside(
            Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 180.0, 0.0, 0.0, 1.0),
            (640, 360),
            Vec3::new(0.0, 0.0, 7.0),
            0.0,
            12f64.to_radians(),
            0.0,
        );
        let img = RgbImage::from_pixel(640, 360, Rgb([0, 0, 0]));
        let car = EgoBox {
            center: Vec3::new(30.0, 2.0, 0.75),
            l: 4.5,
            w: 1.8,
            h: 1.5,
            yaw: 0.3,
        };
        let boxes = vec![
            FrameBox {
                ebox: Some(car),
                bbox: None,
                class: "Car".into(),
                kind: BoxKind::GroundTruth,
                score: None,
            },
            FrameBox {
                ebox: None,
                bbox: Some([10.0, 10.0, 50.0, 40.0]),
                class: "trafficcone".into(),
                kind: BoxKind::GroundTruth,
                score: None,
            },
        ];
        let drawn = draw_frame_boxes(&img, &calib, &boxes);
        let car_px = calib.project_ego(&car.corners()[4]).unwrap();
        assert!(drawn.get_pixel(car_px.x as u32, car_px.y as u32).0[0] > 100);
        // The dashed 2D box starts at its top-left corner.
        assert!(drawn.get_pixel(12, 10).0[0] > 100);
        assert_eq!(
            drawn.get_pixel(30, 25).0,
            [0, 0, 0],
            "2D boxes are not filled"
        );
        // A 360 px image is enlarged ×2 for the panel; the boxes move with it.
        let panel = inspect_panel(&img, &calib, &boxes, &[[20.0, 0.0, 0.0, 255.0]], "test");
        assert_eq!(panel.height(), 720);
        assert!(panel.width() > 1280 + 100);
        let p = car_px * 2.0;
        assert!(panel.get_pixel(p.x as u32, p.y as u32).0[0] > 100);
        assert!(panel.get_pixel(24, 20).0[0] > 100);
        let cam = bev_camera(&calib);
        assert!(cam.yaw.abs() < 1e-12 && (cam.hfov_deg - calib.hfov_deg()).abs() < 1e-12);
    }
}
