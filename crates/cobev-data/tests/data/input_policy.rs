//! Issue 12 regression corpus: each bad input the issue lists (and a few neighbours) ends in an
//! error naming the file (and line or field), the value and the allowed range — never a panic,
//! an abort or a silently wrong result. The policy itself: data-specs/README.md, "Input policy".

use std::path::Path;
use std::time::Instant;

use cobev_data::error::{read_capped, read_text};
use cobev_data::formats::dair;
use cobev_data::formats::kitti;
use cobev_data::formats::kitti_layout::{read_id_list, KittiLayout};
use cobev_data::formats::pcd;
use cobev_data::formats::rope3d;

use crate::{has, write, ROW};

const P2: &str = "P2: 2181.246 0 958.213 0 0 2176.518 542.871 0 0 0 1 0\n";

// --- intrinsics ------------------------------------------------------------------------------

#[test]
fn dair_cam_k_with_tiny_focal_is_rejected_at_read_time() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("calib/camera_intrinsic/000000.json");
    write(
        &p,
        r#"{"cam_D": [0, 0, 0, 0, 0], "cam_K": [1e-300, 0, 958.2, 0, 1e-300, 542.9, 0, 0, 1]}"#,
    );
    has(
        dair::read_intrinsic(&p),
        &["000000.json", "field `cam_K`", "fx = 1e-300", "1..=1000000"],
    );
    // Negative focal, a singular bottom row: the same kind of error.
    write(&p, r#"{"cam_K": [-5, 0, 958.2, 0, 2000, 542.9, 0, 0, 1]}"#);
    has(dair::read_intrinsic(&p), &["cam_K", "fx = -5"]);
    write(
        &p,
        r#"{"cam_K": [2000, 0, 958.2, 0, 2000, 542.9, 0, 1, 0]}"#,
    );
    has(dair::read_intrinsic(&p), &["cam_K", "bottom row"]);
    // A normal camera still reads.
    write(
        &p,
        r#"{"cam_K": [2181.246, 0, 958.213, 0, 2176.518, 542.871, 0, 0, 1]}"#,
    );
    dair::read_intrinsic(&p).unwrap();
}

#[test]
fn kitti_p2_with_tiny_focal_is_rejected_at_read_time() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("calib/000000.txt");
    write(
        &p,
        format!(
            "P0: {}\nP2: 1e-300 0 958.2 0 0 1e-300 542.9 0 0 0 1 0\n",
            P2[4..].trim()
        ),
    );
    has(
        kitti::read_calib(&p),
        &["000000.txt:2", "`P2`", "fx = 1e-300", "1..=1000000"],
    );
    has(rope3d::read_k(&p), &["000000.txt:2", "fx = 1e-300"]);
    write(&p, P2);
    assert!(kitti::read_calib(&p).is_ok());
}

#[test]
fn principal_point_must_fit_the_image() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("calib/tok.txt");
    write(&p, P2);
    // K of a 1920×1080 camera with a 192×108 image.
    has(
        rope3d::read_k_for_image(&p, (192, 108)),
        &["tok.txt", "cx = 958.213", "192×108"],
    );
    rope3d::read_k_for_image(&p, (1920, 1080)).unwrap();
    // The image two and four times as wide and high as the K describes (issue 24).
    for (w, h) in [(3840, 2160), (7680, 4320)] {
        has(
            rope3d::read_k_for_image(&p, (w, h)),
            &["tok.txt", "cx = 958.213", &format!("{w}×{h}")],
        );
    }
    // A KITTI export: the calib with a wrong image size.
    let root = dir.path().join("kitti");
    write(
        &root.join("training/calib/000000.txt"),
        format!("{P2}Tr_velo_to_cam: 0 -1 0 0 0 0 -1 6 1 0 0 0\n"),
    );
    std::fs::create_dir_all(root.join("training/label_2")).unwrap();
    let k = KittiLayout::open(&root).unwrap();
    has(
        k.calib_for_image("000000", (100, 50)),
        &["000000.txt", "cx = 958.213", "100×50"],
    );
    k.calib_for_image("000000", (1920, 1080)).unwrap();
    // Without a real image size (a placeholder), nothing is compared.
    k.calib_with_image_size("000000", (1, 1)).unwrap();
}

// --- PCD headers -----------------------------------------------------------------------------

fn pcd_header(points: &str, width: &str, height: &str, data: &str) -> Vec<u8> {
    format!(
        "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n\
         WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
    )
    .into_bytes()
}

