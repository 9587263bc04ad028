//! Malformed inputs are errors that name the file (and the line or field), never panics.

use std::path::Path;

use cobev_data::dataset::{Dataset, DatasetFormat, DatasetSpec};
use cobev_data::formats::dair;
use cobev_data::formats::image_io;
use cobev_data::formats::kitti;
use cobev_data::formats::kitti_layout::KittiLayout;
use cobev_data::formats::pcd;
use cobev_data::formats::rope3d::{self, Rope3dDataset};

use crate::{has, write, ROW};

#[test]
fn truncated_label_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("label_2/000003.txt");
    write(&p, format!("{ROW}\n{}\n", &ROW[..40]));
    has(
        kitti::read_labels(&p),
        &["000003.txt:2", "expected 15 fields"],
    );
}

#[test]
fn non_numeric_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("label_2/000004.txt");
    write(
        &p,
        format!("{ROW}\n{ROW}\n{}\n", ROW.replace("23.8995", "2e")),
    );
    has(
        kitti::read_labels(&p),
        &["000004.txt:3", "field `z`", "`2e`"],
    );
}

#[test]
fn missing_calib_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write(&root.join("training/label_2/000000.txt"), ROW);
    std::fs::create_dir_all(root.join("training/calib")).unwrap();
    let k = KittiLayout::open(root).unwrap();
    has(
        k.calib_with_image_size("000000", (10, 10)),
        &["calib/000000.txt"],
    );
    // Rope3D: a label without its calib.
    let r = dir.path().join("rope");
    write(&r.join("label_2/tok.txt"), ROW);
    let ds = Rope3dDataset::open(&r).unwrap();
    has(
        ds.calib_with_image_size("tok", (10, 10)),
        &["calib/tok.txt"],
    );
    // DAIR: a frame whose intrinsics are missing.
    let d = dir.path().join("dair");
    dair::write_data_info(
        d.join(dair::DATA_INFO),
        &[dair::DataInfoRecord::standard("000001")],
    )
    .unwrap();
    let ds = dair::DairDataset::open(&d).unwrap();
    has(
        ds.calib_with_image_size("000001", (10, 10)),
        &["camera_intrinsic/000001.json"],
    );
}

#[test]
fn nan_in_a_matrix() {
    let dir = tempfile::tempdir().unwrap();
    // KITTI calib txt.
    let p = dir.path().join("calib/000000.txt");
    write(&p, "P2: 2763.18 0 970.57 0 0 2946.60 nan 0 0 0 1 0\n");
    has(
        kitti::read_calib(&p),
        &["000000.txt:1", "P2[6]", "not finite"],
    );
    // DAIR intrinsics (string NaN) and extrinsics (string nan in the rotation).
    let p = dir.path().join("calib/camera_intrinsic/000000.json");
    write(
        &p,
        r#"{"cam_D": [0, 0, 0, 0, 0], "cam_K": [2000, 0, 960, 0, "NaN", 540, 0, 0, 1]}"#,
    );
    has(
        dair::read_intrinsic(&p),
        &["000000.json", "cam_K[4]", "not finite"],
    );
    let p = dir.path().join("calib/virtuallidar_to_camera/000000.json");
    write(
        &p,
        r#"{"rotation": [[1, 0, 0], [0, "nan", 0], [0, 0, 1]], "translation": [[0], [0], [1]]}"#,
    );
    has(
        dair::read_extrinsic(&p),
        &["000000.json", "rotation[1][1]", "not finite"],
    );
    // A bare NaN token is not JSON at all: a parse error with the line.
    write(
        &p,
        "{\"rotation\": [[1, 0, 0],\n [0, NaN, 0], [0, 0, 1]], \"translation\": [0, 0, 1]}",
    );
    has(dair::read_extrinsic(&p), &["000000.json:2", "invalid JSON"]);
    // denorm.
    let p = dir.path().join("denorm/tok.txt");
    write(&p, "-0.01 -0.97 NaN 7.0");
    has(
        rope3d::read_denorm(&p),
        &["tok.txt:1", "field `c`", "not finite"],
    );
    // Rope3D extrinsics yaml.
    let p = dir.path().join("extrinsics/tok.yaml");
    write(
        &p,
        "transform:\n  translation: {x: 1, y: 2, z: .nan}\n  rotation: {w: 1, x: 0, y: 0, z: 0}\n",
    );
    has(
        rope3d::read_extrinsics(&p),
        &["tok.yaml", "transform.translation.z", "not finite"],
    );
}

