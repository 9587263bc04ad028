//! The range and camera-height analyses: bin placement, the per-bin rule, partition of the
//! counts, the PNG and the JSON.

use cobev_data::formats::kitti::KittiObject;
use cobev_data::frames::GroundPlane;
use cobev_eval::binned::{analyze, ApSelect, BinBy, BinSpec, DistanceMeasure};
use cobev_eval::{ApMetric, EvalConfig, FrameLabels, Metric};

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

fn sel() -> ApSelect {
    ApSelect {
        difficulty: "moderate".into(),
        setting: "loose".into(),
        metric: Metric::D3,
        ap_metric: ApMetric::R40,
    }
}

/// 100 frames, each with one perfectly predicted car in each of the bins 10, 20, …, 60, and
/// a missed car in bin 30 in every other frame.
fn frames() -> Vec<FrameLabels> {
    (0..100)
        .map(|i| {
            let mut gt = Vec::new();
            let mut pred = Vec::new();
            for (b, c) in [10.0, 20.0, 30.0, 40.0, 50.0, 60.0].iter().enumerate() {
                let g = car(-3.0 + b as f64, c - 3.0 + (i % 6) as f64);
                pred.push(scored(g.clone(), 0.3 + 0.006 * i as f64 + 0.001 * b as f64));
                gt.push(g);
            }
            if i % 2 == 0 {
                gt.push(car(6.0, 31.0));
            }
            FrameLabels {
                id: format!("{i:06}"),
                gt,
                pred,
                ..Default::default()
            }
        })
        .collect()
}

#[test]
fn range_bins_and_rule() {
    let cfg = EvalConfig::dair_v2x_i();
    let fr = frames();
    let r = analyze(&fr, &cfg, &BinSpec::range()).unwrap();
    let centres: Vec<f64> = r.bins.iter().map(|b| b.centre).collect();
    assert_eq!(centres, vec![10.0, 20.0, 30.0, 40.0, 50.0, 60.0]);
    for b in &r.bins {
        assert_eq!(b.lo, b.centre - 5.0);
        let ap =
            b.ap.ap_by_name("Car", "moderate", "loose", Metric::D3, ApMetric::R40)
                .unwrap();
        if b.centre == 30.0 {
            // 100 TPs and 50 misses: recall stops at 2/3, precision 1 → 27 of 40 points.
            assert_eq!(b.num_gt[0], 150);
            assert!((ap - 100.0 * 26.0 / 40.0).abs() < 3.0, "{ap}");
            assert!(ap < 100.0);
        } else {
            assert_eq!(b.num_gt[0], 100);
            assert!((ap - 100.0).abs() < 1e-9, "bin {}: {ap}", b.centre);
        }
    }
    // The bins partition the valid GT of the whole set.
    let all = cobev_eval::evaluate(&fr, &cfg).unwrap();
    for d in 0..3 {
        let sum: usize = r.bins.iter().map(|b| b.ap.counts[0][d].num_valid_gt).sum();
        assert_eq!(sum, all.ap.counts[0][d].num_valid_gt);
    }
    assert_eq!(r.num_outside, 0);
    let s = r.series("Car", &sel());
    assert_eq!(s.len(), 6);
    // Pedestrian has no GT: no series points.
    assert!(r.series("Pedestrian", &sel()).is_empty());
}

#[test]
fn a_prediction_across_a_bin_edge_costs_one_miss() {
    // GT at 55.5 m (bin 60), its prediction at 54.5 m (bin 50). Bin 50: the prediction is
    // matched to an ignored GT → neither TP nor FP; bin 60: the GT is missed.
    let cfg = EvalConfig::dair_v2x_i();
    let mut fr = frames();
    let mut g = car(0.0, 55.5);
    // Length along z, so the 1 m depth error keeps 3D IoU 3.2/5.2 > 0.5.
    g.rotation_y = std::f64::consts::FRAC_PI_2;
    let mut p = g.clone();
    p.location[2] = 54.5;
    fr[0].gt.push(g);
    fr[0].pred.push(scored(p, 0.99));
    let r = analyze(&fr, &cfg, &BinSpec::range()).unwrap();
    let bin = |c: f64| r.bins.iter().find(|b| b.centre == c).unwrap();
    let b50 = bin(50.0);
    assert_eq!(b50.num_pred[0], 101);
    assert!(
        (b50.ap
            .ap_by_name("Car", "moderate", "loose", Metric::D3, ApMetric::R40)
            .unwrap()
            - 100.0)
            .abs()
            < 1e-9
    );
    let b60 = bin(60.0);
    assert_eq!(b60.ap.counts[0][1].num_valid_gt, 101);
    // R40 does not see one miss in 101; the recall curve does (its max is the final recall).
    let rec = |b: &cobev_eval::binned::BinResult| b.ap.curves[0][1][1][2].recall[0];
    assert!((rec(b60) - 100.0 / 101.0).abs() < 1e-12, "{}", rec(b60));
    assert_eq!(rec(b50), 1.0);
}

