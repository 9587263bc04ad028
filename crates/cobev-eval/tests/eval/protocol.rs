//! Behaviour of the AP protocol on hand-built frames: perfect predictions, the small-sample
//! quirk, neighbour classes, DontCare, difficulty filtering, the AOS switch, bad inputs and
//! the folder rules.

use cobev_data::formats::kitti::{format_labels, KittiObject, Precision};
use cobev_eval::config::{AosMode, IdsFrom};
use cobev_eval::labels::{load_folders, FolderSpec};
use cobev_eval::{evaluate, ApMetric, EvalConfig, EvalError, FrameLabels, Metric};

/// A car at depth `z`, lateral `x`, fully visible, with a 2D box 60 px high.
fn car(x: f64, z: f64) -> KittiObject {
    let u = 960.0 + 2000.0 * x / z;
    KittiObject {
        kind: "Car".into(),
        truncated: 0.0,
        occluded: 0,
        alpha: 0.2,
        bbox: [u - 40.0, 500.0, u + 40.0, 560.0],
        h: 1.5,
        w: 1.8,
        l: 4.2,
        location: [x, 1.6, z],
        rotation_y: 0.3,
        score: None,
    }
}

fn scored(mut o: KittiObject, s: f64) -> KittiObject {
    o.score = Some(s);
    o
}

/// `n` frames with one car each; the prediction equals the GT.
fn perfect_frames(n: usize) -> Vec<FrameLabels> {
    (0..n)
        .map(|i| {
            let g = car(-5.0 + (i % 10) as f64, 20.0 + (i % 7) as f64 * 5.0);
            FrameLabels {
                id: format!("{i:06}"),
                gt: vec![g.clone()],
                pred: vec![scored(g, 0.5 + 0.4 * i as f64 / n as f64)],
                ..Default::default()
            }
        })
        .collect()
}

fn car_ap(r: &cobev_eval::EvalResult, setting: &str, m: Metric, d: &str) -> f64 {
    r.ap.ap_by_name("Car", d, setting, m, ApMetric::R40)
        .unwrap()
}

#[test]
fn perfect_predictions_score_100() {
    let r = evaluate(&perfect_frames(200), &EvalConfig::dair_v2x_i()).unwrap();
    for m in Metric::ALL {
        for d in ["easy", "moderate", "hard"] {
            for s in ["strict", "loose"] {
                assert!((car_ap(&r, s, m, d) - 100.0).abs() < 1e-9, "{s} {m:?} {d}");
            }
        }
    }
    assert!((r.ap.aos(0, 0, 0, ApMetric::R40).unwrap() - 100.0).abs() < 1e-9);
    assert!((r.ap.ap(0, 1, 0, Metric::D3, ApMetric::R11) - 100.0).abs() < 1e-9);
    // No Pedestrian/Cyclist GT: AP 0, no crash.
    assert_eq!(r.ap.ap(1, 1, 0, Metric::D3, ApMetric::R40), 0.0);
}

#[test]
fn two_perfect_cars_give_2_5_not_100() {
    // README §9: get_thresholds yields 2 sample points, index 0 is excluded from R40.
    let r = evaluate(&perfect_frames(2), &EvalConfig::dair_v2x_i()).unwrap();
    assert!((car_ap(&r, "strict", Metric::D3, "easy") - 2.5).abs() < 1e-12);
    // R11 uses index 0: 1/11.
    let r11 = r.ap.ap(0, 0, 0, Metric::D3, ApMetric::R11);
    assert!((r11 - 100.0 / 11.0).abs() < 1e-12, "{r11}");
}

#[test]
fn a_heading_flip_keeps_3d_but_halves_aos() {
    let mut frames = perfect_frames(100);
    for f in &mut frames {
        f.pred[0].rotation_y += std::f64::consts::PI;
        f.pred[0].alpha += std::f64::consts::PI;
    }
    let r = evaluate(&frames, &EvalConfig::dair_v2x_i()).unwrap();
    assert!((car_ap(&r, "strict", Metric::D3, "moderate") - 100.0).abs() < 1e-9);
    assert!(r.ap.aos(0, 1, 0, ApMetric::R40).unwrap() < 1e-9);
}

