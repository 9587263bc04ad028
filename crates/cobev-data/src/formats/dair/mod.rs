//! DAIR-V2X-I (single-infrastructure side), native layout: read and write every file, index a
//! dataset, build its cameras and boxes, and convert its labels to KITTI rows exactly as the
//! BEVHeight/CoBEV converter does (that is how DAIR ground truth is evaluated).
//! See `data-specs/dair-v2x-i.md`.
//!
//! ```text
//! root/
//!   data_info.json                           list of DataInfoRecord
//!   image/{id}.jpg                           (decoded by content)
//!   velodyne/{id}.pcd                        virtual-LiDAR (= ego) frame points
//!   calib/camera_intrinsic/{id}.json         CameraIntrinsic
//!   calib/virtuallidar_to_camera/{id}.json   VirtualLidarToCamera   (p_cam = R p_vl + t)
//!   label/camera/{id}.json                   [DairObject]
//!   label/virtuallidar/{id}.json             [DairObject]
//! ```
//!
//! Numbers may be JSON numbers or strings holding numbers (real files have both); NaN and
//! infinities are rejected. Unknown keys are kept in `extra` maps and written back. Writers
//! produce Python `json.dump` style (`", "` and `": "` separators, no trailing newline), the
//! style of the released files, and print floats in shortest round-trip form.

mod dataset;
mod json;
mod kitti_conversion;
mod records;
mod splits;

pub use dataset::*;
use json::*;
pub use kitti_conversion::*;
pub use records::*;
pub use splits::*;

