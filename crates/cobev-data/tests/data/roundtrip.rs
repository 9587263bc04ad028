//! Every writer's output reads back to the same values (exactly, where the format stores the
//! full f64), and a dataset written with the writers opens with the readers.

use cobev_data::formats::dair::{self, DairDataset, DairFrameFiles, DairObject, Splits};
use cobev_data::formats::image_io;
use cobev_data::frames::{CameraCalib, EgoBox, Vec3};
use cobev_data::sample::LabelSource;
use nalgebra::Matrix3;

fn camera() -> CameraCalib {
    // A real DAIR-V2X-I camera scaled by 1/30 to the 64×36 test images (the input policy
    // requires the principal point to fit the image size).
    CameraCalib::roadside(
        Matrix3::new(
            2183.375019 / 30.0,
            0.0,
            940.590363 / 30.0,
            0.0,
            2329.297332 / 30.0,
            567.568405 / 30.0,
            0.0,
            0.0,
            1.0,
        ),
        (64, 36),
        Vec3::new(0.1, 0.3, 5.9),
        1.7f64.to_radians(),
        11.0f64.to_radians(),
        0.0,
    )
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
    use cobev_data::dataset::{Dataset, DatasetFormat, DatasetSpec};
    use cobev_data::formats::pcd;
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

#[test]
fn point_cloud_files_round_trip() {
    use cobev_data::formats::pcd::{self, PcdEncoding};
    let dir = tempfile::tempdir().unwrap();
    let pts: Vec<[f32; 4]> = (0..500)
        .map(|i| {
            let t = i as f32 * 0.37;
            [
                t.sin() * 80.0,
                t.cos() * 40.0 - 3.0,
                -1.7 + t * 1e-3,
                (i % 256) as f32 / 255.0,
            ]
        })
        .collect();
    for enc in [PcdEncoding::Ascii, PcdEncoding::Binary] {
        let p = dir.path().join(format!("{enc:?}.pcd"));
        pcd::write_pcd(&p, &pts, enc).unwrap();
        assert_eq!(pcd::read_pcd(&p).unwrap(), pts, "{enc:?}");
        let h = pcd::read_pcd_header(&p).unwrap();
        assert_eq!((h.points, h.width, h.height), (500, 500, 1));
        assert_eq!(h.fields, ["x", "y", "z", "intensity"]);
    }
    let p = dir.path().join("000000.bin");
    pcd::write_bin(&p, &pts).unwrap();
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 500 * 16);
    assert_eq!(pcd::read_bin(&p).unwrap(), pts);
    // An empty cloud is valid in both formats.
    pcd::write_pcd(dir.path().join("e.pcd"), &[], PcdEncoding::Binary).unwrap();
    assert!(pcd::read_pcd(dir.path().join("e.pcd")).unwrap().is_empty());
}

#[test]
fn denorm_and_token_lists_round_trip() {
    use cobev_data::formats::rope3d;
    use cobev_data::frames::GroundPlane;
    let dir = tempfile::tempdir().unwrap();
    let g = GroundPlane::from_coeffs([-0.01091203, -0.9771157, -0.2124285, 7.0043797493]);
    let p = dir.path().join("d.txt");
    rope3d::write_denorm(&p, &g).unwrap();
    assert_eq!(rope3d::read_denorm(&p).unwrap(), g);
    let c = camera().ground();
    rope3d::write_denorm(&p, &c).unwrap();
    assert_eq!(rope3d::read_denorm(&p).unwrap(), c);
    let toks: Vec<String> = vec!["a_1".into(), "b_2".into()];
    rope3d::write_tokens(dir.path().join("t.txt"), &toks).unwrap();
    assert_eq!(rope3d::read_tokens(dir.path().join("t.txt")).unwrap(), toks);
}

