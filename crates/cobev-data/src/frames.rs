//! Frames and conversions, in one place (see `data-specs/frames.md`).
//!
//! * **camera**: pinhole, x right, y down, z forward.
//! * **ego** (the "virtual LiDAR" of DAIR-V2X-I, or the ground frame built from a Rope3D denorm):
//!   z up, and the ground is the plane ego z = 0. The detector works in this frame.
//! * **virtual** (vertical) frame: origin at the camera centre, +y along gravity-down, the minimal
//!   rotation `R_v` away from the camera frame. Height-based lifting works in it.
//!
//! Matrices are homogeneous 4×4 acting on column vectors (`p' = M p`). A [`CameraCalib`] owns K
//! and cam→ego; everything else (ground plane, camera height, sensor2virtual, ego→cam) is
//! derived from those two, exactly as the reference code derives it.

use nalgebra::{Matrix3, Matrix4, Rotation3, Unit, Vector2, Vector3, Vector4};

pub type Mat4 = Matrix4<f64>;
pub type Vec3 = Vector3<f64>;

/// Rotation about x by `a` radians (`[[1,0,0],[0,c,-s],[0,s,c]]`).
pub fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// Rotation about y by `a` radians (`[[c,0,s],[0,1,0],[-s,0,c]]`).
pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// Rotation about z by `a` radians (`[[c,-s,0],[s,c,0],[0,0,1]]`).
pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// The axes of a level camera looking along ego +x, as a cam→ego rotation: camera x (right) is
/// ego −y, camera y (down) is ego −z, camera z (forward) is ego +x.
pub fn level_camera_axes() -> Matrix3<f64> {
    Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
}

/// The cam→ego rotation of a camera turned by `yaw` about ego z, pitched down by `pitch` about
/// the (turned) ego y, and rolled by `roll` about its optical axis (radians):
/// `Rz(yaw)·Ry(pitch)·axes·Rz(roll)`.
pub fn camera_rotation(yaw: f64, pitch: f64, roll: f64) -> Matrix3<f64> {
    rot_z(yaw) * rot_y(pitch) * level_camera_axes() * rot_z(roll)
}

/// Builds `[R | t]` as a 4×4.
pub fn rigid(r: &Matrix3<f64>, t: &Vec3) -> Mat4 {
    let mut m = Mat4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    m
}

pub fn rotation_part(m: &Mat4) -> Matrix3<f64> {
    m.fixed_view::<3, 3>(0, 0).into_owned()
}

pub fn translation_part(m: &Mat4) -> Vec3 {
    m.fixed_view::<3, 1>(0, 3).into_owned()
}

/// Inverse of a rigid transform `[R | t]` (`[Rᵀ | −Rᵀ t]`), exact up to rounding and cheaper and
/// better conditioned than a general inverse.
pub fn rigid_inverse(m: &Mat4) -> Mat4 {
    let rt = rotation_part(m).transpose();
    rigid(&rt, &(-(rt * translation_part(m))))
}

pub fn transform_point(m: &Mat4, p: &Vec3) -> Vec3 {
    (m * Vector4::new(p.x, p.y, p.z, 1.0)).xyz()
}

pub fn transform_vector(m: &Mat4, v: &Vec3) -> Vec3 {
    rotation_part(m) * v
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::PI;
    let mut r = (a + PI).rem_euclid(2.0 * PI) - PI;
    if r <= -PI {
        r += 2.0 * PI;
    }
    r
}

/// The ground plane `a x + b y + c z + d = 0` in camera coordinates, with (a, b, c) the upward
/// normal: Rope3D's `denorm` convention (b < 0 because camera y points down, d > 0 is the camera
/// height when the normal is a unit vector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPlane {
    pub normal: Vec3,
    pub d: f64,
}

impl GroundPlane {
    pub fn from_coeffs(c: [f64; 4]) -> Self {
        GroundPlane {
            normal: Vec3::new(c[0], c[1], c[2]),
            d: c[3],
        }
    }

    pub fn coeffs(&self) -> [f64; 4] {
        [self.normal.x, self.normal.y, self.normal.z, self.d]
    }

