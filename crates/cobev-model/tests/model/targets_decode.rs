//! Heatmap/regression targets, decoding, circle NMS and the KITTI export (architecture.md §5,
//! geometry.md §9, protocol.md §1).

use candle_core::{Device, Tensor};
use cobev_data::formats::dair::alpha_bevheight;
use cobev_data::formats::kitti::{format_labels, parse_labels, Precision};
use cobev_data::frames::{image_extent, wrap_angle, CameraCalib, EgoBox, Vec3};
use cobev_model::config::{BoxConvention, DetectorConfig};
use cobev_model::head::centerpoint_head::{HeadOutput, TaskOutput};
use cobev_model::head::decode::{
    circle_nms, decode, to_kitti, Box2d, DecodeSpec, Detection, KittiExport,
};
use cobev_model::head::targets::{build_targets, GtObject, TargetSpec, Targets};

/// The R50 reference grid: 0.8 m cells, 128 × 128, head voxel 0.2 m with out_size_factor 4.
fn r50_like() -> DetectorConfig {
    let mut c = DetectorConfig::default();
    c.grid.x_bound[2] = 0.8;
    c.grid.y_bound[2] = 0.8;
    c.validate().unwrap();
    c
}

fn ego(x: f64, y: f64, z: f64, l: f64, w: f64, h: f64, yaw: f64) -> EgoBox {
    EgoBox {
        center: Vec3::new(x, y, z),
        l,
        w,
        h,
        yaw,
    }
}

fn gt(b: EgoBox, label: usize) -> GtObject {
    GtObject {
        ego_box: b,
        label,
        velocity: [0.0, 0.0],
    }
}

fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

#[test]
fn heatmap_peak_lands_on_the_box_centre_cell() {
    let cfg = r50_like();
    let spec = TargetSpec::from_config(&cfg);
    assert_eq!((spec.map_w, spec.map_h), (128, 128));
    // A car at x = 30.3 → 30.3/0.2/4 = 37.875 → column 37; y = −4.5 → 46.7/0.8 = 58.375 → row 58.
    let car = ego(30.3, -4.5, 0.8, 4.5, 1.9, 1.6, 0.7);
    let t = build_targets(&spec, &[vec![gt(car, 0)]]);
    let task = &t.tasks[0];
    let (h, w) = (t.map_h, t.map_w);
    let hm = &task.heatmap[..h * w];
    assert_eq!(argmax(hm), 58 * w + 37);
    assert_eq!(hm[58 * w + 37], 1.0);
    assert_eq!(hm.iter().filter(|&&v| v == 1.0).count(), 1);
    // The Gaussian decays symmetrically around the peak (radius ≥ min_radius 2).
    assert!(hm[58 * w + 38] > 0.0 && hm[58 * w + 38] < 1.0);
    assert_eq!(hm[58 * w + 38], hm[58 * w + 36]);
    assert_eq!(hm[57 * w + 37], hm[59 * w + 37]);
    assert_eq!(task.num_objects(), 1);
    assert_eq!(task.ind[0], (58 * w + 37) as u32);
    let row = &task.anno_box[..t.code_size];
    let expect = [
        0.875,
        0.375,
        0.8,
        4.5f32.ln(),
        1.9f32.ln(),
        1.6f32.ln(),
        0.7f32.sin(),
        0.7f32.cos(),
        0.0,
        0.0,
    ];
    for (a, e) in row.iter().zip(expect) {
        assert!((a - e).abs() < 1e-5, "{row:?} vs {expect:?}");
    }
    // Other tasks are empty.
    for other in &t.tasks[1..] {
        assert_eq!(other.num_objects(), 0);
        assert!(other.heatmap.iter().all(|&v| v == 0.0));
    }
}

#[test]
fn box_convention_swaps_the_footprint_channels() {
    let mut cfg = r50_like();
    let car = ego(30.3, -4.5, 0.8, 4.5, 1.9, 1.6, 0.7);
    let phys = build_targets(&TargetSpec::from_config(&cfg), &[vec![gt(car, 0)]]);
    cfg.box_convention = BoxConvention::ReferenceDxW;
    let quirk = build_targets(&TargetSpec::from_config(&cfg), &[vec![gt(car, 0)]]);
    let (p, q) = (&phys.tasks[0].anno_box, &quirk.tasks[0].anno_box);
    assert_eq!(p[3], q[4]);
    assert_eq!(p[4], q[3]);
    assert_eq!(p[6..8], q[6..8]);
    // The radius is symmetric in (w, l): identical heatmaps.
    assert_eq!(phys.tasks[0].heatmap, quirk.tasks[0].heatmap);
}

