//! Every writer's output reads back to the same values (exactly, where the format stores the
//! full f64), and a dataset written with the writers opens with the readers.

use cobev_data::dair::{self, DairDataset, DairFrameFiles, DairObject, LabelSource, Splits};
use cobev_data::frames::{rigid, rot_y, rot_z, CameraCalib, EgoBox, Vec3};
use cobev_data::image_io;
use nalgebra::Matrix3;

fn camera() -> CameraCalib {
    let r0 = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let r = rot_z(1.7f64.to_radians()) * rot_y(11.0f64.to_radians()) * r0;
    CameraCalib {
        k: Matrix3::new(
            2183.375019,
            0.0,
            940.590363,
            0.0,
            2329.297332,
            567.568405,
            0.0,
            0.0,
            1.0,
        ),
        cam2ego: rigid(&r, &Vec3::new(0.1, 0.3, 5.9)),
        image_size: (64, 36),
    }
}

fn objects() -> Vec<DairObject> {
    let mut a = DairObject::from_ego_box(
        "Car",
        &EgoBox {
            center: Vec3::new(42.123456789, -3.5, -1.1),
            l: 4.41,
            w: 1.83,
            h: 1.52,
            yaw: -0.3141592653589793,
        },
        [101.5, 202.25, 303.125, 404.0625],
        1.234567890123,
    );
    a.truncated_state = 1;
    a.occluded_state = 2;
    a.extra.insert(
        "world_8_points".into(),
        serde_json::json!([[1.5, 2.0, 3.0]]),
    );
    let b = DairObject::from_ego_box(
        "Pedestrian",
        &EgoBox {
            center: Vec3::new(20.0, 4.25, -1.3),
            l: 0.6,
            w: 0.7,
            h: 1.7,
            yaw: 3.0,
        },
        [1.0, 2.0, 3.0, 4.0],
        -0.5,
    );
    vec![a, b]
}

#[test]
fn dair_files_round_trip_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let calib = camera();
    let mut f = DairFrameFiles::standard("000042", &calib, objects());
    f.intrinsic.cam_d = vec![-0.3, 0.1, 0.0, 0.0, 0.0];
    f.intrinsic
        .extra
        .insert("note".into(), serde_json::json!("kept"));
    f.record
        .extra
        .insert("image_timestamp".into(), serde_json::json!("1626155123.4"));
    f.write(root).unwrap();
    dair::write_data_info(root.join(dair::DATA_INFO), &[f.record.clone()]).unwrap();
    image_io::write_rgb(
        root.join(&f.record.image_path),
        &image::RgbImage::new(64, 36),
    )
    .unwrap();

    let intr = dair::read_intrinsic(root.join("calib/camera_intrinsic/000042.json")).unwrap();
    assert_eq!(intr, f.intrinsic);
    let extr = dair::read_extrinsic(root.join("calib/virtuallidar_to_camera/000042.json")).unwrap();
    assert_eq!(extr, f.extrinsic);
    assert_eq!(
        dair::read_objects(root.join("label/camera/000042.json")).unwrap(),
        f.camera_labels
    );
    assert_eq!(
        dair::read_data_info(root.join(dair::DATA_INFO)).unwrap(),
        vec![f.record.clone()]
    );

    let ds = DairDataset::open(root).unwrap();
    assert_eq!(ds.ids().collect::<Vec<_>>(), ["000042"]);
    let c = ds.calib("000042").unwrap();
    assert_eq!(c.image_size, (64, 36));
    assert_eq!(c.k, calib.k);
    assert!((c.cam2ego - calib.cam2ego).abs().max() < 1e-12);
    let objs = ds.objects("000042", LabelSource::VirtualLidar).unwrap();
    assert_eq!(objs, objects());
    let rows = ds.kitti_labels("000042", &Default::default()).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0].truncated, 1.0);
    assert_eq!(rows[0].occluded, 2);

    let mut s = Splits::default();
    s.set("train", vec!["000042".into()]);
    s.set("heterologous", vec![]);
    dair::write_splits(root.join("split.json"), &s).unwrap();
    assert_eq!(dair::read_splits(root.join("split.json")).unwrap(), s);
    assert_eq!(
        ds.split(root.join("split.json"), "train").unwrap(),
        ["000042"]
    );
    let e = ds
        .split(root.join("split.json"), "val")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("split.json") && e.contains("heterologous"),
        "{e}"
    );
}
