//! The geometry of the camera-aware hybrid lifting (paper §III-B, Fig. "lifting"): where every
//! frustum point of one camera lands in the ego frame.
//!
//! * **Depth-based** (paper Eq. `depth_transform`): `P = R·K⁻¹·[u′d, v′d, d]ᵀ + t`, with
//!   `(u′, v′) = ida⁻¹(u, v)` the pixel in the original image, then `bda` applied.
//! * **Height-based** (Eqs. `height_transform_1..3`): the ray `K⁻¹[u′, v′, 1]ᵀ` is turned into the
//!   vertical (virtual) frame, where its y component `y_ver` is how far it drops per unit of
//!   camera depth; scaling it by `(H − h)/y_ver` (similar triangles) puts it `H − h` below the
//!   camera, i.e. at height `h` above the ego ground plane z = 0; then back to ego and `bda`.
//!
//! These are pure functions of the calibration, the ida and the bda (frame conventions from
//! `cobev_data::frames`, never redefined here). A [`LiftingTransform`] holds the combined
//! matrices of one camera; the voxel assignment built from it is what gets cached
//! (`partial_pillar_pooling`), so a camera's geometry is computed once.
//!
//! The order of operations is the reference's (`get_geometry_depth`, `get_geometry_height`,
//! `height2localtion`; frames: `data-specs/frames.md`). All arithmetic is f64.
//!
//! Rays that never meet the plane at height h (at or above the horizon for h < H) give a
//! negative or infinite scale. The reference has no guard and keeps those points (they land
//! behind the camera or very far away, nearly always outside the grid); under the paper
//! convention they are dropped (returned as NaN), since the similar-triangle construction
//! does not exist for them.

use cobev_data::frames::{rigid_inverse, rotation_part, CameraCalib, Mat4, Vec3};
use nalgebra::{Matrix2, Matrix3, Vector2};
use rayon::prelude::*;

use crate::lifting::frustum::Frustum;
use crate::vocabulary::Convention;

/// A camera as the lifting sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct LiftingCamera {
    /// Intrinsics at the original resolution (not scaled by the ida) and cam→ego.
    pub calib: CameraCalib,
    /// Image-data augmentation: original-image pixels → network-input pixels
    /// (`[[A, 0, b], [0 0 1 0], [0 0 0 1]]`, see `cobev_data::augmentation::augment::IdaParams::matrix`).
    pub ida: Mat4,
    /// BEV augmentation applied to the lifted points (`cobev_data::augmentation::augment::BdaParams::matrix`).
    pub bda: Mat4,
}

/// Why a camera cannot be lifted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("{what} is not finite")]
    NonFinite { what: &'static str },
    #[error("intrinsics (fx = {fx}, fy = {fy}): {reason}")]
    Intrinsics { fx: f64, fy: f64, reason: String },
    #[error("cam2ego: rotation part is not orthonormal (‖RᵀR − I‖ = {err:.2e}) or bottom row is not (0, 0, 0, 1)")]
    Extrinsics { err: f64 },
    #[error("ida must be [[A, 0, b], [0 0 1 0], [0 0 0 1]] with invertible A ({reason})")]
    Ida { reason: String },
    #[error("bda must be a linear map with bottom row (0, 0, 0, 1) and invertible 3×3 part")]
    Bda,
    #[error("the camera is {height} m above the ground plane; it must be above it (> 1 mm)")]
    CameraHeight { height: f64 },
}

impl From<GeometryError> for candle_core::Error {
    fn from(e: GeometryError) -> Self {
        candle_core::Error::Msg(e.to_string())
    }
}

fn all_finite<const R: usize, const C: usize>(
    m: &nalgebra::SMatrix<f64, R, C>,
    what: &'static str,
) -> Result<(), GeometryError> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(GeometryError::NonFinite { what })
    }
}