#[test]
fn border_boxes_are_clipped_and_truncation_keeps_cell_zero() {
    let cfg = r50_like();
    let spec = TargetSpec::from_config(&cfg);
    // x = −0.5 m: (−0.5)/0.8 = −0.625, truncated toward zero → column 0 (the reference keeps it).
    let edge = ego(-0.5, -51.0, 0.5, 4.0, 2.0, 1.5, 0.0);
    // Outside: x = −1.0 → −1.25 → column −1, dropped; and beyond the far edge.
    let out1 = ego(-1.0, 0.0, 0.5, 4.0, 2.0, 1.5, 0.0);
    let out2 = ego(150.0, 0.0, 0.5, 4.0, 2.0, 1.5, 0.0);
    // Zero width: no target.
    let flat = ego(50.0, 0.0, 0.5, 4.0, 0.0, 1.5, 0.0);
    let t = build_targets(
        &spec,
        &[vec![gt(edge, 0), gt(out1, 0), gt(out2, 0), gt(flat, 0)]],
    );
    let task = &t.tasks[0];
    assert_eq!(task.mask[..4], [1, 0, 0, 0]);
    assert_eq!(task.ind[0], 0);
    assert!((task.anno_box[0] + 0.625).abs() < 1e-6);
    assert_eq!(task.heatmap[0], 1.0);
    assert_eq!(task.num_peaks(), 1);
}

#[test]
fn objects_go_to_their_task_slots_in_class_order() {
    let cfg = r50_like();
    let spec = TargetSpec::from_config(&cfg);
    // Task 1 is [truck, construction_vehicle] (labels 1, 2); the reference groups by class.
    let cv = gt(ego(20.0, 0.0, 1.0, 6.0, 2.5, 3.0, 0.0), 2);
    let truck = gt(ego(40.0, 5.0, 1.0, 8.0, 2.5, 3.0, 0.0), 1);
    let unknown = gt(ego(60.0, 5.0, 1.0, 8.0, 2.5, 3.0, 0.0), 42);
    let t = build_targets(&spec, &[vec![cv, truck, unknown]]);
    let task = &t.tasks[1];
    assert_eq!(task.num_objects(), 2);
    // Slot 0 is the truck (class 0 of the task), slot 1 the construction vehicle.
    let w = t.map_w;
    assert_eq!(task.ind[0] as usize, 70 * w + 50);
    assert_eq!(task.ind[1] as usize, 64 * w + 25);
    // Channel 0 holds the truck's peak, channel 1 the construction vehicle's.
    let plane = t.map_h * w;
    assert_eq!(task.heatmap[70 * w + 50], 1.0);
    assert_eq!(task.heatmap[plane + 64 * w + 25], 1.0);
    let total: usize = t.tasks.iter().map(|t| t.num_objects()).sum();
    assert_eq!(total, 2, "a label outside every task gets no target");
}

/// Head outputs that reproduce the targets exactly: heatmap logits = logit(target), and every
/// regression map holds the target values at the object cells.
fn outputs_from_targets(t: &Targets, velocity: bool) -> HeadOutput {
    let dev = Device::Cpu;
    let (b, h, w, m, code) = (t.batch, t.map_h, t.map_w, t.max_objs, t.code_size);
    let tasks = t
        .tasks
        .iter()
        .map(|task| {
            let n = task.num_classes;
            let logits: Vec<f32> = task
                .heatmap
                .iter()
                .map(|&p| {
                    let p = p.clamp(1e-6, 1.0 - 1e-6);
                    (p / (1.0 - p)).ln()
                })
                .collect();
            let mut maps = vec![0f32; b * code * h * w];
            for slot in 0..b * m {
                if task.mask[slot] == 0 {
                    continue;
                }
                let (bi, cell) = (slot / m, task.ind[slot] as usize);
                for c in 0..code {
                    maps[(bi * code + c) * h * w + cell] = task.anno_box[slot * code + c];
                }
            }
            let maps = Tensor::from_vec(maps, (b, code, h, w), &dev).unwrap();
            let part = |lo: usize, n: usize| maps.narrow(1, lo, n).unwrap();
            TaskOutput {
                reg: part(0, 2),
                height: part(2, 1),
                dim: part(3, 3),
                rot: part(6, 2),
                vel: velocity.then(|| part(8, 2)),
                heatmap: Tensor::from_vec(logits, (b, n, h, w), &dev).unwrap(),
            }
        })
        .collect();
    HeadOutput { tasks }
}