#[test]
fn neighbours_dontcare_and_difficulty() {
    let cfg = EvalConfig::dair_v2x_i();
    let mut frames = perfect_frames(100);
    // A Van GT matched by a Car prediction: ignored, not a FP.
    // A Car prediction inside a DontCare region: not a FP in bbox, a FP in 3D.
    // A truncated car (truncated_state 1): ignored at every level (the DAIR quirk).
    for f in &mut frames {
        let mut van = car(8.0, 60.0);
        van.kind = "Van".into();
        f.gt.push(van.clone());
        let mut p = van.clone();
        p.kind = "Car".into();
        f.pred.push(scored(p, 0.97));
        let mut dc = car(-8.0, 60.0);
        dc.kind = "DontCare".into();
        dc.location = [-1000.0, -1000.0, -1000.0];
        dc.h = -1.0;
        dc.w = -1.0;
        dc.l = -1.0;
        f.gt.push(dc);
        f.pred.push(scored(car(-8.0, 60.0), 0.95));
        let mut tr = car(3.0, 80.0);
        tr.truncated = 1.0;
        f.gt.push(tr.clone());
        f.pred.push(scored(tr, 0.96));
    }
    let r = evaluate(&frames, &cfg).unwrap();
    let c = r.ap.counts[0][1];
    assert_eq!(c.num_valid_gt, 100);
    assert_eq!(c.num_ignored_gt, 200);
    assert_eq!(c.num_dontcare, 100);
    // bbox: the DontCare FP is removed, everything else is TP or ignored.
    assert!((car_ap(&r, "strict", Metric::Bbox, "moderate") - 100.0).abs() < 1e-9);
    // 3D and BEV: the 100 DontCare predictions (scored above every TP) are FPs at every
    // threshold, precision tp/(tp + 100), rising with recall; made monotone (max over higher
    // recall) every point is the last one, 100/200. The Van and truncated matches are no FPs.
    let a3 = car_ap(&r, "strict", Metric::D3, "moderate");
    assert!((a3 - 50.0).abs() < 1e-9, "{a3}");
    assert_eq!(a3, car_ap(&r, "strict", Metric::Bev, "moderate"));
}

#[test]
fn small_detections_are_ignored_whatever_their_class() {
    // A valid GT whose only match is a too-small detection is not a false negative.
    let mut frames = perfect_frames(100);
    let mut g = car(0.0, 30.0);
    g.bbox = [900.0, 500.0, 1000.0, 545.0]; // 45 px: valid in easy (> 40)
    let mut p = g.clone();
    p.bbox = [900.0, 505.0, 1000.0, 544.0]; // 39 px: ignored in easy (< 40)
    frames[0].gt.push(g);
    frames[0].pred.push(scored(p, 0.99));
    let r = evaluate(&frames, &EvalConfig::dair_v2x_i()).unwrap();
    assert_eq!(r.ap.counts[0][0].num_valid_gt, 101);
    assert_eq!(r.ap.counts[0][0].num_ignored_dt, 1);
    assert!((car_ap(&r, "strict", Metric::Bbox, "easy") - 100.0).abs() < 1e-9);
}

#[test]
fn aos_switch_follows_the_reference() {
    let mut frames = perfect_frames(50);
    frames[0].gt[0].alpha = -10.0;
    let mut w = Vec::new();
    assert!(cobev_eval::kitti_ap::aos_switch(&frames, &mut w));
    for f in &mut frames {
        f.gt[0].alpha = -10.0;
    }
    assert!(!cobev_eval::kitti_ap::aos_switch(&frames, &mut w));
    let r = evaluate(&frames, &EvalConfig::dair_v2x_i()).unwrap();
    assert!(!r.ap.aos_computed);
    assert!(r.to_json()["results"]["R40"]["ap"]["Car"]["strict"]
        .get("aos")
        .is_none());
    let mut cfg = EvalConfig::dair_v2x_i();
    cfg.aos = AosMode::Always;
    assert!(evaluate(&frames, &cfg).unwrap().ap.aos_computed);
    // An empty GT frame met during the scan: the reference crashes, here a warning.
    let mut frames = perfect_frames(5);
    frames[0].gt.clear();
    let mut w = Vec::new();
    assert!(cobev_eval::kitti_ap::aos_switch(&frames, &mut w));
    assert!(w[0].contains("IndexError"), "{w:?}");
    // No prediction at all: no AOS.
    for f in &mut frames {
        f.pred.clear();
    }
    assert!(!cobev_eval::kitti_ap::aos_switch(&frames, &mut w));
}