impl LiftingCamera {
    /// Validates the matrices (finite, K a pinhole, cam→ego rigid, ida of the reference's form,
    /// bda linear, camera above the ground).
    pub fn new(calib: CameraCalib, ida: Mat4, bda: Mat4) -> Result<Self, GeometryError> {
        all_finite(&calib.k, "K")?;
        all_finite(&calib.cam2ego, "cam2ego")?;
        all_finite(&ida, "ida")?;
        all_finite(&bda, "bda")?;
        let k = &calib.k;
        let intrinsics = |reason: String| GeometryError::Intrinsics {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            reason,
        };
        if k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
            return Err(intrinsics("the bottom row of K must be (0, 0, 1)".into()));
        }
        // The readers' policy (plausible focal lengths, well-conditioned K), so that everything
        // LiftingTransform inverts is invertible: fx = fy = 1e-300 passes `> 0` but not this.
        cobev_data::policy::check_intrinsics(k, None).map_err(intrinsics)?;
        let r = rotation_part(&calib.cam2ego);
        let err = (r.transpose() * r - Matrix3::identity()).norm();
        let bottom = calib.cam2ego.fixed_view::<1, 4>(3, 0).into_owned();
        if err > 1e-6 || bottom != nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0) {
            return Err(GeometryError::Extrinsics { err });
        }
        let ida_ok = [
            (0, 2),
            (1, 2),
            (2, 0),
            (2, 1),
            (2, 3),
            (3, 0),
            (3, 1),
            (3, 2),
        ]
        .iter()
        .all(|&(i, j)| ida[(i, j)] == 0.0)
            && ida[(2, 2)] == 1.0
            && ida[(3, 3)] == 1.0;
        if !ida_ok {
            return Err(GeometryError::Ida {
                reason: "wrong structure".into(),
            });
        }
        let a = Matrix2::new(ida[(0, 0)], ida[(0, 1)], ida[(1, 0)], ida[(1, 1)]);
        if a.determinant().abs() < 1e-12 || a.try_inverse().is_none() {
            return Err(GeometryError::Ida {
                reason: format!("det A = {}", a.determinant()),
            });
        }
        let bda_ok = bda.fixed_view::<1, 4>(3, 0).into_owned()
            == nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)
            && rotation_part(&bda).determinant().abs() > 1e-12;
        if !bda_ok {
            return Err(GeometryError::Bda);
        }
        // Signed: a camera below the plane has d < 0 (the reference's |d| would hide it).
        let ground = calib.ground();
        let height = ground.d / ground.normal.norm();
        if !(height > 1e-3 && height.is_finite()) {
            return Err(GeometryError::CameraHeight { height });
        }
        Ok(LiftingCamera { calib, ida, bda })
    }

    /// The 27-d camera vector fed to the camera-aware MLPs of the depth/height/context branches
    /// (the reference's `mlp_input`, before its BatchNorm1d):
    /// `[fx, fy, cx, cy, ida00, ida01, ida03, ida10, ida11, ida13, bda00, bda01, bda10, bda11,
    /// bda22]` then cam→ego rows 0..3 (`r00 r01 r02 t0 r10 … t2`). K is the raw one.
    pub fn camera_vector(&self) -> [f64; 27] {
        let (k, ida, bda, e) = (&self.calib.k, &self.ida, &self.bda, &self.calib.cam2ego);
        let mut v = [0.0; 27];
        let head = [
            k[(0, 0)],
            k[(1, 1)],
            k[(0, 2)],
            k[(1, 2)],
            ida[(0, 0)],
            ida[(0, 1)],
            ida[(0, 3)],
            ida[(1, 0)],
            ida[(1, 1)],
            ida[(1, 3)],
            bda[(0, 0)],
            bda[(0, 1)],
            bda[(1, 0)],
            bda[(1, 1)],
            bda[(2, 2)],
        ];
        v[..15].copy_from_slice(&head);
        for r in 0..3 {
            for c in 0..4 {
                v[15 + 4 * r + c] = e[(r, c)];
            }
        }
        v
    }
}

