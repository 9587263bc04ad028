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

/// A three-frame DAIR dataset written with the writers, read through `DatasetSpec`, decoded
/// in parallel and through the prefetching iterator.
#[test]
fn dair_dataset_through_the_sample_api() {
    use cobev_data::pcd;
    use cobev_data::sample::{Dataset, DatasetFormat, DatasetSpec};
    use std::sync::Arc;

    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let calib = camera();
    let mut records = Vec::new();
    for (k, id) in ["000001", "000005", "000009"].iter().enumerate() {
        let f = DairFrameFiles::standard(id, &calib, objects());
        f.write(root).unwrap();
        let img = image::RgbImage::from_pixel(64, 36, image::Rgb([k as u8 * 50, 7, 9]));
        image_io::write_rgb(root.join(&f.record.image_path), &img).unwrap();
        let pts = vec![[k as f32, 1.0, -1.5, 0.25]; k + 1];
        pcd::write_pcd(
            root.join(f.record.pointcloud_path.as_ref().unwrap()),
            &pts,
            pcd::PcdEncoding::Binary,
        )
        .unwrap();
        records.push(f.record);
    }
    dair::write_data_info(root.join(dair::DATA_INFO), &records).unwrap();
    let mut s = Splits::default();
    s.set("train", vec!["000009".into(), "000001".into()]);
    s.set("val", vec!["000005".into()]);
    dair::write_splits(root.join("split.json"), &s).unwrap();

    let mut spec = DatasetSpec::new(DatasetFormat::Dair, root, "train");
    spec.split_file = Some(root.join("split.json"));
    spec.load_points = true;
    let ds = Dataset::open(&spec).unwrap();
    assert_eq!(ds.ids(), ["000009", "000001"]);
    let batch = ds.load_batch(&[1, 0, 5]);
    assert_eq!(batch.len(), 3);
    let s1 = batch[0].as_ref().unwrap();
    assert_eq!(s1.id, "000001");
    assert_eq!(s1.points.as_ref().unwrap().len(), 1);
    assert_eq!(s1.calib.image_size, (64, 36));
    assert_eq!(s1.objects.len(), 2);
    // dair-train map over the training classes: Car → car (0), Pedestrian → pedestrian (8).
    assert_eq!(s1.objects[0].class_id, Some(0));
    assert_eq!(s1.objects[1].class_id, Some(8));
    assert_eq!(s1.objects[0].ego_box, Some(objects()[0].ego_box()));
    assert!((s1.ground.camera_height() - calib.height()).abs() < 1e-9);
    assert_eq!(batch[1].as_ref().unwrap().points.as_ref().unwrap().len(), 3);
    assert!(batch[2]
        .as_ref()
        .unwrap_err()
        .to_string()
        .contains("out of range"));

    let ds = Arc::new(ds);
    let got: Vec<Vec<String>> = ds
        .prefetch(vec![vec![0], vec![1, 0], vec![1]], 1)
        .map(|b| b.into_iter().map(|r| r.unwrap().id).collect())
        .collect();
    assert_eq!(
        got,
        [vec!["000009"], vec!["000001", "000009"], vec!["000001"]]
    );
    // Dropping a prefetcher early stops its thread.
    let mut it = ds.prefetch(vec![vec![0]; 50], 2);
    assert!(it.next().is_some());
    drop(it);

    // A missing image is an error that names it, not a panic.
    std::fs::remove_file(root.join("image/000005.jpg")).unwrap();
    spec.split = "val".into();
    let e = Dataset::open(&spec)
        .unwrap()
        .load(0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("000005.jpg"), "{e}");
    // A DAIR split other than `all` needs a split file.
    spec.split_file = None;
    assert!(Dataset::open(&spec).is_err());
    spec.split = "all".into();
    assert_eq!(Dataset::open(&spec).unwrap().len(), 3);
}
