//! 3D box wireframes projected into an image.
//!
//! Corners are in the order of `cobev_data::frames` (bottom face 0..3 = front-left, front-right,
//! rear-right, rear-left; top face 4..7 likewise), so the front face is 0-1-5-4 and is marked
//! with its two diagonals. Each edge is clipped against the camera's near plane
//! (`frames::NEAR_PLANE`) before projection: a box partly behind the camera is drawn up to the
//! plane, one entirely behind it is not drawn.

use cobev_data::frames::{
    bbox_of, project, transform_point, CamBox, CameraCalib, EgoBox, Vec3, BOX_EDGES, NEAR_PLANE,
};
use image::{Rgb, RgbImage};
use nalgebra::{Matrix3, Vector2};

use crate::draw::{fill_rect, line, Stroke};
use crate::text::{draw_text, text_size, Anchor};

/// How a box is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxStyle {
    pub stroke: Stroke,
    /// Draw the diagonals of the front face (the face the heading points through).
    pub mark_front: bool,
}

impl BoxStyle {
    pub fn new(color: Rgb<u8>, width: f64) -> Self {
        BoxStyle {
            stroke: Stroke::new(color, width),
            mark_front: true,
        }
    }
}

/// The part of segment `a`–`b` with camera z ≥ `NEAR_PLANE`, if any.
fn clip_near(a: Vec3, b: Vec3) -> Option<(Vec3, Vec3)> {
    let (ia, ib) = (a.z >= NEAR_PLANE, b.z >= NEAR_PLANE);
    match (ia, ib) {
        (true, true) => Some((a, b)),
        (false, false) => None,
        _ => {
            let t = (NEAR_PLANE - a.z) / (b.z - a.z);
            let m = a + (b - a) * t;
            if ia {
                Some((a, m))
            } else {
                Some((m, b))
            }
        }
    }
}

/// Draws the 3D segment `a`–`b` (camera frame) projected with `k`; returns the projected ends.
pub fn draw_segment3d(
    img: &mut RgbImage,
    k: &Matrix3<f64>,
    a: Vec3,
    b: Vec3,
    s: Stroke,
) -> Option<[Vector2<f64>; 2]> {
    let (a, b) = clip_near(a, b)?;
    let pa = project(k, &a)?;
    let pb = project(k, &b)?;
    line(img, (pa.x, pa.y), (pb.x, pb.y), s);
    Some([pa, pb])
}

/// Draws a wireframe from 8 camera-frame corners; returns the 2D extent of what was drawn
/// (unclipped to the image), or `None` when the box is entirely behind the camera.
pub fn draw_box3d(
    img: &mut RgbImage,
    k: &Matrix3<f64>,
    corners: &[Vec3; 8],
    style: BoxStyle,
) -> Option<[f64; 4]> {
    let mut ends = Vec::with_capacity(24);
    for &(i, j) in &BOX_EDGES {
        if let Some(p) = draw_segment3d(img, k, corners[i], corners[j], style.stroke) {
            ends.extend(p);
        }
    }
    if style.mark_front {
        let thin = Stroke {
            width: (style.stroke.width * 0.6).max(1.0),
            ..style.stroke
        };
        draw_segment3d(img, k, corners[0], corners[5], thin);
        draw_segment3d(img, k, corners[1], corners[4], thin);
    }
    bbox_of(&ends)
}

/// Draws an ego-frame box seen by `calib`'s camera.
pub fn draw_ego_box(
    img: &mut RgbImage,
    calib: &CameraCalib,
    b: &EgoBox,
    style: BoxStyle,
) -> Option<[f64; 4]> {
    let e2c = calib.ego2cam();
    let c = b.corners().map(|p| transform_point(&e2c, &p));
    draw_box3d(img, &calib.k, &c, style)
}

/// Draws a camera-frame (KITTI-style) box; `tilt` is the local→camera tilt of
/// [`CamBox::corners`] (identity for KITTI, `calib.ground_tilt()` for roadside data).
pub fn draw_cam_box(
    img: &mut RgbImage,
    k: &Matrix3<f64>,
    b: &CamBox,
    tilt: &Matrix3<f64>,
    style: BoxStyle,
) -> Option<[f64; 4]> {
    draw_box3d(img, k, &b.corners(tilt), style)
}