/// The combined matrices of one camera: everything the per-point formulas need.
#[derive(Debug, Clone, PartialEq)]
pub struct LiftingTransform {
    /// ida⁻¹ on pixels: (u′, v′) = A⁻¹ ((u, v) − b).
    ida_inv: Matrix2<f64>,
    ida_b: Vector2<f64>,
    /// Depth branch: p = depth_m · (u′d, v′d, d) + depth_t, depth_m = bda·R·K⁻¹.
    depth_m: Matrix3<f64>,
    /// bda·t (both branches).
    t: Vec3,
    /// Height branch: virtual-frame ray r = ray_m · (u′, v′, 1), ray_m = R_v·K⁻¹.
    ray_m: Matrix3<f64>,
    /// Height branch: p = height_m · p_virtual + t, height_m = bda·R·R_vᵀ.
    height_m: Matrix3<f64>,
    /// Camera height H above the ego ground plane.
    cam_height: f64,
    convention: Convention,
}

impl LiftingTransform {
    /// The transform of a camera. A [`LiftingCamera`] built by [`LiftingCamera::new`] always has
    /// one; one assembled field by field with a singular K or ida gets a transform whose every
    /// point is NaN (dropped by the pooling), never a panic. Use [`Self::try_new`] to get the
    /// reason instead.
    pub fn new(cam: &LiftingCamera, convention: Convention) -> Self {
        Self::try_new(cam, convention).unwrap_or_else(|_| {
            let nan3 = Matrix3::from_element(f64::NAN);
            LiftingTransform {
                ida_inv: Matrix2::from_element(f64::NAN),
                ida_b: Vector2::from_element(f64::NAN),
                depth_m: nan3,
                t: Vec3::from_element(f64::NAN),
                ray_m: nan3,
                height_m: nan3,
                cam_height: f64::NAN,
                convention,
            }
        })
    }

    /// The transform of a camera, or why its K or ida cannot be inverted.
    pub fn try_new(cam: &LiftingCamera, convention: Convention) -> Result<Self, GeometryError> {
        let ida = &cam.ida;
        let a = Matrix2::new(ida[(0, 0)], ida[(0, 1)], ida[(1, 0)], ida[(1, 1)]);
        let ida_inv = a.try_inverse().ok_or_else(|| GeometryError::Ida {
            reason: format!("A is not invertible (det A = {})", a.determinant()),
        })?;
        let ground = cam.calib.ground();
        let rv = ground.sensor2virtual_rotation();
        let k = &cam.calib.k;
        let k_inv = k.try_inverse().ok_or_else(|| GeometryError::Intrinsics {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            reason: "K is not invertible".into(),
        })?;
        let ego = cam.bda * cam.calib.cam2ego;
        let r = rotation_part(&ego);
        Ok(LiftingTransform {
            ida_inv,
            ida_b: Vector2::new(ida[(0, 3)], ida[(1, 3)]),
            depth_m: r * k_inv,
            t: ego.fixed_view::<3, 1>(0, 3).into_owned(),
            ray_m: rv * k_inv,
            height_m: r * rv.transpose(),
            cam_height: ground.camera_height(),
            convention,
        })
    }

    /// Camera height H (m) above the ego z = 0 plane.
    pub fn camera_height(&self) -> f64 {
        self.cam_height
    }

    /// The original-image pixel of augmented-image pixel (u, v).
    pub fn undo_ida(&self, u: f64, v: f64) -> Vector2<f64> {
        self.ida_inv * (Vector2::new(u, v) - self.ida_b)
    }

    /// The depth-lifted ego point of pixel (u, v) (augmented image) at depth d.
    pub fn depth_point(&self, u: f64, v: f64, d: f64) -> Vec3 {
        let p = self.undo_ida(u, v);
        self.depth_m * Vec3::new(p.x * d, p.y * d, d) + self.t
    }