#[test]
fn bad_in_memory_inputs_are_errors() {
    let cfg = EvalConfig::dair_v2x_i();
    let mut frames = perfect_frames(3);
    frames[1].pred[0].score = Some(f64::NAN);
    let e = evaluate(&frames, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::Input { .. }));
    assert!(
        e.to_string().contains("000001") && e.to_string().contains("score"),
        "{e}"
    );
    let mut frames = perfect_frames(3);
    frames[2].pred[0].score = None;
    assert!(evaluate(&frames, &cfg)
        .unwrap_err()
        .to_string()
        .contains("no score"));
    let mut frames = perfect_frames(3);
    frames[0].gt[0].location[2] = f64::INFINITY;
    let e = evaluate(&frames, &cfg).unwrap_err().to_string();
    assert!(e.contains("GT object 0") && e.contains("`z`"), "{e}");
    // Unknown prediction classes are dropped with a warning, and change nothing.
    let mut frames = perfect_frames(100);
    let base = evaluate(&frames, &cfg).unwrap();
    let mut odd = car(0.0, 30.0);
    odd.kind = "Spaceship".into();
    frames[3].pred.push(scored(odd, 0.9));
    let r = evaluate(&frames, &cfg).unwrap();
    assert!(
        r.warnings.iter().any(|w| w.contains("Spaceship ×1")),
        "{:?}",
        r.warnings
    );
    assert_eq!(r.ap, base.ap);
    // A bad config is an error naming the field.
    let mut bad = cfg.clone();
    bad.headline.setting = "medium".into();
    assert!(evaluate(&frames, &bad)
        .unwrap_err()
        .to_string()
        .contains("headline.setting"));
}

fn write(dir: &std::path::Path, id: &str, text: &str) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(format!("{id}.txt")), text).unwrap();
}

/// GT and prediction folders, ids from the GT, no denorm or calib folders.
fn gt_folders(gt: &std::path::Path, pred: &std::path::Path) -> FolderSpec {
    FolderSpec {
        gt: gt.to_path_buf(),
        pred: pred.to_path_buf(),
        denorm: None,
        calib: None,
        ids_from: IdsFrom::Gt,
    }
}

#[test]
fn folder_rules() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, pred) = (tmp.path().join("gt"), tmp.path().join("pred"));
    let frames = perfect_frames(60);
    for f in &frames {
        write(&gt, &f.id, &format_labels(&f.gt, Precision::Shortest));
        if f.id != "000007" {
            write(&pred, &f.id, &format_labels(&f.pred, Precision::Shortest));
        }
    }
    // A prediction file whose first line is short: empty frame (warned).
    write(
        &pred,
        "000009",
        &format!(
            "Car 1\n{}",
            format_labels(&frames[9].pred, Precision::Shortest)
        ),
    );
    // An orphan prediction file.
    write(
        &pred,
        "999999",
        &format_labels(&frames[0].pred, Precision::Shortest),
    );
    let spec = gt_folders(&gt, &pred);
    let set = load_folders(&spec, &|| {}).unwrap();
    assert_eq!(set.frames.len(), 60);
    assert!(set.frames[7].pred.is_empty() && set.frames[9].pred.is_empty());
    let w = set.warnings.join("\n");
    assert!(
        w.contains("1 GT frames have no prediction file") && w.contains("000007"),
        "{w}"
    );
    assert!(
        w.contains("1 prediction files have no GT") && w.contains("999999"),
        "{w}"
    );
    assert!(w.contains("shorter than 15 characters"), "{w}");
    // Reference rule: ids from the prediction folder; the orphan then has no GT → error.
    let spec_pred = FolderSpec {
        ids_from: IdsFrom::Pred,
        ..spec.clone()
    };
    let e = load_folders(&spec_pred, &|| {}).unwrap_err().to_string();
    assert!(e.contains("999999.txt"), "{e}");
    std::fs::remove_file(pred.join("999999.txt")).unwrap();
    let set = load_folders(&spec_pred, &|| {}).unwrap();
    assert_eq!(set.frames.len(), 59);
    // A malformed prediction line names file and line.
    write(
        &pred,
        "000003",
        "Car 0 0 0.2 1 2 3 4 1.5 1.8 4.2 0 1.6 20 0.3 0.9\nCar 0 0 x\n",
    );
    let e = load_folders(&spec, &|| {}).unwrap_err().to_string();
    assert!(e.contains("000003.txt:2"), "{e}");
    write(
        &pred,
        "000003",
        "Car 0 0 0.2 1 2 3 4 1.5 1.8 4.2 0 1.6 20 0.3 NaN\n",
    );
    let e = load_folders(&spec, &|| {}).unwrap_err().to_string();
    assert!(
        e.contains("000003.txt:1") && e.contains("not finite"),
        "{e}"
    );
    // A missing folder is named.
    let e = load_folders(
        &FolderSpec {
            gt: tmp.path().join("nope"),
            ..spec
        },
        &|| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("nope"), "{e}");
}

