//! Rotated box footprints on the camera (x, z) ground plane and their exact overlap: the BEV
//! IoU of the KITTI protocol (`cobev-eval`) and of the distillation's response weights
//! (`cobev-model`), all in f64.
//!
//! The rotated intersection is exact convex-polygon clipping (Sutherland–Hodgman), not the
//! reference's float32 CUDA kernel, which returns wrong values for exactly coincident
//! footprints (see `tests/fixtures/reference/kitti-eval/README.md`). Clipping is done in coordinates
//! relative to the first box's centre so boxes 100 m away lose no precision, and the result is
//! clamped to `[0, min(area_a, area_b)]`; identical boxes give exactly their area, touching
//! boxes (a shared edge) give 0 up to rounding, degenerate boxes (zero length or width) give 0.
//!
//! The BEV footprint of a camera-frame box is the bottom face of
//! [`crate::frames::CamBox::corners`] with the identity tilt, projected on (x, z): the same
//! corners as the reference's `rbbox_to_corners` on `(x, z, l, w, ry)`.

use crate::frames::CamBox;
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

    /// The parameters rounded to float32, as the reference's float32 overlap kernel receives
    /// them.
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
