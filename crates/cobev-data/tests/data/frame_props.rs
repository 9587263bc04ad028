//! Property tests of the frame conventions on random cameras and boxes: camera↔ego maps are
//! inverse, `EgoBox::to_cam` and `CamBox::to_ego` are inverse, corners agree between the two
//! box types, ground planes rebuild, and BEVHeight's DAIR ry formula is the geometric ry for a
//! level camera looking along ego +x.

use cobev_data::formats::dair::{objects_to_kitti, DairObject, KittiConversion, RyConvention};
use cobev_data::frames::{
    camera_rotation, level_camera_axes, rigid, rot_x, rot_z, ry_bevheight_dair, transform_point,
    wrap_angle, CamBox, CameraCalib, EgoBox, GroundPlane, Vec3,
};
use nalgebra::Matrix3;
use proptest::prelude::*;

prop_compose! {
    /// A roadside camera: 2–20 m high, pitched 0–45° down, any yaw, rolled up to ±5°.
    fn camera()(
        h in 2.0..20.0f64, pitch in 0.0..45.0f64, yaw in -180.0..180.0f64, roll in -5.0..5.0f64,
        x in -5.0..5.0f64, y in -5.0..5.0f64, fx in 500.0..4000.0f64, fy_ratio in 0.9..1.1f64,
    ) -> CameraCalib {
        let r = camera_rotation(yaw.to_radians(), pitch.to_radians(), roll.to_radians());
        CameraCalib {
            k: Matrix3::new(fx, 0.0, 960.0, 0.0, fx * fy_ratio, 540.0, 0.0, 0.0, 1.0),
            cam2ego: rigid(&r, &Vec3::new(x, y, h)),
            image_size: (1920, 1080),
        }
    }
}

prop_compose! {
    fn ego_box()(
        x in -100.0..100.0f64, y in -100.0..100.0f64, z in -3.0..3.0f64,
        l in 0.2..15.0f64, w in 0.2..4.0f64, h in 0.2..5.0f64, yaw in -7.0..7.0f64,
    ) -> EgoBox {
        EgoBox { center: Vec3::new(x, y, z), l, w, h, yaw }
    }
}

prop_compose! {
    fn cam_box()(
        x in -50.0..50.0f64, y in -5.0..15.0f64, z in 1.0..150.0f64,
        l in 0.2..15.0f64, w in 0.2..4.0f64, h in 0.2..5.0f64, ry in -7.0..7.0f64,
    ) -> CamBox {
        CamBox { bottom: Vec3::new(x, y, z), h, w, l, ry }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn camera_ego_camera_is_identity(c in camera(), b in ego_box()) {
        let p = b.center;
        let back = transform_point(&c.cam2ego, &transform_point(&c.ego2cam(), &p));
        prop_assert!((back - p).norm() < 1e-9 * (1.0 + p.norm()));
        let m = c.cam2ego * c.ego2cam();
        prop_assert!((m - nalgebra::Matrix4::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn ego_to_cam_to_ego_is_identity(c in camera(), b in ego_box()) {
        let back = b.to_cam(&c).to_ego(&c);
        prop_assert!((back.center - b.center).norm() < 1e-9);
        prop_assert_eq!((back.l, back.w, back.h), (b.l, b.w, b.h));
        prop_assert!(wrap_angle(back.yaw - b.yaw).abs() < 1e-9);
    }

    #[test]
    fn cam_to_ego_to_cam_is_identity(c in camera(), b in cam_box()) {
        let back = b.to_ego(&c).to_cam(&c);
        prop_assert!((back.bottom - b.bottom).norm() < 1e-9);
        prop_assert!(wrap_angle(back.ry - b.ry).abs() < 1e-9);
    }

    #[test]
    fn corners_agree_between_box_types(c in camera(), b in ego_box()) {
        let cam = b.to_cam(&c);
        for (e, k) in b.corners().iter().zip(cam.corners(&c.ground_tilt()).iter()) {
            prop_assert!((transform_point(&c.cam2ego, k) - e).norm() < 1e-9);
        }
    }

    #[test]
    fn bevheight_dair_ry_is_geometric_for_a_level_camera_along_x(
        h in 2.0..20.0f64, x in -5.0..5.0f64, y in -5.0..5.0f64, b in ego_box(),
    ) {
        let c = CameraCalib {
            k: Matrix3::identity(),
            cam2ego: rigid(&level_camera_axes(), &Vec3::new(x, y, h)),
            image_size: (1920, 1080),
        };
        prop_assert!(wrap_angle(b.to_cam(&c).ry - ry_bevheight_dair(b.yaw)).abs() < 1e-12);
    }

    #[test]
    fn ground_plane_rebuilds_from_its_frame(
        pitch in 1.0..45.0f64, roll in -5.0..5.0f64, h in 2.0..20.0f64, s in 0.5..2.0f64,
    ) {
        // A denorm (upward normal, any scale) → its ground frame → the same plane.
        let n = rot_x(-pitch.to_radians()) * rot_z(roll.to_radians()) * Vec3::new(0.0, -1.0, 0.0);
        let g = GroundPlane { normal: n * s, d: h * s };
        let c = CameraCalib { k: Matrix3::identity(), cam2ego: g.cam2ego(), image_size: (1, 1) };
        let back = c.ground();
        prop_assert!((back.normal - n).norm() < 1e-9);
        prop_assert!((back.d - h).abs() < 1e-9);
        prop_assert!((c.height() - h).abs() < 1e-9);
        // The camera sits right above the ego origin and the ego x axis is horizontal.
        let ex = c.ego2cam().fixed_view::<3, 1>(0, 0).into_owned();
        prop_assert!(back.normal.dot(&ex).abs() < 1e-9);
    }

    #[test]
    fn geometric_kitti_rows_rebuild_the_dair_box(c in camera(), b in ego_box()) {
        let conv = KittiConversion { ry: RyConvention::Geometric, ..Default::default() };
        let o = DairObject::from_ego_box("Car", &b, [0.0, 0.0, 1.0, 1.0], 0.0);
        let row = &objects_to_kitti(&[o], &c.ego2cam(), &conv)[0];
        let back = row.cam_box().unwrap().to_ego(&c);
        prop_assert!((back.center - b.center).norm() < 1e-9);
        prop_assert!(wrap_angle(back.yaw - b.yaw).abs() < 1e-9);
        prop_assert!(wrap_angle(row.alpha - row.cam_box().unwrap().alpha()).abs() < 1e-12);
    }
}