/// Writes a KITTI-format export (DAIR style: Tr_velo_to_cam; Rope3D style: denorm only) and
/// reads it back: labels exactly, cameras to 1e-12, ego boxes to 1e-9.
#[test]
fn kitti_layout_round_trip() {
    use cobev_data::dataset::{Dataset, DatasetFormat, DatasetSpec};
    use cobev_data::formats::kitti::{KittiCalib, KittiObject, Precision};
    use cobev_data::formats::kitti_layout::{self, KittiFrame, KittiLayout};
    use cobev_data::frames::CamBox;

    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let calib = camera();
    let boxes: Vec<EgoBox> = objects().iter().map(|o| o.ego_box()).collect();
    let rows: Vec<KittiObject> = boxes
        .iter()
        .map(|b| {
            let c: CamBox = b.to_cam(&calib);
            KittiObject {
                kind: "Car".into(),
                truncated: 0.0,
                occluded: 1,
                alpha: c.alpha(),
                bbox: [1.0, 2.0, 30.0, 20.0],
                h: c.h,
                w: c.w,
                l: c.l,
                location: c.bottom.into(),
                rotation_y: c.ry,
                score: None,
            }
        })
        .collect();
    let img = image::RgbImage::from_pixel(64, 36, image::Rgb([1, 2, 3]));
    let pts = vec![[1.0f32, 2.0, 3.0, 0.5]];
    // Frame 000000: DAIR style. Frame 000001: Rope3D style (P2 only + denorm), same camera.
    kitti_layout::write_frame(
        root,
        &KittiFrame {
            id: "000000".into(),
            image: Some(&img),
            labels: rows.clone(),
            calib: kitti_layout::kitti_calib_for(&calib),
            denorm: None,
            points: Some(pts.clone()),
        },
        Precision::Shortest,
    )
    .unwrap();
    let mut p2_only = KittiCalib::default();
    p2_only.p[2] = kitti_layout::kitti_calib_for(&calib).p[2];
    kitti_layout::write_frame(
        root,
        &KittiFrame {
            id: "000001".into(),
            image: Some(&img),
            labels: rows.clone(),
            calib: p2_only,
            denorm: Some(calib.ground()),
            points: None,
        },
        Precision::Shortest,
    )
    .unwrap();
    let ids: Vec<String> = vec!["000000".into(), "000001".into()];
    kitti_layout::write_id_list(root.join("ImageSets/train.txt"), &ids).unwrap();

    let k = KittiLayout::open(root).unwrap();
    assert_eq!(k.ids().unwrap(), ids);
    assert_eq!(k.split("train").unwrap(), ids);
    assert_eq!(k.labels("000000").unwrap(), rows);
    for id in &ids {
        let c = k.calib(id).unwrap();
        assert_eq!(c.image_size, (64, 36));
        assert_eq!(c.k, calib.k);
        if id == "000000" {
            assert!((c.cam2ego - calib.cam2ego).abs().max() < 1e-12);
        } else {
            // The denorm fixes the ground frame, not the camera's yaw about the vertical: the
            // boxes are the same relative to the camera and the ground.
            assert!((c.height() - calib.height()).abs() < 1e-9);
        }
    }
    let mut spec = DatasetSpec::new(DatasetFormat::Kitti, root, "train");
    spec.load_points = true;
    let ds = Dataset::open(&spec).unwrap();
    let s0 = ds.load(0).unwrap();
    assert_eq!(s0.points.as_deref(), Some(pts.as_slice()));
    assert_eq!(s0.objects[0].class_id, Some(0)); // dair-kitti targets: Car, Cyclist, Pedestrian
    for (o, b) in s0.objects.iter().zip(&boxes) {
        let e = o.ego_box.unwrap();
        assert!((e.center - b.center).norm() < 1e-9);
        assert!(cobev_data::frames::wrap_angle(e.yaw - b.yaw).abs() < 1e-9);
    }
    let s1 = ds.load(1).unwrap();
    assert!(s1.points.is_none());
    for (o, b) in s1.objects.iter().zip(&boxes) {
        let e = o.ego_box.unwrap();
        // Height above ground and distance from the camera's foot are frame-independent.
        assert!((e.center.z - b.center.z).abs() < 1e-9);
        let foot = |c: &CameraCalib| {
            let p = cobev_data::frames::transform_point(&c.cam2ego, &Vec3::zeros());
            Vec3::new(p.x, p.y, 0.0)
        };
        let d0 = (Vec3::new(b.center.x, b.center.y, 0.0) - foot(&calib)).norm();
        let d1 = (Vec3::new(e.center.x, e.center.y, 0.0) - foot(&s1.calib)).norm();
        assert!((d0 - d1).abs() < 1e-9);
    }
}