#[test]
fn corrupt_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 7]));
    let good = image_io::encode_rgb(&img, image_io::Encoding::Jpeg(90), "x.jpg").unwrap();
    // The JPEG header survives, the entropy-coded data is cut off half-way.
    let p = dir.path().join("image/000000.jpg");
    write(&p, &good[..good.len() / 2]);
    has(image_io::read_rgb(&p), &["000000.jpg", "corrupt image"]);
    // Only the SOI marker.
    write(&p, [0xFF, 0xD8, 0xFF]);
    has(image_io::read_rgb(&p), &["000000.jpg"]);
    // Random bytes.
    write(&p, [0x13u8; 200]);
    has(image_io::read_rgb(&p), &["000000.jpg", "not an image"]);
    // A truncated PNG fails in the decoder.
    let png = image_io::encode_rgb(&img, image_io::Encoding::Png, "x.png").unwrap();
    write(&p, &png[..png.len() - 20]);
    has(image_io::read_rgb(&p), &["000000.jpg", "corrupt image"]);
}

#[test]
fn missing_image() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write(&root.join("label_2/tok.txt"), ROW);
    write(
        &root.join("calib/tok.txt"),
        "P2: 2000 0 960 0 0 2000 540 0 0 0 1 0",
    );
    write(&root.join("denorm/tok.txt"), "0 -1 0 6");
    let ds = Dataset::open(&DatasetSpec::new(DatasetFormat::Rope3d, root, "all")).unwrap();
    has(ds.load(0), &["image_2/tok.jpg", "image not found"]);
    has(image_io::read_rgb(root.join("nope.png")), &["nope.png"]);
}

#[test]
fn bad_pcd_header() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("velodyne/000000.pcd");
    let cases: [(&str, &[&str]); 6] = [
        // SIZE has fewer entries than FIELDS.
        (
            "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4\nTYPE F F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3 4\n",
            &["000000.pcd:7", "SIZE 3"],
        ),
        // An unknown key.
        ("VERSION 0.7\nFIELDS x y z\nSIZES 4 4 4\n", &["000000.pcd:3", "unknown header key"]),
        // A non-integer WIDTH.
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH many\n", &["000000.pcd:4", "WIDTH"]),
        // No DATA line.
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\n", &["000000.pcd", "no DATA line"]),
        // No z field.
        (
            "FIELDS x y intensity\nSIZE 4 4 4\nTYPE F F F\nWIDTH 0\nDATA binary\n",
            &["000000.pcd", "no `z` field"],
        ),
        // Binary data shorter than announced.
        (
            "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nDATA binary\n123456789",
            &["000000.pcd", "truncated"],
        ),
    ];
    for (text, needles) in cases {
        write(&p, text);
        has(pcd::read_pcd(&p), needles);
    }
    // binary_compressed with a corrupt LZF stream.
    let mut b = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA binary_compressed\n".to_vec();
    b.extend_from_slice(&2u32.to_le_bytes());
    b.extend_from_slice(&12u32.to_le_bytes());
    b.extend_from_slice(&[0xE0, 0x05]);
    write(&p, &b);
    has(pcd::read_pcd(&p), &["000000.pcd", "binary_compressed"]);
    // A .bin whose size is not a multiple of 16 bytes.
    let q = dir.path().join("velodyne/000001.bin");
    write(&q, [0u8; 20]);
    has(pcd::read_bin(&q), &["000001.bin", "multiple of 16"]);
}