    /// The reference's `get_denorm`: the plane ego z = 0 seen from the camera. It maps the ego
    /// points (0,0,0), (0,1,0), (1,1,0) into the camera, takes the downward normal of the
    /// triangle and flips it, so that the normal points up and `d` is the camera height.
    pub fn from_ego2cam(ego2cam: &Mat4) -> Self {
        let p1 = transform_point(ego2cam, &Vec3::zeros());
        let p2 = transform_point(ego2cam, &Vec3::new(0.0, 1.0, 0.0));
        let p3 = transform_point(ego2cam, &Vec3::new(1.0, 1.0, 0.0));
        let n_down = (p2 - p1).cross(&(p3 - p1));
        let d_down = -n_down.dot(&p1);
        GroundPlane {
            normal: -n_down,
            d: -d_down,
        }
    }

    /// Distance of the camera centre from the plane, `|d| / ‖n‖` (the reference height H).
    pub fn camera_height(&self) -> f64 {
        self.d.abs() / self.normal.norm()
    }

    /// Signed distance of a camera-frame point above the plane (positive = above ground).
    pub fn signed_distance(&self, p: &Vec3) -> f64 {
        (self.normal.dot(p) + self.d) / self.normal.norm()
    }

    /// Unit vector pointing down (gravity) in camera coordinates.
    pub fn down(&self) -> Vec3 {
        -self.normal / self.normal.norm()
    }

    /// Angle of the optical axis below the ground plane, degrees (positive = looking down).
    pub fn pitch_down_deg(&self) -> f64 {
        (-self.normal.z / self.normal.norm()).asin().to_degrees()
    }

    /// Tilt of the camera x axis against the ground plane, degrees.
    pub fn roll_deg(&self) -> f64 {
        (self.normal.x / self.normal.norm()).asin().to_degrees()
    }

    /// Rotation camera → virtual frame: the Rodrigues rotation that takes the down direction onto
    /// +y (`get_sensor2virtual`). A perfectly level camera, where the reference divides 0 by 0,
    /// gets the identity; an upside-down one a half turn about x.
    pub fn sensor2virtual_rotation(&self) -> Matrix3<f64> {
        let t = self.down();
        let ey = Vec3::y();
        let axis = t.cross(&ey);
        let cos = t.dot(&ey).clamp(-1.0, 1.0);
        if axis.norm() < 1e-12 {
            return if cos > 0.0 {
                Matrix3::identity()
            } else {
                rot_x(std::f64::consts::PI)
            };
        }
        Rotation3::from_axis_angle(&Unit::new_normalize(axis), cos.acos()).into_inner()
    }

    /// `sensor2virtual` as a 4×4 with zero translation.
    pub fn sensor2virtual(&self) -> Mat4 {
        rigid(&self.sensor2virtual_rotation(), &Vec3::zeros())
    }

    /// Rope3D's ground ("ego") frame as BEVHeight builds it from a denorm: x the horizontal
    /// forward direction, y left, z up, origin at the foot of the camera on the plane. The
    /// rotation is `Rz·Rx·R_v`, mapping a virtual-frame vector v to (v_z, −v_x, −v_y).
    pub fn cam2ego(&self) -> Mat4 {
        let rv = self.sensor2virtual_rotation();
        rigid(
            &(level_camera_axes() * rv),
            &Vec3::new(0.0, 0.0, self.camera_height()),
        )
    }

    /// The rotation the official Rope3D tools use to put a box's local frame on the ground,
    /// `[[1,0,0],[0,−b,c],[0,−c,−b]]` (it ignores a). [`CameraCalib::ground_tilt`] is the exact
    /// version; this one exists for parity with the Rope3D similarity metrics.
    pub fn rope3d_tilt(&self) -> Matrix3<f64> {
        let (b, c) = (self.normal.y, self.normal.z);
        Matrix3::new(1.0, 0.0, 0.0, 0.0, -b, c, 0.0, -c, -b)
    }
}

/// A calibrated camera: intrinsics at the original resolution and the camera→ego transform.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalib {
    pub k: Matrix3<f64>,
    pub cam2ego: Mat4,
    /// Image size (width, height) in pixels.
    pub image_size: (u32, u32),
}

impl CameraCalib {
    /// A camera with intrinsics `k` at `position` (ego frame, m), oriented by
    /// [`camera_rotation`]`(yaw, pitch, roll)` (radians).
    pub fn roadside(
        k: Matrix3<f64>,
        image_size: (u32, u32),
        position: Vec3,
        yaw: f64,
        pitch: f64,
        roll: f64,
    ) -> Self {
        CameraCalib {
            k,
            cam2ego: rigid(&camera_rotation(yaw, pitch, roll), &position),
            image_size,
        }
    }

