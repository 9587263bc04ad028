//! The real Rope3D demo frame (rope3d-tools `show_tools/data_demo`) parses, and its geometry is
//! self-consistent: the denorm gives a 7 m camera, the labelled boxes stand on the plane, their
//! projections reproduce the labelled 2D boxes, and the extrinsics yaml agrees with the denorm.

use cobev_data::dataset::{DatasetFormat, DatasetSpec};
use cobev_data::formats::rope3d::{Rope3dDataset, Rope3dProtocol, Rope3dSplit};
use cobev_data::frames::{image_extent, transform_point, Vec3};
use cobev_testkit::fixtures::fixture_path;
use std::collections::BTreeMap;

const TOKEN: &str = "148711_yz2n151d20211124air_420_1637216135_1637217683_60_obstacle";

fn demo() -> Rope3dDataset {
    Rope3dDataset::open(fixture_path("real/rope3d-demo")).unwrap()
}

fn iou(a: [f64; 4], b: [f64; 4]) -> f64 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |r: [f64; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    inter / (area(a) + area(b) - inter)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[test]
fn labels_parse_with_the_documented_counts() {
    let ds = demo();
    assert_eq!(ds.tokens(), [TOKEN]);
    let labels = ds.labels(TOKEN).unwrap();
    assert_eq!(labels.len(), 48);
    let two_d: Vec<&str> = labels
        .iter()
        .filter(|o| o.is_2d_only())
        .map(|o| o.kind.as_str())
        .collect();
    assert_eq!(two_d.len(), 4);
    assert_eq!(two_d.iter().filter(|k| **k == "trafficcone").count(), 3);
    assert_eq!(two_d.iter().filter(|k| **k == "motorcyclist").count(), 1);
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for o in &labels {
        *counts.entry(o.kind.as_str()).or_default() += 1;
    }
    let want: BTreeMap<&str, usize> = [
        ("car", 15),
        ("trafficcone", 21),
        ("unknown_unmovable", 4),
        ("motorcyclist", 3),
        ("cyclist", 2),
        ("pedestrian", 2),
        ("tricyclist", 1),
    ]
    .into_iter()
    .collect();
    assert_eq!(counts, want);
    let mut trunc: Vec<i64> = labels.iter().map(|o| o.truncated as i64).collect();
    trunc.sort();
    trunc.dedup();
    assert_eq!(trunc, [0, 1, 2]);
}

#[test]
fn camera_height_and_boxes_on_the_ground() {
    let ds = demo();
    let g = ds.denorm(TOKEN).unwrap();
    let h = g.camera_height();
    eprintln!(
        "camera height from denorm: {h:.4} m, pitch {:.2}°",
        g.pitch_down_deg()
    );
    assert!((h - 7.00).abs() <= 0.01, "{h}");
    let mut worst: f64 = 0.0;
    for (i, o) in ds.labels(TOKEN).unwrap().iter().enumerate() {
        let Some(b) = o.cam_box() else { continue };
        let d = g.signed_distance(&b.bottom);
        worst = worst.max(d.abs());
        assert!(
            d.abs() < 0.5,
            "row {} ({}): {d:.3} m off the plane",
            i + 1,
            o.kind
        );
    }
    eprintln!("largest bottom-centre distance from the ground plane: {worst:.3} m");
}

#[test]
fn projected_boxes_match_the_labelled_2d_boxes() {
    let ds = demo();
    let calib = ds.calib(TOKEN).unwrap();
    assert_eq!(calib.image_size, (1920, 1080));
    let g = ds.denorm(TOKEN).unwrap();
    let tilts = [
        ("rope3d_tilt", g.rope3d_tilt()),
        ("ground_tilt", calib.ground_tilt()),
    ];
    let mut medians = Vec::new();
    for (name, tilt) in &tilts {
        let mut ious = Vec::new();
        for o in ds.labels(TOKEN).unwrap() {
            let Some(b) = o.cam_box() else { continue };
            if o.truncated != 0.0 {
                continue;
            }
            let e = image_extent(&calib.k, &b.corners(tilt), calib.image_size).unwrap();
            ious.push(iou(e.clipped, o.bbox));
        }
        let m = median(ious.clone());
        let min = ious.iter().copied().fold(f64::INFINITY, f64::min);
        eprintln!(
            "{name}: {} untruncated 3D boxes, median 2D IoU {m:.4}, min {min:.4}",
            ious.len()
        );
        // Measured on this frame: rope3d_tilt median 0.966 (min 0.955), ground_tilt median
        // 0.991 (min 0.978). A wrong corner order, ry sign or tilt drops these far below 0.9.
        assert!(m >= 0.95, "{name}: median IoU {m}");
        assert!(min >= 0.9, "{name}: min IoU {min}");
        medians.push(m);
    }
    // The exact ground-aligned tilt fits the annotations better than the tools' approximation.
    assert!(medians[1] > medians[0]);
}

#[test]
fn extrinsics_agree_with_the_denorm() {
    let ds = demo();
    let x = ds.extrinsics(TOKEN).unwrap();
    assert_eq!(x.camera_id.as_deref(), Some("camera1"));
    assert_eq!(x.cross_ip.as_deref(), Some("2_101"));
    assert_eq!(x.frame_id.as_deref(), Some("world"));
    assert_eq!(x.child_frame_id.as_deref(), Some("camera1"));
    assert_eq!(x.lane_points.len(), 215);
    assert_eq!(x.hdmap_lanes.len(), 101);
    assert_eq!(x.hdmap_lanes[0].0, "lane1");
    assert!(
        (x.translation - Vec3::new(457493.7023270203, 4404792.188798549, 27.7483772585915)).norm()
            < 1e-9
    );
    let meta = |k: &str| x.meta.iter().find(|(n, _)| n == k).map(|(_, v)| v.as_str());
    assert_eq!(meta("ground_coeff_model"), Some("hdmap"));
    assert_eq!(meta("ground_coeff_num"), Some("2331"));
    let pitch = x.pitch_down_deg();
    let denorm_pitch = ds.denorm(TOKEN).unwrap().pitch_down_deg();
    eprintln!("camera z below horizontal: extrinsics {pitch:.3}°, denorm {denorm_pitch:.3}°");
    assert!((pitch - 12.6).abs() < 0.1, "{pitch}");
    assert!((pitch - denorm_pitch).abs() < 1.0);
    // The stored transform is camera → world: the camera centre maps to the translation.
    let c = transform_point(&x.cam2world(), &Vec3::zeros());
    assert!((c - x.translation).norm() < 1e-9);
    // The lane points lie below the camera by roughly its height above the road.
    let mean_z = x.lane_points.iter().map(|p| p.z).sum::<f64>() / x.lane_points.len() as f64;
    let drop = x.translation.z - mean_z;
    eprintln!("camera above the mean lane point: {drop:.2} m");
    assert!((drop - 7.0).abs() < 1.5, "{drop}");
}

#[test]
fn sample_of_the_demo_frame() {
    let mut spec = DatasetSpec::new(
        DatasetFormat::Rope3d,
        fixture_path("real/rope3d-demo"),
        "all",
    );
    spec.class_map = Some("rope3d-train".into());
    let ds = spec.open().unwrap();
    assert_eq!(ds.len(), 1);
    let s = ds.load(0).unwrap();
    assert_eq!(s.id, TOKEN);
    assert_eq!(s.image.dimensions(), (1920, 1080));
    assert_eq!(s.objects.len(), 48);
    assert_eq!(s.objects.iter().filter(|o| o.ego_box.is_none()).count(), 4);
    // unknown_unmovable is dropped by the map; cars are class 0 of the training list.
    assert!(s
        .objects
        .iter()
        .filter(|o| o.class_raw == "unknown_unmovable")
        .all(|o| o.class_id.is_none()));
    let car = &s.objects[2];
    assert_eq!(car.class_id, Some(0));
    let b = car.ego_box.unwrap();
    // datasets.md §2.1: the example car's ego bottom centre is (22.952, −0.992, 0.072).
    assert!((b.bottom_center() - Vec3::new(22.952, -0.992, 0.072)).norm() < 2e-3);
    // Heading: KITTI's (cos ry, 0, −sin ry) put on the ground by the exact tilt; in the Rope3D
    // ground frame that is ego yaw −π/2 − ry (BEVHeight's π/2 − ry is the reversed heading).
    let want = cobev_data::frames::wrap_angle(-std::f64::consts::FRAC_PI_2 - 4.66214995109);
    assert!(
        cobev_data::frames::wrap_angle(b.yaw - want).abs() < 1e-9,
        "{}",
        b.yaw
    );
    assert!((s.ground.camera_height() - 7.0044).abs() < 1e-3);
    // Homologous split of a single frame: 0 train (⌊0.7⌋), 1 val; heterologous: 1 train.
    let r = demo();
    assert_eq!(
        r.split(Rope3dProtocol::Homologous, Rope3dSplit::Train, 0)
            .len(),
        0
    );
    assert_eq!(
        r.split(Rope3dProtocol::Heterologous, Rope3dSplit::Train, 0)
            .len(),
        1
    );
}
