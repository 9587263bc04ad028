//! Overlaps of the KITTI protocol: axis-aligned 2D boxes and 3D boxes (the rotated BEV
//! intersection of [`cobev_data::footprint`] × the vertical overlap), all in f64.

use cobev_data::footprint::{intersection_area, BevBox, Footprint};
use cobev_data::frames::CamBox;

/// The vertical extent [y − h, y] of a KITTI box (camera y points down, y is the bottom).
pub fn vertical_overlap(y_a: f64, h_a: f64, y_b: f64, h_b: f64) -> f64 {
    y_a.min(y_b) - (y_a - h_a).max(y_b - h_b)
}

/// 3D IoU as `d3_box_overlap` computes it: BEV intersection × vertical overlap over the union
/// of the volumes `l·h·w`; 0 when either factor is not positive.
pub fn iou_3d_from_parts(bev_inter: f64, iw: f64, vol_a: f64, vol_b: f64) -> f64 {
    if bev_inter > 0.0 && iw > 0.0 {
        let inc = iw * bev_inter;
        let ua = vol_a + vol_b - inc;
        if ua > 0.0 {
            inc / ua
        } else {
            0.0
        }
    } else {
        0.0
    }
}

/// A camera-frame box prepared for the 3D overlap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3d {
    pub foot: Footprint,
    /// Bottom (largest) camera y.
    pub y: f64,
    pub h: f64,
    pub volume: f64,
}

impl Box3d {
    /// `round_f32`: round the BEV parameters to float32 first (see [`crate::config::IouInput`]);
    /// the vertical extent and the volume always use the f64 values, as `d3_box_overlap` does.
    pub fn new(b: &CamBox, round_f32: bool) -> Self {
        let bev = BevBox::from_cam_box(b);
        Box3d {
            foot: if round_f32 { bev.rounded_f32() } else { bev }.footprint(),
            y: b.bottom.y,
            h: b.h,
            volume: b.l * b.h * b.w,
        }
    }
}

/// BEV IoU and 3D IoU of two boxes in one go (they share the polygon intersection).
pub fn bev_and_3d_iou(a: &Box3d, b: &Box3d) -> (f64, f64) {
    let inter = intersection_area(&a.foot, &b.foot);
    if inter <= 0.0 {
        return (0.0, 0.0);
    }
    let union = a.foot.area + b.foot.area - inter;
    let bev = if union > 0.0 { inter / union } else { 0.0 };
    let iw = vertical_overlap(a.y, a.h, b.y, b.h);
    (bev, iou_3d_from_parts(inter, iw, a.volume, b.volume))
}