    /// The DAIR-V2X-I-like camera of the geometry fixtures (`tests/fixtures/reference/geometry/
    /// dair_like`): the intrinsics of a real DAIR-V2X-I camera at 1920×1080, 6.5 m above the
    /// ground, pitched 12.5° down, turned by 2° and rolled by 0.8°. `cobev bench`, the examples
    /// and the tests use it where no calibration file is given.
    pub fn dair_like() -> Self {
        Self::roadside(
            Matrix3::new(
                2181.246, 0.0, 958.213, 0.0, 2176.518, 542.871, 0.0, 0.0, 1.0,
            ),
            (1920, 1080),
            Vec3::new(0.35, -0.2, 6.5),
            2f64.to_radians(),
            12.5f64.to_radians(),
            0.8f64.to_radians(),
        )
    }

    pub fn fx(&self) -> f64 {
        self.k[(0, 0)]
    }
    pub fn fy(&self) -> f64 {
        self.k[(1, 1)]
    }
    pub fn cx(&self) -> f64 {
        self.k[(0, 2)]
    }
    pub fn cy(&self) -> f64 {
        self.k[(1, 2)]
    }

    pub fn ego2cam(&self) -> Mat4 {
        rigid_inverse(&self.cam2ego)
    }

    /// K padded to 4×4 with `[3,3] = 1` (the reference's `intrin_mats`).
    pub fn intrin4(&self) -> Mat4 {
        let mut m = Mat4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.k);
        m
    }

    /// The ground plane (ego z = 0) in camera coordinates.
    pub fn ground(&self) -> GroundPlane {
        GroundPlane::from_ego2cam(&self.ego2cam())
    }

    /// Camera height above the ground plane (the reference height H).
    pub fn height(&self) -> f64 {
        self.ground().camera_height()
    }

    pub fn sensor2virtual(&self) -> Mat4 {
        self.ground().sensor2virtual()
    }

    /// Rotation that maps a box's ground-aligned local frame (KITTI axes: x heading, y down) into
    /// the camera frame: `R_vᵀ`.
    pub fn ground_tilt(&self) -> Matrix3<f64> {
        self.ground().sensor2virtual_rotation().transpose()
    }

    /// Projects a camera-frame point; `None` if it is not in front of the camera.
    pub fn project(&self, p: &Vec3) -> Option<Vector2<f64>> {
        project(&self.k, p)
    }

    pub fn project_ego(&self, p: &Vec3) -> Option<Vector2<f64>> {
        self.project(&transform_point(&self.ego2cam(), p))
    }

    /// Horizontal field of view in degrees.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * (self.image_size.0 as f64 / (2.0 * self.fx()))
            .atan()
            .to_degrees()
    }
}

/// Pinhole projection with K; `None` for points with z ≤ 1e-6.
pub fn project(k: &Matrix3<f64>, p: &Vec3) -> Option<Vector2<f64>> {
    if p.z <= 1e-6 {
        return None;
    }
    let q = k * p;
    Some(Vector2::new(q.x / q.z, q.y / q.z))
}

/// A 3D box in the ego frame: geometric centre, length `l` along the heading, width `w`, height
/// `h`, and yaw = heading angle about +z measured from +x (DAIR-V2X-I's `rotation`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoBox {
    pub center: Vec3,
    pub l: f64,
    pub w: f64,
    pub h: f64,
    pub yaw: f64,
}

/// A KITTI-style 3D box in the camera frame: bottom centre, dimensions h w l, and `ry`, the
/// rotation about the vertical axis with heading `(cos ry, 0, −sin ry)` in the box's
/// ground-aligned frame (see [`CameraCalib::ground_tilt`]; for a level camera that frame is the
/// camera frame itself, as in KITTI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamBox {
    pub bottom: Vec3,
    pub h: f64,
    pub w: f64,
    pub l: f64,
    pub ry: f64,
}

/// Corner order used everywhere: bottom face 0..3, then the top face 4..7 in the same order;
/// 0 = front-left, 1 = front-right, 2 = rear-right, 3 = rear-left ("front" = heading).
const CORNER_SIGNS: [(f64, f64); 4] = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)];

impl EgoBox {
    pub fn heading(&self) -> Vec3 {
        Vec3::new(self.yaw.cos(), self.yaw.sin(), 0.0)
    }

    pub fn bottom_center(&self) -> Vec3 {
        self.center - Vec3::new(0.0, 0.0, self.h / 2.0)
    }