/// A Rope3D tree in the full layout (training/validation, four training image folders) opens,
/// finds images in any folder, and forms both split protocols.
#[test]
fn rope3d_full_layout() {
    use cobev_data::formats::kitti::{self, Precision};
    use cobev_data::formats::kitti_layout::kitti_calib_for;
    use cobev_data::formats::rope3d::{self, Rope3dDataset, Rope3dProtocol, Rope3dSplit};

    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let calib = camera();
    let mut p2 = kitti::KittiCalib::default();
    p2.p[2] = kitti_calib_for(&calib).p[2];
    let row = "car 0 0 1.5 10 20 30 40 1.5 1.8 4.2 1.0 5.0 30.0 1.2\n";
    let mut all = Vec::new();
    for (part, list, n) in [("training", "train.txt", 7), ("validation", "val.txt", 3)] {
        let toks: Vec<String> = (0..n).map(|i| format!("{part}_{i:03}")).collect();
        for (i, t) in toks.iter().enumerate() {
            let d = root.join(part);
            kitti::write_calib(d.join(format!("calib/{t}.txt")), &p2, Precision::Shortest).unwrap();
            rope3d::write_denorm(d.join(format!("denorm/{t}.txt")), &calib.ground()).unwrap();
            std::fs::create_dir_all(d.join("label_2")).unwrap();
            std::fs::write(d.join(format!("label_2/{t}.txt")), row).unwrap();
            let img_dir = if part == "training" {
                format!("training-image_2{}", ["a", "b", "c", "d"][i % 4])
            } else {
                "validation-image_2".to_string()
            };
            // PNG content under a .jpg name, as in the real data.
            image_io::write_rgb_as(
                root.join(img_dir).join(format!("{t}.jpg")),
                &image::RgbImage::new(48, 32),
                image_io::Encoding::Png,
            )
            .unwrap();
        }
        rope3d::write_tokens(root.join(part).join(list), &toks).unwrap();
        all.extend(toks);
    }
    let ds = Rope3dDataset::open(root).unwrap();
    assert_eq!(ds.tokens(), all.as_slice());
    assert_eq!(ds.training_tokens().len(), 7);
    assert_eq!(
        ds.split(Rope3dProtocol::Heterologous, Rope3dSplit::Val, 0),
        ds.validation_tokens()
    );
    let tr = ds.split(Rope3dProtocol::Homologous, Rope3dSplit::Train, 3);
    let va = ds.split(Rope3dProtocol::Homologous, Rope3dSplit::Val, 3);
    assert_eq!((tr.len(), va.len()), (7, 3));
    assert!(tr.iter().all(|t| !va.contains(t)));
    let classes = cobev_data::sample::ClassList::training(
        cobev_data::classes::ClassMap::preset("rope3d-train").unwrap(),
    );
    for t in &all {
        let s = ds.sample(t, &classes).unwrap();
        assert_eq!(s.image.dimensions(), (48, 32));
        let b = s.objects[0].ego_box.unwrap();
        assert!((b.h - 1.5).abs() < 1e-12);
    }
    assert!(ds
        .image_path("training_003")
        .unwrap()
        .ends_with("training-image_2d/training_003.jpg"));
}