#[test]
fn pcd_counts_are_checked_against_the_file_before_allocating() {
    let t = Instant::now();
    let big = "4000000000000000000";
    for data in ["ascii", "binary", "binary_compressed"] {
        let mut b = pcd_header(big, big, "1", data);
        b.extend_from_slice(&[0u8; 64]);
        has(
            pcd::parse_pcd(&b, "big.pcd"),
            &["big.pcd", "announces 4000000000000000000 points"],
        );
    }
    // WIDTH × HEIGHT overflows usize.
    let b = pcd_header("1", "4294967296", "4294967297", "binary");
    has(pcd::parse_pcd(&b, "wh.pcd"), &["wh.pcd", "overflows"]);
    // A 300 KB file claiming 4e9 points.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.pcd");
    let mut b = pcd_header("4000000000", "4000000000", "1", "binary");
    b.resize(300_000, 0);
    write(&p, &b);
    has(
        pcd::read_pcd(&p),
        &["v.pcd", "4000000000 points of 16 bytes", "bytes of data"],
    );
    // binary_compressed announcing more than LZF can expand to.
    let mut b = pcd_header("100000000", "100000000", "1", "binary_compressed");
    b.extend_from_slice(&8u32.to_le_bytes());
    b.extend_from_slice(&1_600_000_000u32.to_le_bytes());
    b.extend_from_slice(&[0u8; 8]);
    has(
        pcd::parse_pcd(&b, "c.pcd"),
        &["c.pcd", "announces 100000000 points"],
    );
    // COUNT 0 and a COUNT making an absurd point size.
    let b = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 0\nWIDTH 1\nDATA ascii\n1 2\n";
    has(
        pcd::parse_pcd(b, "z.pcd"),
        &["z.pcd:6", "field `z`: COUNT 0"],
    );
    let b = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 4611686018427387904\nWIDTH 1\nDATA binary\n";
    has(
        pcd::parse_pcd(b, "n.pcd"),
        &["n.pcd:6", "field `z`", "larger than"],
    );
    assert!(t.elapsed().as_secs() < 5, "took {:?}", t.elapsed());
}

// --- files read whole ------------------------------------------------------------------------

#[test]
fn files_over_the_cap_are_errors_not_allocations() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("label_2/000000.txt");
    write(&p, ROW);
    // A sparse 8 GiB file: refused from its size, before reading.
    let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
    f.set_len(8 << 30).unwrap();
    drop(f);
    let t = Instant::now();
    has(
        kitti::read_labels(&p),
        &["000000.txt", "8589934592 bytes", "67108864-byte cap"],
    );
    has(pcd::read_points(&p), &["000000.txt", "268435456-byte cap"]);
    has(
        cobev_data::formats::image_io::read_rgb(&p),
        &["000000.txt", "268435456-byte cap"],
    );
    assert!(t.elapsed().as_secs() < 2);
    // A small explicit cap.
    let q = dir.path().join("q.txt");
    write(&q, "0123456789");
    assert_eq!(read_capped(&q, 10).unwrap().len(), 10);
    has(read_capped(&q, 9), &["q.txt", "10 bytes", "9-byte cap"]);
}