    /// The virtual-frame ray of pixel (u, v) at unit camera depth; its y component is `y_ver`
    /// (≤ 0: at or above the horizon). The fixtures' `height_ray_y_at_depth10` is 10× this y.
    pub fn virtual_ray(&self, u: f64, v: f64) -> Vec3 {
        let p = self.undo_ida(u, v);
        self.ray_m * Vec3::new(p.x, p.y, 1.0)
    }

    /// The height-lifted ego point of pixel (u, v) for bin height h (m above the ground plane).
    /// NaN under the paper convention when the ray does not meet that plane in front of the
    /// camera (see the module docs).
    pub fn height_point(&self, u: f64, v: f64, h: f64) -> Vec3 {
        let r = self.virtual_ray(u, v);
        let s = (self.cam_height - h) / r.y;
        if self.convention == Convention::Paper && !(s > 0.0 && s.is_finite()) {
            return Vec3::repeat(f64::NAN);
        }
        self.height_m * (r * s) + self.t
    }
}

/// Ego points of the whole depth frustum, in the reference's flatten order
/// `[bin][row][column]` (`(bin · fH + m) · fW + k`).
pub fn lift_depth(frustum: &Frustum, tf: &LiftingTransform) -> Vec<Vec3> {
    lift(frustum, &frustum.depth, |u, v, d| tf.depth_point(u, v, d))
}

/// Ego points of the whole height frustum, same order as [`lift_depth`]; NaN for dropped rays.
pub fn lift_height(frustum: &Frustum, tf: &LiftingTransform) -> Vec<Vec3> {
    lift(frustum, &frustum.height, |u, v, h| tf.height_point(u, v, h))
}

fn lift(frustum: &Frustum, bins: &[f64], f: impl Fn(f64, f64, f64) -> Vec3 + Sync) -> Vec<Vec3> {
    let per_bin = frustum.pixels();
    let mut out = vec![Vec3::zeros(); bins.len() * per_bin];
    out.par_chunks_mut(per_bin)
        .zip(bins.par_iter())
        .for_each(|(chunk, &bin)| {
            for (m, &v) in frustum.v.iter().enumerate() {
                for (k, &u) in frustum.u.iter().enumerate() {
                    chunk[m * frustum.u.len() + k] = f(u, v, bin);
                }
            }
        });
    out
}