#[test]
fn json_schema_fields() {
    let r = evaluate(&perfect_frames(100), &EvalConfig::dair_v2x_i()).unwrap();
    let j = r.to_json();
    assert_eq!(j["schema_version"], 1);
    assert_eq!(j["protocol"], "dair-v2x-i");
    assert_eq!(
        j["results"]["R40"]["ap"]["Car"]["loose"]["min_overlap"]["3d"],
        0.5
    );
    assert_eq!(
        j["results"]["R11"]["ap"]["Pedestrian"]["loose"]["min_overlap"]["bev"],
        0.25
    );
    assert!((j["headline"]["ap"]["Car"]["moderate"].as_f64().unwrap() - 100.0).abs() < 1e-9);
    assert_eq!(j["headline"]["setting"], "loose");
    assert_eq!(j["counts"]["Car"]["hard"]["num_valid_gt"], 100);
    assert!(j["results"]["R40"]["ret_dict"]["KITTI/Car_3D_moderate_strict"].is_number());
    assert!(j["results"]["R40"]["ret_dict"]["KITTI/Overall_BEV_easy"].is_number());
    let back: EvalConfig = serde_json::from_value(j["config"].clone()).unwrap();
    assert_eq!(back, EvalConfig::dair_v2x_i());
    assert!(r.table().contains("Car AP@0.70, 0.50, 0.50:"));
}

/// A GT or prediction "file" that is a folder, a FIFO or a looping link is an error naming it,
/// never a frame silently left out of the metric or a hang (issue 24).
#[cfg(unix)]
#[test]
fn special_files_under_a_label_name_are_errors_naming_them() {
    let tmp = tempfile::tempdir().unwrap();
    let (gt, pred) = (tmp.path().join("gt"), tmp.path().join("pred"));
    for f in &perfect_frames(3) {
        write(&gt, &f.id, &format_labels(&f.gt, Precision::Shortest));
        write(&pred, &f.id, &format_labels(&f.pred, Precision::Shortest));
    }
    let spec = gt_folders(&gt, &pred);
    assert_eq!(load_folders(&spec, &|| {}).unwrap().frames.len(), 3);
    for dir in [&gt, &pred] {
        // In place of frame 000001's file, which the other folder has too.
        let bad = dir.join("000001.txt");
        let kept = std::fs::read(&bad).unwrap();
        let makers: [(&str, &dyn Fn()); 3] = [
            ("folder", &|| std::fs::create_dir(&bad).unwrap()),
            ("FIFO", &|| cobev_testkit::mkfifo(&bad)),
            ("000001.txt", &|| {
                std::os::unix::fs::symlink(&bad, &bad).unwrap()
            }),
        ];
        std::fs::remove_file(&bad).unwrap();
        for (why, make) in makers {
            make();
            let (tx, rx) = std::sync::mpsc::channel();
            let s = spec.clone();
            std::thread::spawn(move || {
                let _ = tx.send(load_folders(&s, &|| {}).map(|set| set.frames.len()));
            });
            let r = rx
                .recv_timeout(std::time::Duration::from_secs(20))
                .expect("the loader hung on a special file");
            let e = r.expect_err("a special file must be an error").to_string();
            assert!(e.contains("000001.txt") && e.contains(why), "{why}: {e}");
            if bad.is_dir() {
                std::fs::remove_dir(&bad).unwrap();
            } else {
                std::fs::remove_file(&bad).unwrap();
            }
        }
        std::fs::write(&bad, kept).unwrap();
    }
}