proptest::proptest! {
    /// DAIR label JSON holds arbitrary f64 values bit-exactly (shortest round-trip printing and
    /// serde_json's `float_roundtrip` parsing): any bit pattern within the input policy's ranges
    /// (data-specs/README.md; values outside them are rejected at read time), subnormals and
    /// zeros included. Each value is an arbitrary f64 wrapped into its field's range (box
    /// dimensions > 0, the 2-D box ordered).
    #[test]
    fn dair_label_floats_round_trip_bit_exact(
        raw in proptest::collection::vec(proptest::num::f64::NORMAL | proptest::num::f64::SUBNORMAL | proptest::num::f64::ZERO, 12),
    ) {
        // alpha, bbox ×4, h w l, x y z, rotation → their policy bound.
        let bound = [100.0, 1e6, 1e6, 1e6, 1e6, 100.0, 100.0, 100.0, 1e4, 1e4, 1e4, 100.0];
        let vals: Vec<f64> = raw
            .iter()
            .zip(bound)
            .enumerate()
            .map(|(i, (&v, b))| {
                let v = if v.abs() <= b { v } else { v % b };
                // A labelled box's dimensions are > 0 (the smallest subnormal stands in for 0).
                if (5..8).contains(&i) { v.abs().max(f64::from_bits(1)) } else { v }
            })
            .collect();
        // …and its 2-D box is not inverted.
        let (x, y) = ((vals[1], vals[3]), (vals[2], vals[4]));
        let bbox = [x.0.min(x.1), y.0.min(y.1), x.0.max(x.1), y.0.max(y.1)];
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l.json");
        let o = DairObject {
            kind: "Car".into(),
            truncated_state: 2,
            occluded_state: 1,
            alpha: vals[0],
            bbox,
            h: vals[5],
            w: vals[6],
            l: vals[7],
            location: Vec3::new(vals[8], vals[9], vals[10]),
            rotation: vals[11],
            extra: Default::default(),
        };
        dair::write_objects(&p, std::slice::from_ref(&o)).unwrap();
        let back = dair::read_objects(&p).unwrap();
        proptest::prop_assert_eq!(back, vec![o]);
    }
}