/// `image_box_overlap(boxes, query_boxes, criterion)` for one pair, with the reference's
/// operation order: criterion −1 = IoU, 0 = intersection / area of `b` (the "boxes" side),
/// 1 = intersection / area of `q`. 0 for no overlap.
pub fn image_box_overlap(b: &[f64; 4], q: &[f64; 4], criterion: i32) -> f64 {
    let iw = b[2].min(q[2]) - b[0].max(q[0]);
    if iw > 0.0 {
        let ih = b[3].min(q[3]) - b[1].max(q[1]);
        if ih > 0.0 {
            let q_area = (q[2] - q[0]) * (q[3] - q[1]);
            let b_area = (b[2] - b[0]) * (b[3] - b[1]);
            let ua = match criterion {
                -1 => b_area + q_area - iw * ih,
                0 => b_area,
                1 => q_area,
                _ => 1.0,
            };
            return iw * ih / ua;
        }
    }
    0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use cobev_data::footprint::bev_iou;
    use std::f64::consts::PI;

    fn fp(x: f64, z: f64, l: f64, w: f64, ry: f64) -> Footprint {
        BevBox { x, z, l, w, ry }.footprint()
    }

    #[test]
    fn identical_boxes_have_iou_one() {
        for &(x, z, ry) in &[
            (0.0, 0.0, 0.0),
            (-2.8, 81.04, 0.01),
            (30.0, 105.0, 1.234),
            (5.0, 40.0, -PI),
        ] {
            let a = fp(x, z, 4.2, 1.8, ry);
            assert!((bev_iou(&a, &a) - 1.0).abs() < 1e-12, "{x} {z} {ry}");
            let b3 = Box3d::new(
                &CamBox {
                    bottom: nalgebra::Vector3::new(x, 1.5, z),
                    h: 1.6,
                    w: 1.8,
                    l: 4.2,
                    ry,
                },
                false,
            );
            let (bev, d3) = bev_and_3d_iou(&b3, &b3);
            assert!((bev - 1.0).abs() < 1e-12 && (d3 - 1.0).abs() < 1e-12);
        }
        // Same box, heading reversed (the reference kernel gives −1.47 for this).
        let a = fp(-7.27, 32.66, 0.87, 0.64, -2.66);
        let b = fp(-7.27, 32.66, 0.87, 0.64, -2.66 + PI);
        assert!((bev_iou(&a, &b) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn disjoint_and_touching_boxes() {
        let a = fp(0.0, 0.0, 4.0, 2.0, 0.0);
        assert_eq!(bev_iou(&a, &fp(10.0, 0.0, 4.0, 2.0, 0.3)), 0.0);
        // Sharing the edge x = 2 exactly.
        assert_eq!(bev_iou(&a, &fp(4.0, 0.0, 4.0, 2.0, 0.0)), 0.0);
        // Touching at one corner.
        assert_eq!(bev_iou(&a, &fp(4.0, 2.0, 4.0, 2.0, 0.0)), 0.0);
        // Rotated boxes sharing an edge: zero up to rounding.
        let ry: f64 = 0.7;
        let (sn, cs) = ry.sin_cos();
        // Heading (cos ry, −sin ry); move by the full length along the heading.
        let b = fp(4.0 * cs, -4.0 * sn, 4.0, 2.0, ry);
        let a = fp(0.0, 0.0, 4.0, 2.0, ry);
        assert!(bev_iou(&a, &b) < 1e-12, "{}", bev_iou(&a, &b));
    }

    #[test]
    fn symmetric_and_pi_invariant() {
        let cases = [
            (fp(0.3, 20.0, 4.5, 1.9, 0.4), fp(1.0, 20.5, 4.2, 1.8, 0.9)),
            (
                fp(-3.0, 50.0, 0.8, 0.6, -1.2),
                fp(-2.9, 50.1, 0.7, 0.7, 2.0),
            ),
            (
                fp(10.0, 90.0, 12.0, 2.5, 0.0),
                fp(11.0, 90.0, 4.0, 2.0, PI / 2.0),
            ),
        ];
        for (a, b) in cases {
            let ab = bev_iou(&a, &b);
            assert!(ab > 0.0);
            assert!((ab - bev_iou(&b, &a)).abs() < 1e-12);
        }
        let a = BevBox {
            x: 0.3,
            z: 20.0,
            l: 4.5,
            w: 1.9,
            ry: 0.4,
        };
        let b = BevBox {
            x: 1.0,
            z: 20.5,
            l: 4.2,
            w: 1.8,
            ry: 0.9,
        };
        let base = bev_iou(&a.footprint(), &b.footprint());
        for k in [-2.0, -1.0, 1.0, 3.0] {
            let a2 = BevBox {
                ry: a.ry + k * PI,
                ..a
            };
            let b2 = BevBox {
                ry: b.ry - k * PI,
                ..b
            };
            assert!((bev_iou(&a2.footprint(), &b2.footprint()) - base).abs() < 1e-12);
        }
    }

    #[test]
    fn nested_and_hand_computed() {
        // Nested: a 2×1 box inside a 4×2 box → IoU = 2/8.
        let big = fp(0.0, 0.0, 4.0, 2.0, 0.3);
        let small = fp(0.0, 0.0, 2.0, 1.0, 0.3);
        assert!((bev_iou(&big, &small) - 0.25).abs() < 1e-12);
        // Two axis-aligned unit squares offset by 0.5 in x: inter 0.5, union 1.5.
        let a = fp(0.0, 0.0, 1.0, 1.0, 0.0);
        let b = fp(0.5, 0.0, 1.0, 1.0, 0.0);
        assert!((bev_iou(&a, &b) - 1.0 / 3.0).abs() < 1e-12);
        // A unit square and the same square rotated by 45°: the intersection is a regular
        // octagon of area 2(√2 − 1).
        let r = fp(0.0, 0.0, 1.0, 1.0, PI / 4.0);
        let inter = 2.0 * (2f64.sqrt() - 1.0);
        assert!((intersection_area(&a, &r) - inter).abs() < 1e-12);
        assert!((bev_iou(&a, &r) - inter / (2.0 - inter)).abs() < 1e-12);
        // 3D: same footprint, heights [0,2] and [1,3] (y is the bottom, boxes span [y−h, y]).
        let mk = |y: f64| {
            Box3d::new(
                &CamBox {
                    bottom: nalgebra::Vector3::new(0.0, y, 10.0),
                    h: 2.0,
                    w: 1.0,
                    l: 1.0,
                    ry: 0.0,
                },
                false,
            )
        };
        let (bev, d3) = bev_and_3d_iou(&mk(2.0), &mk(3.0));
        assert!((bev - 1.0).abs() < 1e-12);
        assert!((d3 - 1.0 / 3.0).abs() < 1e-12, "{d3}");
        let (_, d3) = bev_and_3d_iou(&mk(2.0), &mk(4.0));
        assert_eq!(d3, 0.0);
    }

    #[test]
    fn degenerate_boxes_give_zero() {
        let a = fp(0.0, 0.0, 4.0, 2.0, 0.2);
        for d in [
            fp(0.0, 0.0, 0.0, 2.0, 0.2),
            fp(0.0, 0.0, 4.0, 0.0, 0.0),
            fp(0.0, 0.0, 0.0, 0.0, 1.0),
        ] {
            assert_eq!(bev_iou(&a, &d), 0.0);
            assert_eq!(bev_iou(&d, &a), 0.0);
            assert_eq!(bev_iou(&d, &d), 0.0);
        }
    }

    #[test]
    fn image_overlap_criteria() {
        let a = [0.0, 0.0, 10.0, 10.0];
        let b = [5.0, 0.0, 15.0, 20.0];
        assert!((image_box_overlap(&a, &b, -1) - 50.0 / 250.0).abs() < 1e-15);
        assert!((image_box_overlap(&a, &b, 0) - 0.5).abs() < 1e-15);
        assert!((image_box_overlap(&a, &b, 1) - 0.25).abs() < 1e-15);
        assert_eq!(image_box_overlap(&a, &[10.0, 0.0, 20.0, 10.0], -1), 0.0);
    }
}