#[test]
fn bad_dair_files() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(dair::DATA_INFO);
    write(
        &p,
        r#"[{"image_path": "image/000000.jpg"}, {"pointcloud_path": "v.pcd"}]"#,
    );
    has(
        dair::read_data_info(&p),
        &["data_info.json", "record 1", "image_path"],
    );
    write(
        &p,
        r#"[{"image_path": "image/000000.jpg"}, {"image_path": "x/000000.png"}]"#,
    );
    has(
        dair::DairDataset::open(dir.path()),
        &["data_info.json", "both have frame id `000000`"],
    );
    let s = dir.path().join("split.json");
    write(&s, r#"{"train": ["000000", 1]}"#);
    has(dair::read_splits(&s), &["split.json:1"]);
    let e = dir.path().join("e.json");
    write(
        &e,
        r#"{"rotation": [[1, 0, 0], [0, 1, 0]], "translation": [[0], [0], [0]]}"#,
    );
    has(dair::read_extrinsic(&e), &["e.json", "rotation", "3×3"]);
}

/// Runs `f` on another thread and fails the test if it has not returned within 20 s: a reader
/// that opens a FIFO blocks until some writer comes, which would otherwise hang the suite.
fn within_20s<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(std::time::Duration::from_secs(20))
        .expect("the reader hung (it opened a special file)")
}

#[cfg(unix)]
#[test]
fn special_files_in_place_of_inputs_are_refused_without_opening_them() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("calib.txt");
    cobev_testkit::mkfifo(&fifo);
    let loop_a = dir.path().join("loop_a");
    std::os::unix::fs::symlink(dir.path().join("loop_b"), &loop_a).unwrap();
    std::os::unix::fs::symlink(&loop_a, dir.path().join("loop_b")).unwrap();
    let folder = dir.path().join("folder.png");
    std::fs::create_dir(&folder).unwrap();
    let cases: Vec<(std::path::PathBuf, &str)> = vec![
        (fifo.clone(), "FIFO"),
        ("/dev/zero".into(), "character device"),
        (folder.clone(), "folder"),
        (loop_a.clone(), "loop_a"),
    ];
    for (p, why) in cases {
        let q = p.clone();
        let text = within_20s(move || cobev_data::error::read_text(&q).map(|_| ()));
        has(text, &[&p.display().to_string(), why]);
        let q = p.clone();
        let img = within_20s(move || image_io::read_rgb(&q).map(|_| ()));
        has(img, &[&p.display().to_string()]);
        let q = p.clone();
        let size = within_20s(move || image_io::image_size(&q).map(|_| ()));
        has(size, &[&p.display().to_string()]);
        let q = p.clone();
        let calib = within_20s(move || kitti::read_calib(&q).map(|_| ()));
        has(calib, &[&p.display().to_string()]);
    }
}

/// Calibrations that are not cameras (issue 24's campaign): each an error naming the file,
/// the line or field and the rule.
#[test]
fn calibrations_that_are_not_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let p2 = "P2: 2181.246 0 958.213 0 0 2176.518 542.871 0 0 0 1 0\n";
    let tr = |r: [f64; 9], t: [f64; 3]| {
        format!(
            "Tr_velo_to_cam: {} {} {} {} {} {} {} {} {} {} {} {}\n",
            r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2]
        )
    };
    let axes = [0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0];
    let scaled = axes.map(|v| v * 3.0);
    let mut mirrored = axes;
    mirrored[0..3].copy_from_slice(&[0.0, 1.0, 0.0]);
    let cases = [
        (
            format!("{p2}{}", tr(scaled, [0.0, 6.5, 0.0])),
            "not a rotation",
        ),
        (format!("{p2}{}", tr(mirrored, [0.0, 6.5, 0.0])), "det = -1"),
        (
            format!("{p2}{}", tr(axes, [0.0, 1e300, 0.0])),
            "translation 1e300",
        ),
        (format!("{p2}R0_rect: 0 0 0 0 0 0 0 0 0\n"), "R0_rect"),
        (
            format!("{p2}R0_rect: 2 0 0 0 2 0 0 0 2\n"),
            "not a rotation",
        ),
        (
            format!("{p2}P2: 2000 0 960 0 0 2000 540 0 0 0 1 0\n"),
            "given twice",
        ),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let p = dir.path().join(format!("calib{i}.txt"));
        write(&p, text);
        has(kitti::read_calib(&p), &[&format!("calib{i}.txt:"), needle]);
    }
    // A DAIR extrinsic 1e300 m away.
    let e = dir.path().join("virtuallidar_to_camera/000000.json");
    write(
        &e,
        r#"{"rotation": [[0, -1, 0], [0, 0, -1], [1, 0, 0]], "translation": [[0], [6.5], [1e300]]}"#,
    );
    has(
        dair::read_extrinsic(&e),
        &["000000.json", "translation", "1e300"],
    );
    // Rope3D ground planes: vertical, a 1e-8 normal (camera 5e8 m up), a 1e300 offset; the real
    // frame's plane passes.
    for (i, (text, needle)) in [
        ("0.0 0.0 -1.0 7.0", "tilted 90.0°"),
        ("-1e-10 -1e-8 -2e-9 5.0", "above the ground"),
        ("-0.0109 -0.9771 -0.2124 1e300", "above the ground"),
    ]
    .iter()
    .enumerate()
    {
        let p = dir.path().join(format!("denorm{i}.txt"));
        write(&p, text);
        has(
            rope3d::read_denorm(&p),
            &[&format!("denorm{i}.txt:1"), needle],
        );
    }
    let p = dir.path().join("denorm_ok.txt");
    write(&p, "-0.01091203 -0.9771157 -0.2124285 7.0043797493");
    assert!(rope3d::read_denorm(&p).is_ok());
}