    /// The 8 corners in the ego frame (order: see [`CORNER_SIGNS`] docs in this module).
    pub fn corners(&self) -> [Vec3; 8] {
        let r = rot_z(self.yaw);
        let mut out = [Vec3::zeros(); 8];
        for (face, dz) in [(0, -0.5), (1, 0.5)] {
            for (i, (sx, sy)) in CORNER_SIGNS.iter().enumerate() {
                let local = Vec3::new(sx * self.l / 2.0, sy * self.w / 2.0, dz * self.h);
                out[face * 4 + i] = self.center + r * local;
            }
        }
        out
    }

    /// The box in camera coordinates, with `ry` measured in the camera's ground-aligned frame:
    /// the exact inverse of [`CamBox::to_ego`].
    pub fn to_cam(&self, calib: &CameraCalib) -> CamBox {
        let ego2cam = calib.ego2cam();
        let bottom = transform_point(&ego2cam, &self.bottom_center());
        let heading_cam = transform_vector(&ego2cam, &self.heading());
        let v = calib.ground().sensor2virtual_rotation() * heading_cam;
        CamBox {
            bottom,
            h: self.h,
            w: self.w,
            l: self.l,
            ry: (-v.z).atan2(v.x),
        }
    }
}

impl CamBox {
    /// Heading in camera coordinates for a given local→camera tilt.
    pub fn heading(&self, tilt: &Matrix3<f64>) -> Vec3 {
        tilt * Vec3::new(self.ry.cos(), 0.0, -self.ry.sin())
    }

    /// The 8 corners in camera coordinates: local corners (x along the heading, y down, z across)
    /// rotated by `R_y(ry)`, tilted by `tilt` and shifted to the bottom centre. Pass the identity
    /// for KITTI's convention, [`CameraCalib::ground_tilt`] for the exact ground-aligned one, or
    /// [`GroundPlane::rope3d_tilt`] for the Rope3D tools'. Same corner order as [`EgoBox::corners`].
    pub fn corners(&self, tilt: &Matrix3<f64>) -> [Vec3; 8] {
        let r = tilt * rot_y(self.ry);
        let mut out = [Vec3::zeros(); 8];
        for (face, dy) in [(0, 0.0), (1, -1.0)] {
            for (i, (sx, sy)) in CORNER_SIGNS.iter().enumerate() {
                // The ego box's "left" (up × heading) is +z of the KITTI local frame
                // (x heading, y down, z = heading × down).
                let local = Vec3::new(sx * self.l / 2.0, dy * self.h, sy * self.w / 2.0);
                out[face * 4 + i] = self.bottom + r * local;
            }
        }
        out
    }

    /// The box in the ego frame; `ry` is read in the camera's ground-aligned frame.
    pub fn to_ego(&self, calib: &CameraCalib) -> EgoBox {
        let bottom = transform_point(&calib.cam2ego, &self.bottom);
        let heading = transform_vector(&calib.cam2ego, &self.heading(&calib.ground_tilt()));
        EgoBox {
            center: bottom + Vec3::new(0.0, 0.0, self.h / 2.0),
            l: self.l,
            w: self.w,
            h: self.h,
            yaw: heading.y.atan2(heading.x),
        }
    }

    /// KITTI observation angle `ry − atan2(x, z)` of the bottom centre, wrapped to (−π, π].
    pub fn alpha(&self) -> f64 {
        wrap_angle(self.ry - self.bottom.x.atan2(self.bottom.z))
    }
}

/// `ry` of the BEVHeight/CoBEV DAIR-V2X-I KITTI converter: `−π/2 − rotation`, whatever the
/// camera's pose (it ignores the camera yaw relative to the virtual LiDAR's x axis).
pub fn ry_bevheight_dair(yaw: f64) -> f64 {
    -std::f64::consts::FRAC_PI_2 - yaw
}

/// Ego yaw that BEVHeight's `gen_info_rope3d` assigns to a Rope3D label: `π/2 − ry`.
pub fn yaw_bevheight_rope3d(ry: f64) -> f64 {
    std::f64::consts::FRAC_PI_2 - ry
}

/// Axis-aligned 2D extent (x1, y1, x2, y2) of projected points.
pub fn bbox_of(points: &[Vector2<f64>]) -> Option<[f64; 4]> {
    let first = points.first()?;
    let mut b = [first.x, first.y, first.x, first.y];
    for p in &points[1..] {
        b[0] = b[0].min(p.x);
        b[1] = b[1].min(p.y);
        b[2] = b[2].max(p.x);
        b[3] = b[3].max(p.y);
    }
    Some(b)
}

