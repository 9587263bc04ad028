//! Overlaps of the KITTI protocol: axis-aligned 2D boxes, rotated BEV footprints, and 3D boxes
//! (rotated BEV intersection × vertical overlap), all in f64.
//!
//! The rotated intersection is exact convex-polygon clipping (Sutherland–Hodgman), not the
//! reference's float32 CUDA kernel, which returns wrong values for exactly coincident
//! footprints (see `tests/fixtures/reference/kitti-eval/README.md`). Clipping is done in coordinates
//! relative to the first box's centre so boxes 100 m away lose no precision, and the result is
//! clamped to `[0, min(area_a, area_b)]`; identical boxes give exactly their area, touching
//! boxes (a shared edge) give 0 up to rounding, degenerate boxes (zero length or width) give 0.
//!
//! The BEV footprint of a camera-frame box is the bottom face of
//! [`cobev_data::frames::CamBox::corners`] with the identity tilt, projected on (x, z): the same
//! corners as the reference's `rbbox_to_corners` on `(x, z, l, w, ry)`.

use cobev_data::frames::CamBox;
use nalgebra::Matrix3;

/// A rotated rectangle on the camera (x, z) plane: centre, length along the heading, width,
/// and KITTI `ry`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevBox {
    pub x: f64,
    pub z: f64,
    pub l: f64,
    pub w: f64,
    pub ry: f64,
}

/// A [`BevBox`] with its corners computed once (counter-clockwise in (x, z)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    pub center: [f64; 2],
    pub corners: [[f64; 2]; 4],
    pub area: f64,
    /// Half the diagonal: no point of the footprint is farther from the centre.
    pub radius: f64,
}

impl BevBox {
    pub fn from_cam_box(b: &CamBox) -> Self {
        BevBox {
            x: b.bottom.x,
            z: b.bottom.z,
            l: b.l,
            w: b.w,
            ry: b.ry,
        }
    }

    pub fn footprint(&self) -> Footprint {
        let cam = CamBox {
            bottom: nalgebra::Vector3::new(self.x, 0.0, self.z),
            h: 0.0,
            w: self.w,
            l: self.l,
            ry: self.ry,
        };
        let c = cam.corners(&Matrix3::identity());
        let mut corners = [
            [c[0].x, c[0].z],
            [c[1].x, c[1].z],
            [c[2].x, c[2].z],
            [c[3].x, c[3].z],
        ];
        // The bottom face order is front-left, front-right, rear-right, rear-left; make it
        // counter-clockwise on (x, z) so the clipping's inside test is a left-of-edge test.
        if signed_area(&corners) < 0.0 {
            corners.reverse();
        }
        let (l, w) = (self.l.abs(), self.w.abs());
        Footprint {
            center: [self.x, self.z],
            corners,
            area: l * w,
            radius: 0.5 * (l * l + w * w).sqrt(),
        }
    }
}

fn signed_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (p[i], p[(i + 1) % n]);
        s += a[0] * b[1] - b[0] * a[1];
    }
    0.5 * s
}

/// At most 8 vertices result from clipping a quadrilateral by 4 half-planes.
const MAX_VERTS: usize = 12;

#[derive(Clone, Copy)]
struct Poly {
    n: usize,
    v: [[f64; 2]; MAX_VERTS],
}

/// Clips `subject` by the half-plane left of the directed edge p → q.
fn clip(subject: &Poly, p: [f64; 2], q: [f64; 2]) -> Poly {
    let mut out = Poly {
        n: 0,
        v: [[0.0; 2]; MAX_VERTS],
    };
    if subject.n == 0 {
        return out;
    }
    let (ex, ey) = (q[0] - p[0], q[1] - p[1]);
    if ex == 0.0 && ey == 0.0 {
        // A zero-length edge of a degenerate clip box bounds nothing.
        return *subject;
    }
    let side = |v: [f64; 2]| ex * (v[1] - p[1]) - ey * (v[0] - p[0]);
    let push = |o: &mut Poly, v: [f64; 2]| {
        if o.n < MAX_VERTS {
            o.v[o.n] = v;
            o.n += 1;
        }
    };
    for i in 0..subject.n {
        let a = subject.v[i];
        let b = subject.v[(i + 1) % subject.n];
        let (da, db) = (side(a), side(b));
        let (a_in, b_in) = (da >= 0.0, db >= 0.0);
        if a_in {
            push(&mut out, a);
        }
        if a_in != b_in {
            // da and db have strictly different signs here, so the denominator is non-zero
            // and t ∈ [0, 1]: the new vertex lies on the segment a-b.
            let t = da / (da - db);
            push(
                &mut out,
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])],
            );
        }
    }
    out
}

/// Exact intersection area of two footprints.
pub fn intersection_area(a: &Footprint, b: &Footprint) -> f64 {
    if !(a.area > 0.0 && b.area > 0.0) {
        return 0.0;
    }
    let (cx, cz) = (a.center[0], a.center[1]);
    let (dx, dz) = (b.center[0] - cx, b.center[1] - cz);
    if dx * dx + dz * dz >= (a.radius + b.radius) * (a.radius + b.radius) {
        return 0.0;
    }
    let rel = |p: [f64; 2]| [p[0] - cx, p[1] - cz];
    let mut poly = Poly {
        n: 4,
        v: [[0.0; 2]; MAX_VERTS],
    };
    for i in 0..4 {
        poly.v[i] = rel(a.corners[i]);
    }
    for i in 0..4 {
        poly = clip(&poly, rel(b.corners[i]), rel(b.corners[(i + 1) % 4]));
        if poly.n < 3 {
            return 0.0;
        }
    }
    signed_area(&poly.v[..poly.n]).clamp(0.0, a.area.min(b.area))
}

/// Rotated BEV IoU (the reference's criterion −1); 0 when the union is empty.
pub fn bev_iou(a: &Footprint, b: &Footprint) -> f64 {
    let inter = intersection_area(a, b);
    let union = a.area + b.area - inter;
    if union > 0.0 && inter > 0.0 {
        inter / union
    } else {
        0.0
    }
}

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

impl BevBox {
    /// The parameters rounded to float32, as the reference kernel receives them.
    pub fn rounded_f32(&self) -> Self {
        let r = |v: f64| v as f32 as f64;
        BevBox {
            x: r(self.x),
            z: r(self.z),
            l: r(self.l),
            w: r(self.w),
            ry: r(self.ry),
        }
    }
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
    fn footprint_matches_reference_rbbox_to_corners() {
        // rbbox_to_corners: corner = (c·x + s·y + cx, −s·x + c·y + cy) for the local corners
        // (±l/2, ±w/2); the set of corners must be the same.
        let b = BevBox {
            x: 3.0,
            z: 40.0,
            l: 4.0,
            w: 2.0,
            ry: 0.6,
        };
        let f = b.footprint();
        let (s, c) = b.ry.sin_cos();
        for (lx, ly) in [(-2.0, -1.0), (-2.0, 1.0), (2.0, 1.0), (2.0, -1.0)] {
            let p = [c * lx + s * ly + b.x, -s * lx + c * ly + b.z];
            assert!(f
                .corners
                .iter()
                .any(|q| (q[0] - p[0]).abs() < 1e-12 && (q[1] - p[1]).abs() < 1e-12));
        }
        assert!(signed_area(&f.corners) > 0.0);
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