#[test]
fn configs_must_be_json_objects_and_class_lists_sets() {
    use cobev_data::augmentation::augment::AugmentConfig;
    let p = Path::new("aug.json");
    for (text, found) in [("[]", "an array"), ("3", "a number"), ("null", "null")] {
        has(
            AugmentConfig::from_json(text, p),
            &["aug.json", "expected a JSON object", found],
        );
    }
    assert!(AugmentConfig::from_json("{}", p).is_ok());
    let classes = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let e =
        cobev_data::dataset::check_class_list(&classes(&["car", "pedestrian", "car"])).unwrap_err();
    assert!(
        e.contains("`car` twice") && e.contains("entries 0 and 2"),
        "{e}"
    );
    assert!(cobev_data::dataset::check_class_list(&[]).is_err());
    assert!(cobev_data::dataset::check_class_list(&classes(&["car", "pedestrian"])).is_ok());
}

/// Writes a one-frame DAIR-V2X-I layout (frame `000001`, a 64×36 image) whose camera labels
/// have the given class names.
fn write_dair_frame(root: &Path, kinds: &[&str]) {
    use cobev_data::formats::dair::{DairFrameFiles, DairObject};
    use cobev_data::frames::{CameraCalib, EgoBox, Vec3};
    let calib = CameraCalib::roadside(
        nalgebra::Matrix3::new(72.8, 0.0, 31.4, 0.0, 77.6, 18.1, 0.0, 0.0, 1.0),
        (64, 36),
        Vec3::new(0.1, 0.3, 5.9),
        1.7f64.to_radians(),
        11.0f64.to_radians(),
        0.0,
    );
    let b = EgoBox {
        center: Vec3::new(30.0, 1.0, -1.1),
        l: 4.4,
        w: 1.8,
        h: 1.5,
        yaw: 0.3,
    };
    let objs = kinds
        .iter()
        .map(|k| DairObject::from_ego_box(k, &b, [10.0, 10.0, 20.0, 20.0], 0.1))
        .collect();
    let f = DairFrameFiles::standard("000001", &calib, objs);
    f.write(root).unwrap();
    dair::write_data_info(root.join(dair::DATA_INFO), std::slice::from_ref(&f.record)).unwrap();
    image_io::write_rgb(
        root.join(&f.record.image_path),
        &image::RgbImage::new(64, 36),
    )
    .unwrap();
}