#[test]
fn configured_range_and_measures() {
    let cfg = EvalConfig::dair_v2x_i();
    let fr = frames();
    let spec = BinSpec {
        min_centre: Some(20.0),
        max_centre: Some(40.0),
        ..BinSpec::range()
    };
    let r = analyze(&fr, &cfg, &spec).unwrap();
    assert_eq!(r.bins.len(), 3);
    assert_eq!(r.num_outside, 2 * 3 * 100);
    // Ego measures need cam2ego.
    let spec = BinSpec {
        measure: DistanceMeasure::EgoX,
        ..BinSpec::range()
    };
    let e = analyze(&fr, &cfg, &spec).unwrap_err().to_string();
    assert!(e.contains("ego-x") && e.contains("000000"), "{e}");
    // With a level camera 5 m up looking along ego +x, ego x = camera z.
    let g = GroundPlane::from_coeffs([0.0, -1.0, 0.0, 5.0]);
    let mut fr2 = fr.clone();
    for f in &mut fr2 {
        f.cam2ego = Some(g.cam2ego());
    }
    let rx = analyze(&fr2, &cfg, &spec).unwrap();
    let rz = analyze(
        &fr2,
        &cfg,
        &BinSpec {
            measure: DistanceMeasure::BevRadius,
            ..BinSpec::range()
        },
    )
    .unwrap();
    assert_eq!(rx.bins.len(), 6);
    assert_eq!(rz.bins.len(), 6);
    for (a, b) in rx.bins.iter().zip(&r_camera(&fr2, &cfg).bins) {
        assert_eq!(a.num_gt, b.num_gt);
    }
}

fn r_camera(fr: &[FrameLabels], cfg: &EvalConfig) -> cobev_eval::binned::BinnedResult {
    analyze(fr, cfg, &BinSpec::range()).unwrap()
}

#[test]
fn height_bins_partition_frames() {
    let mut cfg = EvalConfig::rope3d();
    cfg.rope3d = None;
    let mut fr = frames();
    for (i, f) in fr.iter_mut().enumerate() {
        let h = [6.96, 7.04, 7.05, 7.2][i % 4];
        f.ground = Some(GroundPlane::from_coeffs([0.0, -0.97, -0.2431049, h]));
    }
    let spec = BinSpec::height();
    let mut r = analyze(&fr, &cfg, &spec).unwrap();
    assert_eq!(r.spec.by, BinBy::Height);
    let centres: Vec<String> = r.bins.iter().map(|b| format!("{:.1}", b.centre)).collect();
    assert_eq!(centres, vec!["7.0", "7.1", "7.2"]);
    let frames_per: Vec<usize> = r.bins.iter().map(|b| b.num_frames).collect();
    assert_eq!(frames_per, vec![50, 25, 25]);
    r.set_frequency(&[7.0, 7.01, 7.12, 9.0]);
    assert_eq!(r.bins[0].frequency, Some(2));
    assert_eq!(r.bins[1].frequency, Some(1));
    // No ground and no calib: an error naming the frame.
    let e = analyze(&frames(), &cfg, &spec).unwrap_err().to_string();
    assert!(e.contains("denorm"), "{e}");
}

#[test]
fn json_and_png() {
    let cfg = EvalConfig::dair_v2x_i();
    let r = analyze(&frames(), &cfg, &BinSpec::range()).unwrap();
    let j = r.to_json(&sel());
    assert_eq!(j["analysis"], "range");
    assert_eq!(j["measure"], "camera");
    assert_eq!(j["bins"].as_array().unwrap().len(), 6);
    assert_eq!(j["bins"][0]["num_gt"]["Car"], 100);
    assert_eq!(j["bins"][0]["selected_ap"]["Car"], 100.0);
    assert!(j["bins"][0]["selected_ap"]["Pedestrian"].is_null());
    assert!(j["bins"][2]["results"]["R40"]["Car"]["loose"]["3d"]["moderate"].is_number());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("range.png");
    r.save_png(&sel(), &p).unwrap();
    let img = image::open(&p).unwrap();
    assert_eq!((img.width(), img.height()), (1200, 700));
    assert!(r.table(&sel()).contains("AP_Car"));
}