/// A small filled tag with `text` just above `(x, y)` (e.g. the top-left of a drawn box), kept
/// inside the image.
pub fn draw_tag(img: &mut RgbImage, x: f64, y: f64, text: &str, bg: Rgb<u8>, scale: u32) {
    if !(x.is_finite() && y.is_finite()) || text.is_empty() {
        return;
    }
    let (w, h) = text_size(text, scale);
    let (w, h) = (w as f64 + 2.0, h as f64 + 2.0);
    let x = x.clamp(0.0, (img.width() as f64 - w).max(0.0));
    let y = (y - h).clamp(0.0, (img.height() as f64 - h).max(0.0));
    fill_rect(img, [x, y, x + w, y + h], bg, 0.85);
    let luminance = 0.299 * bg.0[0] as f64 + 0.587 * bg.0[1] as f64 + 0.114 * bg.0[2] as f64;
    let fg = if luminance > 140.0 {
        Rgb([0, 0, 0])
    } else {
        Rgb([255, 255, 255])
    };
    draw_text(img, x + 1.0, y + 1.0, text, fg, scale, Anchor::TopLeft);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> CameraCalib {
        CameraCalib::roadside(
            Matrix3::new(400.0, 0.0, 320.0, 0.0, 400.0, 180.0, 0.0, 0.0, 1.0),
            (640, 360),
            Vec3::new(0.0, 0.0, 6.0),
            0.0,
            12f64.to_radians(),
            0.0,
        )
    }

    #[test]
    fn wireframe_colours_its_projected_corners() {
        let calib = camera();
        let mut img = RgbImage::new(640, 360);
        let b = EgoBox {
            center: Vec3::new(25.0, 1.0, 0.8),
            l: 4.5,
            w: 1.9,
            h: 1.6,
            yaw: 0.4,
        };
        let red = Rgb([255, 0, 0]);
        let ext = draw_ego_box(&mut img, &calib, &b, BoxStyle::new(red, 1.0)).unwrap();
        for c in b.corners() {
            let p = calib.project_ego(&c).unwrap();
            assert!(p.x > 0.0 && p.x < 640.0 && p.y > 0.0 && p.y < 360.0);
            assert!(p.x >= ext[0] - 1e-9 && p.x <= ext[2] + 1e-9);
            let px = img.get_pixel(p.x as u32, p.y as u32);
            assert!(px.0[0] > 100, "corner {p} not drawn: {px:?}");
        }
        // The box centre's pixel is inside the wireframe, not on it.
        let c = calib.project_ego(&b.center).unwrap();
        assert_eq!(img.get_pixel(c.x as u32, c.y as u32).0[0], 0);
    }

    #[test]
    fn boxes_behind_the_camera_are_skipped_or_clipped() {
        let calib = camera();
        let mut img = RgbImage::new(640, 360);
        let behind = EgoBox {
            center: Vec3::new(-10.0, 0.0, 0.8),
            l: 4.0,
            w: 2.0,
            h: 1.6,
            yaw: 0.0,
        };
        assert!(draw_ego_box(&mut img, &calib, &behind, BoxStyle::new(Rgb([9; 3]), 2.0)).is_none());
        assert!(img.pixels().all(|p| p.0 == [0, 0, 0]));
        // A long box straddling the camera: drawn, and finite.
        let straddle = EgoBox {
            center: Vec3::new(0.0, 0.0, 1.0),
            l: 30.0,
            w: 2.0,
            h: 2.0,
            yaw: 0.0,
        };
        let e = draw_ego_box(&mut img, &calib, &straddle, BoxStyle::new(Rgb([9; 3]), 2.0));
        assert!(e.unwrap().iter().all(|v| v.is_finite()));
        draw_tag(&mut img, -5.0, 2.0, "car 0.9", Rgb([255, 80, 60]), 1);
    }
}