/// Intersects a 2D box with the image `[0, w] × [0, h]`.
pub fn clip_bbox(b: [f64; 4], w: f64, h: f64) -> [f64; 4] {
    [
        b[0].clamp(0.0, w),
        b[1].clamp(0.0, h),
        b[2].clamp(0.0, w),
        b[3].clamp(0.0, h),
    ]
}

/// The 12 edges of a box as corner index pairs (bottom face, top face, verticals).
pub const BOX_EDGES: [(usize, usize); 12] = [
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

/// Where a camera-frame box lands in an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageExtent {
    /// Unclipped 2D extent of the visible part of the box (after near-plane clipping).
    pub full: [f64; 4],
    /// `full` clipped to the image.
    pub clipped: [f64; 4],
    /// Fraction of the projected extent's area outside the image, in [0, 1]; 1 when the box is
    /// entirely behind the camera or off-image.
    pub truncation: f64,
    /// Whether part of the box lies behind the near plane (z < `NEAR_PLANE`).
    pub near_clipped: bool,
}

/// Points closer than this (metres, camera z) are cut off before projection.
pub const NEAR_PLANE: f64 = 0.1;

/// Projects camera-frame box corners: edges crossing the near plane are clipped so a box that is
/// partly behind the camera still gets a finite extent. `None` if nothing is in front of it.
pub fn image_extent(
    k: &Matrix3<f64>,
    corners: &[Vec3; 8],
    image_wh: (u32, u32),
) -> Option<ImageExtent> {
    let mut pts: Vec<Vec3> = corners
        .iter()
        .filter(|p| p.z >= NEAR_PLANE)
        .copied()
        .collect();
    let near_clipped = pts.len() < 8;
    if near_clipped {
        for &(a, b) in &BOX_EDGES {
            let (pa, pb) = (corners[a], corners[b]);
            if (pa.z - NEAR_PLANE) * (pb.z - NEAR_PLANE) < 0.0 {
                let t = (NEAR_PLANE - pa.z) / (pb.z - pa.z);
                pts.push(pa + (pb - pa) * t);
            }
        }
    }
    let proj: Vec<Vector2<f64>> = pts.iter().filter_map(|p| project(k, p)).collect();
    let full = bbox_of(&proj)?;
    let (w, h) = (image_wh.0 as f64, image_wh.1 as f64);
    let clipped = clip_bbox(full, w, h);
    let area = |b: [f64; 4]| (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
    let full_area = area(full);
    let truncation = if full_area <= 0.0 {
        1.0
    } else {
        (1.0 - area(clipped) / full_area).clamp(0.0, 1.0)
    };
    Some(ImageExtent {
        full,
        clipped,
        truncation,
        near_clipped,
    })
}

/// One LiDAR point in the frame of its cloud: x, y, z, intensity.
pub type Point = [f32; 4];

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn ground_of_dair_like_camera() {
        let c = CameraCalib::dair_like();
        let g = c.ground();
        assert!((g.camera_height() - 6.5).abs() < 1e-12);
        assert!((g.normal.norm() - 1.0).abs() < 1e-12);
        assert!(g.normal.y < 0.0);
        // A point on ego z = 0 is on the plane; the camera centre is 6.5 m above it.
        let p = transform_point(&c.ego2cam(), &Vec3::new(20.0, 3.0, 0.0));
        assert!(g.signed_distance(&p).abs() < 1e-9);
        assert!((g.signed_distance(&Vec3::zeros()) - 6.5).abs() < 1e-9);
        assert!((g.pitch_down_deg() - 12.5).abs() < 0.1);
    }

    #[test]
    fn sensor2virtual_maps_down_to_y() {
        let g = CameraCalib::dair_like().ground();
        let rv = g.sensor2virtual_rotation();
        assert!((rv * g.down() - Vec3::y()).norm() < 1e-12);
        let level = GroundPlane::from_coeffs([0.0, -1.0, 0.0, 5.0]);
        assert_eq!(level.sensor2virtual_rotation(), Matrix3::identity());
    }

    #[test]
    fn rope3d_ground_frame_matches_reference() {
        // datasets.md §2.1: derived values for the demo denorm.
        let g = GroundPlane::from_coeffs([-0.01091203, -0.9771157, -0.2124285, 7.0043797493]);
        let m = g.cam2ego();
        let expect_r = [
            [-0.001172, -0.212428, 0.977176],
            [-0.999940, 0.010912, 0.001172],
            [-0.010912, -0.977116, -0.212428],
        ];
        for (r, row) in expect_r.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                assert!(
                    (m[(r, c)] - v).abs() < 2e-6,
                    "r{r}c{c}: {} vs {v}",
                    m[(r, c)]
                );
            }
        }
        assert!((m[(2, 3)] - 7.00438).abs() < 1e-5);
        let calib = CameraCalib {
            k: Matrix3::identity(),
            cam2ego: m,
            image_size: (1920, 1080),
        };
        // The ground plane recomputed from the frame is the file's plane.
        let back = calib.ground();
        // (The file's normal is unit only to 7 digits; the rebuilt plane is exactly unit.)
        assert!((back.normal - g.normal / g.normal.norm()).norm() < 1e-12);
        assert!((back.d - g.camera_height()).abs() < 1e-9);
        // The car of the example row maps to an ego bottom centre of (22.952, −0.992, 0.072).
        let b = transform_point(&m, &Vec3::new(1.04055703866, 1.88766092789, 23.8994780405));
        assert!((b - Vec3::new(22.952, -0.992, 0.072)).norm() < 2e-3, "{b}");
    }

    #[test]
    fn box_round_trip_and_corners_agree() {
        let c = CameraCalib::dair_like();
        let b = EgoBox {
            center: Vec3::new(30.0, -4.0, 0.8),
            l: 4.5,
            w: 1.9,
            h: 1.6,
            yaw: 0.7,
        };
        let cam = b.to_cam(&c);
        let back = cam.to_ego(&c);
        assert!((back.center - b.center).norm() < 1e-9);
        assert!((wrap_angle(back.yaw - b.yaw)).abs() < 1e-12);
        let ego_corners = b.corners();
        let cam_corners = cam.corners(&c.ground_tilt());
        for (e, k) in ego_corners.iter().zip(cam_corners.iter()) {
            let k_ego = transform_point(&c.cam2ego, k);
            assert!((k_ego - e).norm() < 1e-9, "{e} vs {k_ego}");
        }
    }

    #[test]
    fn ry_and_yaw_for_a_level_camera_looking_along_x() {
        // Camera at 5 m looking along ego +x, level: camera z = ego x, camera x = −ego y.
        let c = CameraCalib::roadside(
            Matrix3::identity(),
            (100, 100),
            Vec3::new(0.0, 0.0, 5.0),
            0.0,
            0.0,
            0.0,
        );
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.0, PI] {
            let b = EgoBox {
                center: Vec3::new(10.0, 1.0, 1.0),
                l: 4.0,
                w: 2.0,
                h: 2.0,
                yaw,
            };
            let cam = b.to_cam(&c);
            // Here the geometric convention coincides with BEVHeight's formula.
            assert!(wrap_angle(cam.ry - ry_bevheight_dair(yaw)).abs() < 1e-12);
        }
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -PI, -3.0, 0.0, 3.0, PI, 7.0] {
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((w - a) / (2.0 * PI)).round() * 2.0 * PI - (w - a) < 1e-12);
        }
        assert_eq!(wrap_angle(-PI), PI);
    }

    #[test]
    fn extent_and_truncation() {
        let c = CameraCalib::dair_like();
        let inside = EgoBox {
            center: Vec3::new(40.0, 0.0, 0.8),
            l: 4.0,
            w: 2.0,
            h: 1.6,
            yaw: 0.0,
        };
        let e = image_extent(
            &c.k,
            &inside.to_cam(&c).corners(&c.ground_tilt()),
            c.image_size,
        )
        .unwrap();
        assert_eq!(e.truncation, 0.0);
        assert!(!e.near_clipped);
        let edge = EgoBox {
            center: Vec3::new(20.0, -9.0, 0.8),
            ..inside
        };
        let e = image_extent(
            &c.k,
            &edge.to_cam(&c).corners(&c.ground_tilt()),
            c.image_size,
        )
        .unwrap();
        assert!(e.truncation > 0.0 && e.truncation < 1.0, "{e:?}");
        let behind = EgoBox {
            center: Vec3::new(-20.0, 0.0, 0.8),
            ..inside
        };
        assert!(image_extent(
            &c.k,
            &behind.to_cam(&c).corners(&c.ground_tilt()),
            c.image_size
        )
        .is_none());
    }
}