/// A class name the dataset's class map neither maps nor ignores (a typo such as `"Car "`, or
/// a class of another dataset) is an error naming the label file and the object, not an
/// object silently dropped from training (issue 24). Names the map ignores on purpose stay
/// dropped.
#[test]
fn unknown_class_names_in_labels_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let write_frame = |kinds: &[&str]| write_dair_frame(root, kinds);
    let load = || Dataset::open(&DatasetSpec::new(DatasetFormat::Dair, root, "all"))?.load(0);
    write_frame(&["Car", "TrafficCone", "Pedestrian"]);
    let s = load().unwrap();
    let ids: Vec<Option<usize>> = s.objects.iter().map(|o| o.class_id).collect();
    assert_eq!(
        ids,
        [Some(0), Some(9), Some(8)],
        "dair-train over the nuScenes names"
    );
    for bad in ["Car ", "Dragon"] {
        write_frame(&["Car", bad]);
        has(
            load(),
            &[
                "label/camera/000001.json",
                "object 1",
                &format!("class `{bad}`"),
                "`dair-train`",
                "ignore",
            ],
        );
    }

    // A KITTI-row layout (Rope3D): the error names the row; the map's own ignores pass.
    let rope = root.join("rope");
    let row = |kind: &str| ROW.replacen("car", kind, 1);
    write(
        &rope.join("label_2/tok.txt"),
        format!("{}\n{}\n", row("unknown_unmovable"), row("car")),
    );
    write(
        &rope.join("calib/tok.txt"),
        "P2: 2000 0 960 0 0 2000 540 0 0 0 1 0",
    );
    write(&rope.join("denorm/tok.txt"), "0 -1 0 6");
    image_io::write_rgb(
        rope.join("image_2/tok.jpg"),
        &image::RgbImage::new(1920, 1080),
    )
    .unwrap();
    let rope_ds = || Dataset::open(&DatasetSpec::new(DatasetFormat::Rope3d, &rope, "all"));
    let s = rope_ds().unwrap().load(0).unwrap();
    assert_eq!(s.objects[0].class_id, None);
    assert_eq!(s.objects[1].class_id, Some(0));
    write(
        &rope.join("label_2/tok.txt"),
        format!("{}\n{}\n", row("car"), row("Dragon")),
    );
    has(
        rope_ds().unwrap().load(0),
        &[
            "label_2/tok.txt",
            "row 2",
            "class `Dragon`",
            "`rope3d-train`",
        ],
    );

    // A JSON map may ignore names of its own.
    let map = root.join("map.json");
    write(
        &map,
        r#"{"name": "mine", "map": {"Car": "car"}, "ignore": ["DRAGON"]}"#,
    );
    let mut spec = DatasetSpec::new(DatasetFormat::Rope3d, &rope, "all");
    spec.class_map = Some(map.display().to_string());
    let s = Dataset::open(&spec).unwrap().load(0).unwrap();
    assert_eq!(s.objects[0].class_id, Some(0));
    assert_eq!(s.objects[1].class_id, None);
}

/// With the lifting supervised, a depth map or LiDAR cloud that is there but not a readable
/// file is an error naming it, not a frame trained without supervision (issue 24).
#[cfg(unix)]
#[test]
fn unreadable_depth_supervision_is_an_error_naming_the_file() {
    use cobev_data::sample::DepthSource;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write_dair_frame(root, &["Car"]);
    let load = |src: DepthSource| {
        let mut spec = DatasetSpec::new(DatasetFormat::Dair, root, "all");
        spec.depth_points = src;
        let ds = Dataset::open(&spec).unwrap();
        within_20s(move || ds.load(0).map(|s| s.depth_points.map(|p| p.len())))
    };
    // Neither a depth map nor a cloud: `auto` trains without (and warns), `lidar` refuses.
    assert_eq!(load(DepthSource::Auto).unwrap(), None);
    has(load(DepthSource::Lidar), &["velodyne/000001.pcd"]);
    has(load(DepthSource::DepthMap), &["depth/000001.png"]);
    let map = root.join("depth/000001.png");
    std::fs::create_dir_all(root.join("depth")).unwrap();
    let make: [(&str, &dyn Fn()); 4] = [
        ("folder", &|| std::fs::create_dir(&map).unwrap()),
        ("FIFO", &|| cobev_testkit::mkfifo(&map)),
        ("character device", &|| {
            std::os::unix::fs::symlink("/dev/zero", &map).unwrap()
        }),
        ("000001.png", &|| {
            std::os::unix::fs::symlink(&map, &map).unwrap()
        }),
    ];
    for (why, make) in make {
        make();
        for src in [DepthSource::Auto, DepthSource::DepthMap] {
            has(load(src), &["depth/000001.png", why]);
        }
        if map.is_dir() {
            std::fs::remove_dir(&map).unwrap();
        } else {
            std::fs::remove_file(&map).unwrap();
        }
    }
}