/// The DAIR-V2X-I camera of a `virtuallidar_to_camera` calibration: cam→ego is its inverse.
pub fn dair_calib(
    virtuallidar_to_camera: &Mat4,
    k: Matrix3<f64>,
    image_size: (u32, u32),
) -> CameraCalib {
    CameraCalib {
        k,
        cam2ego: rigid_inverse(virtuallidar_to_camera),
        image_size,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lifting::frustum::FrustumConfig;
    use cobev_data::frames::{project, rigid, rot_z, transform_point};

    /// A camera unlike the fixtures: 4.2 m high, pitched 20° down, yawed and rolled.
    fn odd_camera() -> CameraCalib {
        CameraCalib::roadside(
            Matrix3::new(1500.0, 0.0, 970.0, 0.0, 1490.0, 530.0, 0.0, 0.0, 1.0),
            (1920, 1080),
            Vec3::new(1.0, 2.0, 4.2),
            -0.4,
            20f64.to_radians(),
            -3f64.to_radians(),
        )
    }

    fn ida_rot() -> Mat4 {
        // resize 0.7, crop offset, 5° rotation: a general 2D affine.
        let (s, c) = 5f64.to_radians().sin_cos();
        let a = Matrix2::new(c, s, -s, c) * 0.7;
        let mut m = Mat4::identity();
        m[(0, 0)] = a[(0, 0)];
        m[(0, 1)] = a[(0, 1)];
        m[(1, 0)] = a[(1, 0)];
        m[(1, 1)] = a[(1, 1)];
        m[(0, 3)] = -12.0;
        m[(1, 3)] = 7.5;
        m
    }

    fn bda_general() -> Mat4 {
        let lin = Matrix3::from_diagonal(&Vec3::new(1.0, -1.0, 1.0)) * rot_z(0.2) * 1.05;
        rigid(&lin, &Vec3::zeros())
    }

    /// Invariant of the depth branch on an arbitrary camera: undoing bda and going back to the
    /// camera, the point projects onto the original pixel at camera depth d.
    #[test]
    fn depth_points_reproject_to_their_pixel_at_their_depth() {
        let calib = odd_camera();
        let cam = LiftingCamera::new(calib.clone(), ida_rot(), bda_general()).unwrap();
        let tf = LiftingTransform::new(&cam, Convention::Paper);
        let bda_inv = cam.bda.try_inverse().unwrap();
        for &(u, v, d) in &[
            (0.0, 0.0, 2.0),
            (700.3, 400.2, 33.0),
            (1535.0, 863.0, 104.4),
        ] {
            let p = tf.depth_point(u, v, d);
            let cam_p = transform_point(&calib.ego2cam(), &transform_point(&bda_inv, &p));
            assert!((cam_p.z - d).abs() < 1e-9, "depth {} vs {d}", cam_p.z);
            let px = project(&calib.k, &cam_p).unwrap();
            let orig = tf.undo_ida(u, v);
            assert!((px - orig).norm() < 1e-8);
            // And the ida maps that original pixel back to (u, v).
            let a = cam.ida.fixed_view::<2, 2>(0, 0) * orig
                + Vector2::new(cam.ida[(0, 3)], cam.ida[(1, 3)]);
            assert!((a - Vector2::new(u, v)).norm() < 1e-9);
        }
    }

    /// Invariant of the height branch: the point lies at its bin height above the ground plane
    /// (ego z before bda) and projects onto its pixel.
    #[test]
    fn height_points_lie_at_their_height_and_reproject() {
        let calib = odd_camera();
        let cam = LiftingCamera::new(calib.clone(), ida_rot(), bda_general()).unwrap();
        let tf = LiftingTransform::new(&cam, Convention::Paper);
        let bda_inv = cam.bda.try_inverse().unwrap();
        let ground = calib.ground();
        let mut checked = 0;
        for &(u, v) in &[
            (10.0, 863.0),
            (768.0, 432.0),
            (1500.0, 700.0),
            (300.0, 300.0),
        ] {
            for &h in &[-2.0, -0.3, 0.0, 1.7] {
                let p = tf.height_point(u, v, h);
                if p.x.is_nan() {
                    assert!(tf.virtual_ray(u, v).y <= 0.0 || h >= tf.camera_height());
                    continue;
                }
                let ego = transform_point(&bda_inv, &p);
                assert!((ego.z - h).abs() < 1e-9, "z {} vs {h}", ego.z);
                let cam_p = transform_point(&calib.ego2cam(), &ego);
                assert!((ground.signed_distance(&cam_p) - h).abs() < 1e-9);
                let px = project(&calib.k, &cam_p).unwrap();
                assert!((px - tf.undo_ida(u, v)).norm() < 1e-7);
                checked += 1;
            }
        }
        assert!(checked >= 12);
    }

    #[test]
    fn paper_drops_rays_above_the_horizon_reference_keeps_them() {
        let calib = odd_camera();
        let cam = LiftingCamera::new(calib, Mat4::identity(), Mat4::identity()).unwrap();
        let paper = LiftingTransform::new(&cam, Convention::Paper);
        let refr = LiftingTransform::new(&cam, Convention::Reference);
        // Top rows of a 20°-pitched camera with fy 1490 see the sky only above v ≈ 530 − 1490·tan 20°.
        let v_sky = 530.0 - 1490.0 * 20f64.to_radians().tan() - 20.0;
        assert!(paper.virtual_ray(960.0, v_sky).y < 0.0);
        assert!(paper.height_point(960.0, v_sky, -1.0).x.is_nan());
        assert!(refr.height_point(960.0, v_sky, -1.0).x.is_finite());
    }

    #[test]
    fn camera_vector_layout() {
        let calib = odd_camera();
        let cam = LiftingCamera::new(calib.clone(), ida_rot(), bda_general()).unwrap();
        let v = cam.camera_vector();
        assert_eq!(v[0], 1500.0);
        assert_eq!(v[3], 530.0);
        assert_eq!(v[6], -12.0);
        assert_eq!(v[9], 7.5);
        assert_eq!(v[14], cam.bda[(2, 2)]);
        assert_eq!(v[15 + 3], calib.cam2ego[(0, 3)]);
        assert_eq!(v[26], calib.cam2ego[(2, 3)]);
    }

    #[test]
    fn invalid_cameras_are_rejected() {
        let calib = odd_camera();
        let mut bad = calib.clone();
        bad.k[(0, 0)] = f64::NAN;
        assert!(matches!(
            LiftingCamera::new(bad, Mat4::identity(), Mat4::identity()),
            Err(GeometryError::NonFinite { .. })
        ));
        let mut bad = calib.clone();
        bad.cam2ego[(0, 0)] *= 1.1;
        assert!(LiftingCamera::new(bad, Mat4::identity(), Mat4::identity()).is_err());
        let mut ida = Mat4::identity();
        ida[(0, 2)] = 1.0;
        assert!(LiftingCamera::new(calib.clone(), ida, Mat4::identity()).is_err());
        let mut below = calib.clone();
        below.cam2ego[(2, 3)] = 0.0;
        assert!(matches!(
            LiftingCamera::new(below, Mat4::identity(), Mat4::identity()),
            Err(GeometryError::CameraHeight { .. })
        ));
    }

    /// Issue 12: fx = fy = 1e-300 is positive but K is numerically singular (det underflows to
    /// 0); it used to pass the check and panic in `try_inverse().expect(..)`.
    #[test]
    fn ill_conditioned_intrinsics_are_an_error_not_a_panic() {
        let mut bad = odd_camera();
        bad.k[(0, 0)] = 1e-300;
        bad.k[(1, 1)] = 1e-300;
        let e = LiftingCamera::new(bad.clone(), Mat4::identity(), Mat4::identity()).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, GeometryError::Intrinsics { .. }), "{msg}");
        assert!(
            msg.contains("fx = 1e-300") && msg.contains("1..=1000000"),
            "{msg}"
        );
        // A camera assembled field by field, bypassing the check: no panic, no finite point.
        let cam = LiftingCamera {
            calib: bad,
            ida: Mat4::identity(),
            bda: Mat4::identity(),
        };
        assert!(LiftingTransform::try_new(&cam, Convention::Paper).is_err());
        let tf = LiftingTransform::new(&cam, Convention::Paper);
        assert!(!tf
            .depth_point(10.0, 10.0, 5.0)
            .iter()
            .any(|v| v.is_finite()));
    }

    #[test]
    fn frustum_lifting_order_is_bin_row_column() {
        let cfg = FrustumConfig {
            final_dim: [64, 96],
            ..Default::default()
        };
        let f = Frustum::new(&cfg, Convention::Paper).unwrap();
        let cam = LiftingCamera::new(odd_camera(), Mat4::identity(), Mat4::identity()).unwrap();
        let tf = LiftingTransform::new(&cam, Convention::Paper);
        let pts = lift_depth(&f, &tf);
        assert_eq!(pts.len(), f.depth.len() * f.pixels());
        let (i, m, k) = (7, 3, 5);
        let got = pts[(i * f.feat_h() + m) * f.feat_w() + k];
        assert_eq!(got, tf.depth_point(f.u[k], f.v[m], f.depth[i]));
    }
}