fn sample_objects() -> Vec<Vec<GtObject>> {
    vec![
        vec![
            gt(ego(30.3, -4.5, 0.8, 4.5, 1.9, 1.6, 0.7), 0),
            gt(ego(55.1, 12.2, 1.6, 10.0, 2.6, 3.2, -2.9), 3),
            gt(ego(18.9, 3.3, 0.9, 0.6, 0.7, 1.75, 1.2), 8),
            gt(ego(22.2, -8.1, 0.8, 1.8, 0.6, 1.6, -0.3), 7),
        ],
        vec![
            gt(ego(80.7, -30.05, 1.0, 4.2, 1.8, 1.5, 3.1), 0),
            gt(ego(12.4, 25.6, 0.9, 0.5, 0.5, 1.7, 0.0), 8),
        ],
    ]
}

fn assert_same_boxes(dets: &[Detection], objs: &[GtObject]) {
    assert_eq!(dets.len(), objs.len(), "{dets:?}");
    for o in objs {
        let d = dets
            .iter()
            .find(|d| d.label == o.label)
            .unwrap_or_else(|| panic!("no detection of label {}", o.label));
        let (a, b) = (&d.ego_box, &o.ego_box);
        assert!((a.center - b.center).norm() < 1e-4, "{a:?} vs {b:?}");
        for (x, y) in [(a.l, b.l), (a.w, b.w), (a.h, b.h)] {
            assert!((x - y).abs() < 1e-5 * y.max(1.0), "{a:?} vs {b:?}");
        }
        assert!(wrap_angle(a.yaw - b.yaw).abs() < 1e-5, "{a:?} vs {b:?}");
        assert!(d.score > 0.999);
    }
}

#[test]
fn decoding_the_targets_returns_the_ground_truth_boxes() {
    for conv in [BoxConvention::Physical, BoxConvention::ReferenceDxW] {
        for velocity in [true, false] {
            let mut cfg = r50_like();
            cfg.box_convention = conv;
            cfg.head.velocity = velocity;
            if !velocity {
                cfg.loss.code_weights.truncate(8);
            }
            // Only the peaks (≈ 1) pass, so the Gaussian tails play no part.
            cfg.decode.score_threshold = 0.99;
            let objs = sample_objects();
            let t = build_targets(&TargetSpec::from_config(&cfg), &objs);
            let out = outputs_from_targets(&t, velocity);
            let dets = decode(&out, &DecodeSpec::from_config(&cfg)).unwrap();
            assert_eq!(dets.len(), 2);
            for (d, o) in dets.iter().zip(&objs) {
                assert_same_boxes(d, o);
                assert!(d.iter().all(|d| d.velocity.is_some() == velocity));
            }
        }
    }
}

#[test]
fn with_the_reference_thresholds_the_peak_survives_nms() {
    let cfg = r50_like();
    let objs = sample_objects();
    let t = build_targets(&TargetSpec::from_config(&cfg), &objs);
    let out = outputs_from_targets(&t, true);
    let dets = decode(&out, &DecodeSpec::from_config(&cfg)).unwrap();
    // Score > 0.1 lets the Gaussian tails through; circle NMS removes the tails within its
    // radius, and the highest-scoring box of each object is the exact one.
    for (d, o) in dets.iter().zip(&objs) {
        for obj in o {
            let best = d
                .iter()
                .filter(|x| x.label == obj.label)
                .max_by(|a, b| a.score.total_cmp(&b.score))
                .unwrap();
            assert!((best.ego_box.center - obj.ego_box.center).norm() < 1e-4);
        }
        // Car task (radius² 4 m²): every car tail cell centre lies within 2 m of the peak, so
        // exactly one car survives per car.
        let cars = d.iter().filter(|x| x.label == 0).count();
        assert_eq!(cars, o.iter().filter(|x| x.label == 0).count());
    }
}

#[test]
fn circle_nms_keeps_the_highest_scoring_of_near_duplicates() {
    let c = [
        (0.0, 0.0, 0.5),
        (0.5, 0.0, 0.9),
        (10.0, 0.0, 0.3),
        (10.1, 0.0, 0.2),
        (30.0, 0.0, 0.1),
    ];
    assert_eq!(circle_nms(&c, 1.0, 83), vec![1, 2, 4]);
    assert_eq!(circle_nms(&c, 1.0, 2), vec![1, 2]);
    // The threshold is a squared distance: 1.5 m apart survives 2 m² (1.5² = 2.25 > 2)...
    let pair = [(0.0, 0.0, 0.9), (1.5, 0.0, 0.8)];
    assert_eq!(circle_nms(&pair, 2.0, 83), vec![0, 1]);
    // ... and is suppressed at 2.25 m² (≤ is inclusive).
    assert_eq!(circle_nms(&pair, 2.25, 83), vec![0]);
    assert!(circle_nms(&[], 1.0, 83).is_empty());
}