/// The real Rope3D demo frame exported the rope2kitti way reads back as a KITTI layout whose
/// ego boxes are the native sample's (same denorm → same ground frame).
#[test]
fn rope3d_demo_exports_to_a_kitti_layout() {
    use cobev_data::classes::ClassMap;
    use cobev_data::formats::kitti_layout::{export_rope3d_frame, KittiLayout};
    use cobev_data::formats::rope3d::Rope3dDataset;
    use cobev_data::sample::ClassList;

    let token = "148711_yz2n151d20211124air_420_1637216135_1637217683_60_obstacle";
    let ds =
        Rope3dDataset::open(cobev_testkit::fixtures::fixture_path("real/rope3d-demo")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let map = ClassMap::preset("rope3d-kitti").unwrap();
    export_rope3d_frame(&ds, token, "000000", dir.path(), &map).unwrap();
    let k = KittiLayout::open(dir.path()).unwrap();
    let rows = k.labels("000000").unwrap();
    // Kept: the mapped classes with 3D boxes, car 15, cyclist 2, motorcyclist 2 (the third is
    // 2D-only), tricyclist 1, pedestrian 2; trafficcone and unknown_unmovable are unmapped.
    assert_eq!(rows.len(), 22);
    assert!(rows
        .iter()
        .all(|r| r.truncated == 0.0 && r.alpha <= std::f64::consts::PI));
    let classes = ClassList::from_map(map.clone());
    let native = ds.sample(token, &ClassList::from_map(map)).unwrap();
    let exported = k.sample("000000", &classes, false).unwrap();
    assert_eq!(exported.image, native.image);
    let native_boxes: Vec<_> = native
        .objects
        .iter()
        .filter(|o| o.class_id.is_some())
        .filter_map(|o| o.ego_box)
        .collect();
    assert_eq!(native_boxes.len(), 22);
    for (e, n) in exported.objects.iter().zip(&native_boxes) {
        let e = e.ego_box.unwrap();
        assert!((e.center - n.center).norm() < 1e-9);
        // ry may have been recomputed from alpha (fix_angles): equal to label precision.
        assert!(cobev_data::frames::wrap_angle(e.yaw - n.yaw).abs() < 1e-3);
    }
}

#[test]
fn dair_frame_exports_to_a_kitti_layout() {
    use cobev_data::formats::dair::{KittiConversion, RyConvention};
    use cobev_data::formats::kitti_layout::{export_dair_frame, KittiLayout};
    use cobev_data::formats::pcd;

    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("dair");
    let calib = camera();
    let f = DairFrameFiles::standard("000042", &calib, objects());
    f.write(&root).unwrap();
    dair::write_data_info(root.join(dair::DATA_INFO), std::slice::from_ref(&f.record)).unwrap();
    image_io::write_rgb(
        root.join(&f.record.image_path),
        &image::RgbImage::new(64, 36),
    )
    .unwrap();
    pcd::write_pcd(
        root.join("velodyne/000042.pcd"),
        &[[1.0, 2.0, 3.0, 255.0]],
        pcd::PcdEncoding::Binary,
    )
    .unwrap();
    let ds = DairDataset::open(&root).unwrap();
    let out = dir.path().join("kitti");
    let conv = KittiConversion {
        ry: RyConvention::Geometric,
        ..Default::default()
    };
    export_dair_frame(&ds, "000042", &out, &conv, true).unwrap();
    let k = KittiLayout::open(&out).unwrap();
    assert!(k.image_path("000042").ends_with("image_2/000042.jpg"));
    let c = k.calib("000042").unwrap();
    assert!((c.cam2ego - calib.cam2ego).abs().max() < 1e-12);
    let classes = cobev_data::sample::ClassList::from_map(conv.class_map.clone());
    let s = k.sample("000042", &classes, true).unwrap();
    assert_eq!(s.points.unwrap(), vec![[1.0, 2.0, 3.0, 1.0]]);
    // With the geometric ry the export reproduces the native boxes.
    for (o, n) in s.objects.iter().zip(objects()) {
        let (e, n) = (o.ego_box.unwrap(), n.ego_box());
        assert!((e.center - n.center).norm() < 1e-9);
        assert!(cobev_data::frames::wrap_angle(e.yaw - n.yaw).abs() < 1e-9);
    }
}

#[test]
fn dataset_spec_json() {
    use cobev_data::dataset::{DatasetFormat, DatasetSpec};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("spec.json");
    std::fs::write(
        &p,
        r#"{"format": "rope3d", "root": "data/rope3d", "split": "val",
            "rope3d_protocol": "heterologous", "seed": 3, "dair_labels": "virtuallidar"}"#,
    )
    .unwrap();
    let s = DatasetSpec::from_json_file(&p).unwrap();
    assert_eq!(s.format, DatasetFormat::Rope3d);
    assert_eq!(
        s.rope3d_protocol,
        cobev_data::formats::rope3d::Rope3dProtocol::Heterologous
    );
    assert_eq!(s.dair_labels, LabelSource::VirtualLidar);
    assert_eq!(s.split, "val");
    assert!(!s.load_points);
    std::fs::write(
        &p,
        "{\"format\": \"dair\", \"root\": \"x\",\n \"splt\": \"train\"}",
    )
    .unwrap();
    let e = DatasetSpec::from_json_file(&p).unwrap_err().to_string();
    assert!(e.contains("spec.json:2") && e.contains("splt"), "{e}");
    std::fs::write(&p, r#"{"format": "nuscenes", "root": "x"}"#).unwrap();
    let e = DatasetSpec::from_json_file(&p).unwrap_err().to_string();
    assert!(e.contains("spec.json:1") && e.contains("dair"), "{e}");
}
