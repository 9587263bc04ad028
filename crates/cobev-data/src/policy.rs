//! The input policy (data-specs/README.md, "Input policy"): the plausible ranges every reader
//! enforces, in one place. Each check returns the message of the violation (field, value,
//! allowed range); the reader wraps it in a [`crate::DataError`] naming the file and line.

use nalgebra::{Matrix3, Vector3};

/// A value as a message shows it: plain decimals for ordinary magnitudes, an exponent for tiny
/// or huge ones (`1e-300`, not 300 zeros).
pub fn num(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || !v.is_finite() || (1e-6..1e15).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Focal lengths fx, fy (pixels): a real camera has tens to tens of thousands; below 1 px or
/// above 1e6 px the intrinsics are ill-conditioned (the lifting inverts K).
pub const FOCAL_RANGE_PX: (f64, f64) = (1.0, 1e6);
/// Principal point (pixels) when the image size is unknown.
pub const PRINCIPAL_RANGE_PX: (f64, f64) = (-1e6, 1e6);
/// Principal point relative to a known image size (w, h), checked when a dataset frame's
/// calibration meets its image: cx ∈ [0.3 w, 0.7 w], cy ∈ [0.3 h, 0.7 h]. A camera's principal
/// point lies near its image centre (DAIR-V2X-I, Rope3D and KITTI all within 0.46–0.51 of each
/// side), so intrinsics written for another resolution are caught: a 1920×1080 K with a
/// 192×108 image, or with an image twice or four times as wide and high (cx at 1/4 or 1/8).
pub const PRINCIPAL_CENTRAL: (f64, f64) = (0.3, 0.7);
/// Skew K[0][1] (pixels, absolute).
pub const MAX_SKEW_PX: f64 = 1e6;
/// Smallest accepted ratio of K's smallest to largest singular value.
pub const MIN_K_RCOND: f64 = 1e-12;
/// Box dimensions h, w, l (metres): a label must be ≥ 0 (0 marks KITTI's DontCare / 2D-only
/// rows) and below 100 m.
pub const BOX_DIM_RANGE_M: (f64, f64) = (0.0, 100.0);
/// Box dimensions of a *prediction* (a row with a score), metres: any non-negative size up to
/// the location bound (an untrained model may predict absurd sizes; that is a result, not a
/// malformed file).
pub const PRED_DIM_RANGE_M: (f64, f64) = (0.0, MAX_ABS_LOCATION_M);
/// Box locations x, y, z (metres, camera or ego frame): |v| ≤ 1e4 (the datasets label to
/// ~200 m; the KITTI convention's −1000 placeholder of 2D-only rows fits).
pub const MAX_ABS_LOCATION_M: f64 = 1e4;
/// Angles (rotation_y, alpha, yaw; radians): |v| ≤ 100 (any wrap of a real angle fits; the
/// KITTI placeholder −10 too).
pub const MAX_ABS_ANGLE_RAD: f64 = 100.0;
/// 2D box coordinates (pixels): |v| ≤ 1e6.
pub const MAX_ABS_PIXEL: f64 = 1e6;
/// Largest |RᵀR − I| entry accepted for a rotation read from a file (files of 4–6 decimals
/// round to about 1e-4).
pub const ROTATION_TOLERANCE: f64 = 1e-3;
/// Camera height above a ground plane (metres): above it, and at most 1 km (roadside poles
/// stand 2–30 m high; a denorm with a 1e-8 normal would put the camera at 5e8 m).
pub const MAX_CAMERA_HEIGHT_M: f64 = 1000.0;
/// Largest angle between a ground plane's up direction and the camera's up (−y), degrees: a
/// roadside camera looks at the road from above, pitched and rolled well below 90° (a vertical
/// "ground" is no calibration).
pub const MAX_GROUND_TILT_DEG: f64 = 80.0;

/// Checks a rotation matrix read from a file: finite, orthonormal within
/// [`ROTATION_TOLERANCE`], determinant +1 (a reflection or a scaled matrix is no rotation).
pub fn check_rotation(r: &Matrix3<f64>) -> Result<(), String> {
    if let Some(v) = r.iter().find(|v| !v.is_finite()) {
        return Err(format!("holds {}, must be finite", num(*v)));
    }
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if ortho > ROTATION_TOLERANCE || det <= 0.0 {
        return Err(format!(
            "not a rotation (|RᵀR − I| = {ortho:.2e}, det = {det:.6}; allowed |RᵀR − I| ≤ \
             {ROTATION_TOLERANCE:e} and det > 0)"
        ));
    }
    Ok(())
}

/// Checks a rigid transform `[R | t]` read from a file: R per [`check_rotation`], every
/// |t_i| ≤ [`MAX_ABS_LOCATION_M`].
pub fn check_rigid(r: &Matrix3<f64>, t: &Vector3<f64>) -> Result<(), String> {
    check_rotation(r)?;
    if let Some(v) = t
        .iter()
        .find(|v| !(-MAX_ABS_LOCATION_M..=MAX_ABS_LOCATION_M).contains(*v))
    {
        return Err(format!(
            "translation {} m, allowed −{MAX_ABS_LOCATION_M}..={MAX_ABS_LOCATION_M} m",
            num(*v)
        ));
    }
    Ok(())
}

/// Checks a ground plane `n·x + d = 0` in camera coordinates (d > 0, the camera above it): the
/// camera height `d / |n|` in (0, [`MAX_CAMERA_HEIGHT_M`]] and the plane's up direction within
/// [`MAX_GROUND_TILT_DEG`] of the camera's up.
pub fn check_ground(normal: &Vector3<f64>, d: f64) -> Result<(), String> {
    let height = d / normal.norm();
    if !(height > 0.0 && height <= MAX_CAMERA_HEIGHT_M) {
        return Err(format!(
            "puts the camera {} m above the ground, allowed 0..={MAX_CAMERA_HEIGHT_M} m",
            num(height)
        ));
    }
    let tilt = (-normal.y / normal.norm())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    if tilt > MAX_GROUND_TILT_DEG {
        return Err(format!(
            "is tilted {tilt:.1}° from the camera's horizontal, allowed up to \
             {MAX_GROUND_TILT_DEG}° (a roadside camera looks down at the ground)"
        ));
    }
    Ok(())
}

/// Checks a 3×3 intrinsic matrix: finite, fx, fy in [`FOCAL_RANGE_PX`] (after dividing by
/// K[2][2], which must be > 0), bottom row (0, 0, K[2][2]), bounded skew and principal point
/// (relative to `image_size` when known), and well-conditioned (K⁻¹ exists and is accurate).
pub fn check_intrinsics(k: &Matrix3<f64>, image_size: Option<(u32, u32)>) -> Result<(), String> {
    if let Some(v) = k.iter().find(|v| !v.is_finite()) {
        return Err(format!("K holds {}, must be finite", num(*v)));
    }
    let k22 = k[(2, 2)];
    if k22 <= 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 {
        return Err(format!(
            "bottom row is ({}, {}, {}), must be (0, 0, s) with s > 0",
            k[(2, 0)],
            k[(2, 1)],
            k22
        ));
    }
    let (lo, hi) = FOCAL_RANGE_PX;
    for (name, v) in [("fx", k[(0, 0)] / k22), ("fy", k[(1, 1)] / k22)] {
        if !(lo..=hi).contains(&v) {
            return Err(format!("{name} = {} px, allowed {lo}..={hi} px", num(v)));
        }
    }
    let skew = k[(0, 1)] / k22;
    if skew.abs() > MAX_SKEW_PX || k[(1, 0)] != 0.0 {
        return Err(format!(
            "skew K[0][1] = {}, K[1][0] = {}: allowed |skew| ≤ {MAX_SKEW_PX} px and K[1][0] = 0",
            num(skew),
            num(k[(1, 0)])
        ));
    }
    let (cx, cy) = (k[(0, 2)] / k22, k[(1, 2)] / k22);
    let ranges = match image_size {
        Some((w, h)) if w > 0 && h > 0 => {
            let r = |n: u32| {
                (
                    PRINCIPAL_CENTRAL.0 * n as f64,
                    PRINCIPAL_CENTRAL.1 * n as f64,
                )
            };
            [
                ("cx", cx, r(w), "image width"),
                ("cy", cy, r(h), "image height"),
            ]
        }
        _ => [
            ("cx", cx, PRINCIPAL_RANGE_PX, "no image size"),
            ("cy", cy, PRINCIPAL_RANGE_PX, "no image size"),
        ],
    };
    for (name, v, (lo, hi), why) in ranges {
        if !(lo..=hi).contains(&v) {
            let size = image_size.map_or(String::new(), |(w, h)| format!(" ({w}×{h} image)"));
            return Err(format!(
                "{name} = {} px outside the plausible {lo}..={hi} px ({why}){size}",
                num(v)
            ));
        }
    }
    let sv = k.singular_values();
    let (smin, smax) = (sv.min(), sv.max());
    if !(smax > 0.0 && smin / smax >= MIN_K_RCOND) || k.try_inverse().is_none() {
        return Err(format!(
            "K is ill-conditioned (singular values {smin:e}..{smax:e}, ratio below {MIN_K_RCOND:e})"
        ));
    }
    Ok(())
}

/// Checks one labelled 3D box (h, w, l and location x, y, z, any frame) and its angles:
/// finite, dimensions in [`BOX_DIM_RANGE_M`], |location| ≤ [`MAX_ABS_LOCATION_M`], |angle| ≤
/// [`MAX_ABS_ANGLE_RAD`]. `dims` and `loc` name their fields.
pub fn check_box(
    dims: [(&str, f64); 3],
    loc: [(&str, f64); 3],
    angles: &[(&str, f64)],
) -> Result<(), String> {
    check_box_in(BOX_DIM_RANGE_M, dims, loc, angles)
}

/// [`check_box`] with another range of the dimensions (e.g. [`PRED_DIM_RANGE_M`]).
pub fn check_box_in(
    (lo, hi): (f64, f64),
    dims: [(&str, f64); 3],
    loc: [(&str, f64); 3],
    angles: &[(&str, f64)],
) -> Result<(), String> {
    for (name, v) in dims {
        if !(lo..=hi).contains(&v) {
            return Err(format!(
                "field `{name}`: {} m, allowed {lo}..={hi} m",
                num(v)
            ));
        }
    }
    for (name, v) in loc {
        if !(-MAX_ABS_LOCATION_M..=MAX_ABS_LOCATION_M).contains(&v) {
            return Err(format!(
                "field `{name}`: {} m, allowed −{MAX_ABS_LOCATION_M}..={MAX_ABS_LOCATION_M} m",
                num(v)
            ));
        }
    }
    check_angles(angles)
}

/// Checks angles (radians): |v| ≤ [`MAX_ABS_ANGLE_RAD`].
pub fn check_angles(angles: &[(&str, f64)]) -> Result<(), String> {
    for &(name, v) in angles {
        if !(-MAX_ABS_ANGLE_RAD..=MAX_ABS_ANGLE_RAD).contains(&v) {
            return Err(format!(
                "field `{name}`: {} rad, allowed −{MAX_ABS_ANGLE_RAD}..={MAX_ABS_ANGLE_RAD} rad",
                num(v)
            ));
        }
    }
    Ok(())
}

/// Checks 2D box pixel coordinates: |v| ≤ [`MAX_ABS_PIXEL`].
pub fn check_pixels(vals: &[(&str, f64)]) -> Result<(), String> {
    for &(name, v) in vals {
        if !(-MAX_ABS_PIXEL..=MAX_ABS_PIXEL).contains(&v) {
            return Err(format!(
                "field `{name}`: {} px, allowed −{MAX_ABS_PIXEL}..={MAX_ABS_PIXEL} px",
                num(v)
            ));
        }
    }
    Ok(())
}

/// Whether a label row marks a 2-D-only annotation: every 3-D field (h, w, l, x, y, z) is 0, as
/// Rope3D (and some exports) write objects annotated only in 2-D. Such rows are never 3-D boxes.
pub fn is_2d_only(dims: [f64; 3], loc: [f64; 3]) -> bool {
    dims.iter().chain(&loc).all(|&v| v == 0.0)
}

/// The shape of a *ground-truth* object (a label row, not a prediction): its 3-D box, when it
/// has one (`None` for a [`is_2d_only`] row), with every dimension > 0, and a 2-D box that is not
/// inverted (`x2 ≥ x1`, `y2 ≥ y1`). A zero-size or inverted box could never be matched: the
/// evaluation would count a miss that no detector can avoid.
pub fn check_ground_truth_extent(
    dims: Option<[(&str, f64); 3]>,
    bbox: [(&str, f64); 4],
) -> Result<(), String> {
    if let Some((name, v)) = dims.iter().flatten().find(|(_, v)| *v <= 0.0) {
        return Err(format!(
            "field `{name}`: {} m: a labelled 3-D box needs every dimension > 0 (a 2-D-only row \
             has all of its 3-D fields 0)",
            num(*v)
        ));
    }
    for (lo, hi) in [(bbox[0], bbox[2]), (bbox[1], bbox[3])] {
        if hi.1 < lo.1 {
            return Err(format!(
                "field `{}`: {} px is less than `{}` = {} px: an inverted 2-D box",
                hi.0,
                num(hi.1),
                lo.0,
                num(lo.1)
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k(fx: f64, fy: f64, cx: f64, cy: f64) -> Matrix3<f64> {
        Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
    }

    #[test]
    fn intrinsics_ranges() {
        assert!(check_intrinsics(&k(2181.2, 2176.5, 958.2, 542.9), Some((1920, 1080))).is_ok());
        assert!(check_intrinsics(&k(151.3, 149.8, 99.2, 61.7), None).is_ok());
        let e = check_intrinsics(&k(1e-300, 1e-300, 958.0, 540.0), None).unwrap_err();
        assert!(
            e.contains("fx = 1e-300") && e.contains("1..=1000000"),
            "{e}"
        );
        let e = check_intrinsics(&k(2000.0, 2000.0, 960.0, 540.0), Some((192, 108))).unwrap_err();
        assert!(e.contains("cx = 960") && e.contains("192×108"), "{e}");
        let mut bad = k(2000.0, 2000.0, 960.0, 540.0);
        bad[(2, 1)] = 0.5;
        assert!(check_intrinsics(&bad, None).is_err());
    }

    #[test]
    fn box_ranges() {
        let ok = check_box(
            [("h", 1.5), ("w", 1.8), ("l", 4.2)],
            [("x", 1.0), ("y", 2.0), ("z", 30.0)],
            &[("ry", 0.3)],
        );
        assert!(ok.is_ok());
        let e = check_box(
            [("h", -1.0), ("w", 1.8), ("l", 4.2)],
            [("x", 1.0), ("y", 2.0), ("z", 30.0)],
            &[],
        )
        .unwrap_err();
        assert!(e.contains("`h`") && e.contains("-1"), "{e}");
        assert!(check_box(
            [("h", 1.0), ("w", 1.8), ("l", 4.2)],
            [("x", 1e300), ("y", 2.0), ("z", 30.0)],
            &[]
        )
        .is_err());
    }
}