/// Name of the index file at the dataset root.
pub const DATA_INFO: &str = "data_info.json";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::*;

    use serde_json::Value;

    #[test]
    fn numbers_as_strings_are_parsed() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.json");
        std::fs::write(
            &p,
            r#"[{"type": "Car", "truncated_state": "1", "occluded_state": 0, "alpha": "-1.5",
                "2d_box": {"xmin": "10", "ymin": 20.5, "xmax": 30, "ymax": "40"},
                "3d_dimensions": {"h": "1.5", "w": 1.8, "l": "4.2"},
                "3d_location": {"x": "30.1", "y": -2, "z": "0.75"},
                "rotation": "0.25", "world_8_points": [[1, 2, 3]]}]"#,
        )
        .unwrap();
        let o = &read_objects(&p).unwrap()[0];
        assert_eq!(o.truncated_state, 1);
        assert_eq!(o.bbox, [10.0, 20.5, 30.0, 40.0]);
        assert_eq!(o.location, Vec3::new(30.1, -2.0, 0.75));
        assert_eq!(o.rotation, 0.25);
        assert!(o.extra.contains_key("world_8_points"));
        let b = o.ego_box();
        assert_eq!((b.l, b.w, b.h, b.yaw), (4.2, 1.8, 1.5, 0.25));
    }

    #[test]
    fn object_errors_name_index_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000007.json");
        let good = r#"{"type": "Car", "truncated_state": 0, "occluded_state": 0, "alpha": 0,
            "2d_box": {"xmin": 1, "ymin": 2, "xmax": 3, "ymax": 4},
            "3d_dimensions": {"h": 1, "w": 1, "l": 1}, "3d_location": {"x": 1, "y": 2, "z": 3},
            "rotation": 0}"#;
        for (bad, field) in [
            (
                good.replace(r#""y": 2, "z""#, r#""y": "NaN", "z""#),
                "3d_location.y",
            ),
            (
                good.replace(r#""xmax": 3"#, r#""xmax": "three""#),
                "2d_box.xmax",
            ),
            (
                good.replace(r#""truncated_state": 0"#, r#""truncated_state": 5"#),
                "truncated_state",
            ),
            (good.replace(r#""rotation": 0"#, r#""rot": 0"#), "rotation"),
        ] {
            std::fs::write(&p, format!("[{good}, {bad}]")).unwrap();
            let e = read_objects(&p).unwrap_err().to_string();
            assert!(e.contains("000007.json"), "{e}");
            assert!(e.contains("object 1"), "{e}");
            assert!(e.contains(field), "{field}: {e}");
        }
        std::fs::write(&p, "[{").unwrap();
        let e = read_objects(&p).unwrap_err().to_string();
        assert!(e.contains("000007.json:1"), "{e}");
    }

    #[test]
    fn std_path_keys_are_accepted() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(DATA_INFO);
        std::fs::write(
            &p,
            r#"[{"image_path": "image/000003.jpg", "label_camera_std_path": "label/camera/000003.json",
                 "label_lidar_std_path": "label/virtuallidar/000003.json", "batch_id": "x"}]"#,
        )
        .unwrap();
        let r = &read_data_info(&p).unwrap()[0];
        assert_eq!(r.id(), "000003");
        assert_eq!(
            r.label_camera_path.as_deref(),
            Some("label/camera/000003.json")
        );
        assert_eq!(
            r.label_virtuallidar_path.as_deref(),
            Some("label/virtuallidar/000003.json")
        );
        // The std keys are consumed (the writer emits both spellings); other keys are kept.
        assert_eq!(r.extra.len(), 1);
        assert_eq!(r.extra.get("batch_id"), Some(&Value::from("x")));
        write_data_info(&p, std::slice::from_ref(r)).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains(r#""label_camera_std_path": "label/camera/000003.json""#));
        assert!(text.contains(r#""label_camera_path": "label/camera/000003.json""#));
        assert_eq!(&read_data_info(&p).unwrap()[0], r);
    }

    #[test]
    fn rotation_must_be_orthonormal() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.json");
        std::fs::write(
            &p,
            r#"{"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "translation": [[0], [0], [0]]}"#,
        )
        .unwrap();
        let e = read_extrinsic(&p).unwrap_err().to_string();
        assert!(e.contains("e.json") && e.contains("rotation"), "{e}");
    }

    #[test]
    fn kitti_conversion_matches_the_reference_formulas() {
        let c = CameraCalib::dair_like();
        let ego2cam = c.ego2cam();
        let obj = DairObject::from_ego_box(
            "Van",
            &EgoBox {
                center: Vec3::new(35.0, 3.0, -1.2),
                l: 4.6,
                w: 1.9,
                h: 1.7,
                yaw: 0.4,
            },
            [100.0, 200.0, 300.0, 400.0],
            0.0,
        );
        let mut cone = obj.clone();
        cone.kind = "TrafficCone".into();
        let mut flat = obj.clone();
        flat.w = 0.0;
        let rows = objects_to_kitti(&[obj.clone(), cone, flat], &ego2cam, &Default::default());
        assert_eq!(rows.len(), 2);
        let r = &rows[0];
        assert_eq!(r.kind, "Car");
        assert_eq!(rows[1].kind, "Trafficcone");
        assert_eq!((r.h, r.w, r.l), (1.7, 1.9, 4.6));
        let bottom = transform_point(&ego2cam, &Vec3::new(35.0, 3.0, -1.2 - 0.85));
        assert!((Vec3::from(r.location) - bottom).norm() < 1e-12);
        assert_eq!(r.rotation_y, -std::f64::consts::FRAC_PI_2 - 0.4);
        assert!(r.alpha >= -std::f64::consts::FRAC_PI_2 && r.alpha < 1.5 * std::f64::consts::PI);
        // The reference alpha is the camera-frame yaw of the heading minus the viewing angle.
        let h = rotation_part(&ego2cam) * obj.ego_box().heading();
        let expect = wrap_angle((-h.z).atan2(h.x) - bottom.x.atan2(bottom.z));
        assert!(wrap_angle(r.alpha - expect).abs() < 1e-12);
        // The geometric convention is self-consistent.
        let conv = KittiConversion {
            ry: RyConvention::Geometric,
            keep_unmapped: false,
            ..Default::default()
        };
        let g = objects_to_kitti(std::slice::from_ref(&obj), &ego2cam, &conv);
        let cb = obj.ego_box().to_cam(&c);
        assert_eq!(g[0].rotation_y, cb.ry);
        assert_eq!(g[0].alpha, cb.alpha());
        assert!(wrap_angle(g[0].rotation_y - (-std::f64::consts::FRAC_PI_2 - 0.4)).abs() < 0.1);
    }

    #[test]
    fn normalize_angle_range() {
        use std::f64::consts::PI;
        for a in [-3.1, -2.0, -1.0, 0.0, 1.0, 1.6, 2.5, 3.1] {
            let n = normalize_angle_bevheight(a);
            assert!((-PI / 2.0..1.5 * PI).contains(&n), "{a} -> {n}");
            assert!(wrap_angle(n - a).abs() < 1e-12);
        }
    }

    #[test]
    fn title_case_like_python() {
        assert_eq!(title_case("TrafficCone"), "Trafficcone");
        assert_eq!(title_case("car"), "Car");
        assert_eq!(title_case("big_vehicle"), "Big_Vehicle");
    }
}