/// A device is refused before a byte is read (it would be read up to the cap, or forever
/// by a reader without one); a regular file over the cap is refused by its size.
#[cfg(unix)]
#[test]
fn dev_zero_is_refused_and_big_files_stop_at_the_cap() {
    let p = Path::new("/dev/zero");
    if p.exists() {
        has(read_capped(p, 1 << 20), &["/dev/zero", "character device"]);
        has(read_text(p), &["/dev/zero", "character device"]);
        has(
            kitti::read_labels(p),
            &["/dev/zero", "expected a regular file"],
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.txt");
    write(&big, vec![b'0'; (1 << 20) + 1]);
    has(
        read_capped(&big, 1 << 20),
        &["big.txt", "over the 1048576-byte cap"],
    );
    assert_eq!(read_capped(&big, 2 << 20).unwrap().len(), (1 << 20) + 1);
}

// --- unique ids ------------------------------------------------------------------------------

#[test]
fn duplicate_ids_in_split_files_name_both_places() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("split.json");
    write(
        &s,
        r#"{"train": ["000000"], "val": ["000001", "000002", "000001"]}"#,
    );
    has(
        dair::read_splits(&s),
        &["split.json", "split `val`", "`000001`", "entries 0 and 2"],
    );
    let l = dir.path().join("ImageSets/val.txt");
    write(&l, "000001\n000002\n\n000001\n");
    has(
        read_id_list(&l),
        &["val.txt:4", "`000001`", "first on line 1"],
    );
    write(&l, "000001\n000002\n");
    assert_eq!(read_id_list(&l).unwrap().len(), 2);
}

// --- paths in index files --------------------------------------------------------------------

#[test]
fn data_info_paths_must_stay_inside_the_root() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(dair::DATA_INFO);
    for (rec, field) in [
        (r#"{"image_path": "../../x/000000.jpg"}"#, "image_path"),
        (r#"{"image_path": "/etc/000000.jpg"}"#, "image_path"),
        (
            r#"{"image_path": "image/000000.jpg", "label_camera_path": "label/../../outside.json"}"#,
            "label_camera_path",
        ),
        (
            r#"{"image_path": "image/000000.jpg", "calib_camera_intrinsic_path": "/tmp/k.json"}"#,
            "calib_camera_intrinsic_path",
        ),
    ] {
        write(&p, format!("[{rec}]"));
        has(
            dair::DairDataset::open(dir.path()),
            &[
                "data_info.json",
                "record 0",
                field,
                "outside the dataset root",
            ],
        );
    }
    // `..` that stays inside is fine.
    write(&p, r#"[{"image_path": "image/../image/000000.jpg"}]"#);
    dair::DairDataset::open(dir.path()).unwrap();
}

// --- labels ----------------------------------------------------------------------------------

#[test]
fn negative_or_absurd_label_values_name_file_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("label_2/000007.txt");
    // h < 0.
    write(
        &p,
        format!("{ROW}\n{}\n", ROW.replace(" 1.0505 ", " -1.0505 ")),
    );
    has(
        kitti::read_labels(&p),
        &["000007.txt:2", "field `h`", "-1.0505", "0..=100"],
    );
    // An absurd location.
    write(&p, ROW.replace(" 23.8995 ", " 1e300 "));
    has(
        kitti::read_labels(&p),
        &["000007.txt:1", "field `z`", "1e300"],
    );
    // An absurd angle and 2D box.
    write(&p, ROW.replace(" 4.6621", " 1e9"));
    has(kitti::read_labels(&p), &["000007.txt:1", "field `ry`"]);
    write(&p, ROW.replace(" 970.65 ", " -1e12 "));
    has(kitti::read_labels(&p), &["000007.txt:1", "field `x1`"]);
    // KITTI's DontCare placeholder is accepted.
    write(
        &p,
        "DontCare -1 -1 -10 878.82 85.29 932.12 119.71 -1 -1 -1 -1000 -1000 -1000 -10\n",
    );
    assert_eq!(kitti::read_labels(&p).unwrap().len(), 1);

    // DAIR label JSON.
    let j = dir.path().join("label/camera/000007.json");
    let obj = |h: &str, x: &str| {
        format!(
            r#"{{"type": "Car", "truncated_state": 0, "occluded_state": 0, "alpha": 0.5,
            "2d_box": {{"xmin": 1, "ymin": 2, "xmax": 30, "ymax": 40}},
            "3d_dimensions": {{"h": {h}, "w": 1.8, "l": 4.2}},
            "3d_location": {{"x": {x}, "y": 1, "z": -5}}, "rotation": 0.3}}"#
        )
    };
    write(&j, format!("[{}, {}]", obj("1.5", "20"), obj("-2", "20")));
    has(
        dair::read_objects(&j),
        &[
            "000007.json",
            "object 1",
            "3d_dimensions.h",
            "-2",
            "0..=100",
        ],
    );
    write(&j, format!("[{}]", obj("1.5", "1e30")));
    has(
        dair::read_objects(&j),
        &["object 0", "3d_location.x", "1e30"],
    );
    write(&j, format!("[{}]", obj("1.5", "20")));
    assert_eq!(dair::read_objects(&j).unwrap().len(), 1);
    // A zero-size 3-D box or an inverted 2-D box can never be matched (issue 24).
    write(&j, format!("[{}, {}]", obj("1.5", "20"), obj("0", "20")));
    has(
        dair::read_objects(&j),
        &[
            "000007.json",
            "object 1",
            "3d_dimensions.h",
            "every dimension > 0",
        ],
    );
    write(
        &j,
        format!(
            "[{}]",
            obj("1.5", "20").replace(r#""xmax": 30"#, r#""xmax": -3"#)
        ),
    );
    has(
        dair::read_objects(&j),
        &["object 0", "2d_box.xmax", "2d_box.xmin", "inverted"],
    );
}

/// Ground-truth rows whose boxes no detector could match are errors naming the file and line;
/// Rope3D's 2-D-only rows (every 3-D field 0) and predictions of any size stay accepted.
#[test]
fn zero_size_and_inverted_ground_truth_boxes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("label_2/000005.txt");
    let row = "car 0 0 4.6186 970.65 592.09 1233.72 874.64 1.0505 1.8402 4.3969 1.0406 1.8877 23.8995 4.6621";
    write(&p, format!("{row}\n{}\n", row.replace("1.8402", "0")));
    has(
        kitti::read_labels(&p),
        &["000005.txt:2", "field `w`", "every dimension > 0"],
    );
    write(
        &p,
        format!(
            "{}\n",
            row.replace("970.65 592.09 1233.72", "1233.72 592.09 970.65")
        ),
    );
    has(
        kitti::read_labels(&p),
        &["000005.txt:1", "`x2`", "`x1`", "inverted"],
    );
    // The real Rope3D frame's 2-D-only rows, and a prediction of size 0.
    write(
        &p,
        format!(
            "trafficcone 0 0 0 1489.28415375 110.815971257 1502.10682403 132.689938202 0 0 0 0.0 0.0 0.0 0.0\n{} 0.9\n",
            row.replace("1.0505 1.8402 4.3969", "0 0 0")
        ),
    );
    assert_eq!(kitti::read_labels(&p).unwrap().len(), 2);
}