fn det(b: EgoBox, label: usize, score: f32) -> Detection {
    Detection {
        ego_box: b,
        score,
        label,
        task: 0,
        velocity: None,
    }
}

#[test]
fn kitti_rows_follow_result2kitti() {
    let calib = CameraCalib::dair_like();
    let names = DetectorConfig::default().head.class_names();
    let car = ego(30.0, -2.0, 0.8, 4.5, 1.9, 1.6, 0.4);
    let dets = [
        det(car, 0, 0.83),
        det(ego(45.0, 4.0, 1.5, 9.0, 2.6, 3.0, -1.0), 1, 0.6), // truck → Car
        det(ego(20.0, 1.0, 0.9, 1.8, 0.6, 1.6, 2.0), 7, 0.5),  // bicycle → Cyclist
        det(ego(25.0, 0.0, 0.9, 0.6, 0.6, 1.7, 0.0), 8, 0.45), // not > 0.45: dropped
        det(ego(25.0, 3.0, 0.5, 2.0, 0.5, 1.0, 0.0), 5, 0.9),  // barrier: no eval class
    ];
    let rows = to_kitti(&dets, &names, &calib, &KittiExport::dair());
    let kinds: Vec<&str> = rows.iter().map(|r| r.kind.as_str()).collect();
    assert_eq!(kinds, ["Car", "Car", "Cyclist"]);
    let r = &rows[0];
    let cam = car.to_cam(&calib);
    let r4 = |v: f64| (v * 1e4).round() / 1e4;
    for i in 0..3 {
        assert!(
            (r.location[i] - r4(cam.bottom[i])).abs() < 1e-9,
            "{r:?} {cam:?}"
        );
    }
    assert_eq!((r.h, r.w, r.l), (1.6, 1.9, 4.5));
    assert!((r.rotation_y - r4(std::f64::consts::FRAC_PI_2 - 0.4)).abs() < 1e-12);
    assert!((r.alpha - r4(alpha_bevheight(&car, &calib.ego2cam()))).abs() < 1e-12);
    assert_eq!(r.score, Some(0.83));
    assert_eq!((r.truncated, r.occluded), (0.0, 0));
    // A box fully in view: the reference's corner projection equals the exact image extent.
    let ext = image_extent(
        &calib.k,
        &cam.corners(&calib.ground_tilt()),
        calib.image_size,
    )
    .unwrap();
    for i in 0..4 {
        assert!(
            (r.bbox[i] - ext.clipped[i]).abs() < 1e-4,
            "{:?} vs {:?}",
            r.bbox,
            ext
        );
    }
    let clipped = to_kitti(
        &dets[..1],
        &names,
        &calib,
        &KittiExport {
            box2d: Box2d::Clipped,
            ..KittiExport::dair()
        },
    );
    assert!((clipped[0].bbox[0] - r.bbox[0]).abs() < 1e-4);
    // Rows survive a write/parse round trip with the score column.
    let text = format_labels(&rows, Precision::Shortest);
    let back = parse_labels(&text, std::path::Path::new("pred.txt")).unwrap();
    assert_eq!(back, rows);
    // Rope3D's map sends trucks to Bus.
    let rope = to_kitti(&dets, &names, &calib, &KittiExport::rope3d());
    assert_eq!(rope[1].kind, "Bus");
}

#[test]
fn geometric_ry_is_consistent_with_the_camera_box() {
    let calib = CameraCalib::dair_like();
    let names = DetectorConfig::default().head.class_names();
    let car = ego(30.0, -2.0, 0.8, 4.5, 1.9, 1.6, 0.4);
    let cfg = KittiExport {
        ry: cobev_data::formats::dair::RyConvention::Geometric,
        decimals: None,
        ..KittiExport::dair()
    };
    let rows = to_kitti(&[det(car, 0, 0.9)], &names, &calib, &cfg);
    let cam = car.to_cam(&calib);
    assert_eq!(rows[0].rotation_y, cam.ry);
    assert_eq!(rows[0].alpha, cam.alpha());
    // Back to the ego frame: the same box.
    let back = rows[0].cam_box().unwrap().to_ego(&calib);
    assert!((back.center - car.center).norm() < 1e-9);
}
