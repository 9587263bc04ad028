//! Parity with the reference `kitti_eval` on `tests/fixtures/reference/kitti-eval/<set>`: every AP (R40
//! and R11; bbox, bev, 3d, aos; all classes, difficulties, strict and loose), the `counts`
//! block, the Overall means, `ret_dict`, the printed table, the 41-point curves and the
//! per-pair overlaps of `iou_pairs.json`.

use std::path::{Path, PathBuf};

use cobev_eval::config::IdsFrom;
use cobev_eval::kitti_ap::prepare_frames;
use cobev_eval::{
    evaluate, load_for_config, ApMetric, EvalConfig, FolderSpec, FrameLabels, Metric,
};
use cobev_testkit::fixtures::fixture_path;
use serde_json::Value;

/// Every set of the fixture folder (set_a, and edge sets if present).
fn sets() -> Vec<PathBuf> {
    let dir = fixture_path("reference/kitti-eval");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("reference.json").is_file())
        .collect();
    v.sort();
    assert!(!v.is_empty(), "no fixture sets in {}", dir.display());
    v
}

fn load(set: &Path) -> (Vec<FrameLabels>, EvalConfig) {
    let mut cfg = EvalConfig::kitti();
    // The reference reads ids from the prediction folder.
    cfg.ids_from = IdsFrom::Pred;
    let spec = FolderSpec {
        gt: set.join("gt"),
        pred: set.join("pred"),
        denorm: None,
        calib: None,
        ids_from: IdsFrom::Pred,
    };
    let (frames, _) = load_for_config(&spec, &cfg, &|| {}).unwrap();
    (frames, cfg)
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// Exact-IoU expectations where the README says exact and CUDA-sim differ.
fn expected(set: &Path) -> Value {
    let exact = set.join("reference_exact_iou.json");
    if exact.is_file() {
        read_json(&exact)
    } else {
        read_json(&set.join("reference.json"))
    }
}

#[test]
fn every_ap_matches_the_reference() {
    for set in sets() {
        let (frames, cfg) = load(&set);
        let r = evaluate(&frames, &cfg).unwrap();
        let exp = expected(&set);
        let cudasim = read_json(&set.join("reference.json"));
        assert_eq!(r.num_frames as u64, exp["num_frames"].as_u64().unwrap());
        assert_eq!(r.num_gt_lines as u64, exp["num_gt_lines"].as_u64().unwrap());
        assert_eq!(
            r.num_pred_lines as u64,
            exp["num_pred_lines"].as_u64().unwrap()
        );
        let json = r.to_json();
        let mut max_d = 0.0f64;
        let mut n = 0;
        for am in [ApMetric::R40, ApMetric::R11] {
            let e = &exp["results"][am.name()];
            assert_eq!(e["aos_computed"].as_bool().unwrap(), r.ap.aos_computed);
            for (ci, class) in cfg.classes.iter().enumerate() {
                for (k, setting) in ["strict", "loose"].iter().enumerate() {
                    let es = &e["ap"][class][setting];
                    for (mi, m) in ["bbox", "bev", "3d"].iter().enumerate() {
                        assert_eq!(
                            es["min_overlap"][m].as_f64().unwrap(),
                            r.ap.min_overlaps[ci][k].get(Metric::ALL[mi])
                        );
                    }
                    for m in ["bbox", "bev", "3d", "aos"] {
                        for (d, diff) in ["easy", "moderate", "hard"].iter().enumerate() {
                            let want = es[m][diff].as_f64().unwrap();
                            let got = match m {
                                "aos" => r.ap.aos(ci, d, k, am).unwrap(),
                                _ => r.ap.ap(ci, d, k, Metric::parse(m).unwrap(), am),
                            };
                            let diff_v = (got - want).abs();
                            assert!(
                                diff_v <= 1e-4,
                                "{}: {} {class} {setting} {m} {diff}: {got} vs {want}",
                                set.display(),
                                am.name()
                            );
                            assert_eq!(
                                json["results"][am.name()]["ap"][class][setting][m][diff],
                                got
                            );
                            max_d = max_d.max(diff_v);
                            n += 1;
                        }
                    }
                }
            }
            for m in ["bbox", "bev", "3d", "aos"] {
                for diff in ["easy", "moderate", "hard"] {
                    let want = e["overall_strict_mean"][m][diff].as_f64().unwrap();
                    let got = json["results"][am.name()]["overall_strict_mean"][m][diff]
                        .as_f64()
                        .unwrap();
                    assert!((got - want).abs() <= 1e-4, "overall {m} {diff}");
                }
            }
            // ret_dict: same keys, same values.
            let want = e["ret_dict"].as_object().unwrap();
            let got = json["results"][am.name()]["ret_dict"].as_object().unwrap();
            assert_eq!(
                want.keys().collect::<Vec<_>>(),
                got.keys().collect::<Vec<_>>(),
                "ret_dict keys"
            );
            for (k, v) in want {
                assert!(
                    (v.as_f64().unwrap() - got[k].as_f64().unwrap()).abs() <= 1e-4,
                    "{k}"
                );
            }
            // The printed table, byte for byte, when the exact and CUDA-sim APs agree.
            if exp["results"][am.name()]["result_text"]
                == cudasim["results"][am.name()]["result_text"]
            {
                assert_eq!(
                    r.ap.result_text(am),
                    e["result_text"].as_str().unwrap(),
                    "{} result_text",
                    am.name()
                );
            }
        }
        eprintln!("{}: {n} AP values, max |ΔAP| = {max_d:.3e}", set.display());
    }
}

#[test]
fn counts_and_curves_match() {
    for set in sets() {
        let (frames, cfg) = load(&set);
        let r = evaluate(&frames, &cfg).unwrap();
        let exp = expected(&set);
        for (ci, class) in cfg.classes.iter().enumerate() {
            for (d, diff) in ["easy", "moderate", "hard"].iter().enumerate() {
                let e = &exp["counts"][class][diff];
                let c = r.ap.counts[ci][d];
                for (name, got) in [
                    ("num_valid_gt", c.num_valid_gt),
                    ("num_ignored_gt", c.num_ignored_gt),
                    ("num_valid_dt", c.num_valid_dt),
                    ("num_ignored_dt", c.num_ignored_dt),
                    ("num_dontcare", c.num_dontcare),
                ] {
                    assert_eq!(
                        got as u64,
                        e[name].as_u64().unwrap(),
                        "{class} {diff} {name}"
                    );
                }
            }
        }
        // Curves [class][difficulty][setting][41].
        let mut max_d = 0.0f64;
        for (mi, m) in ["bbox", "bev", "3d"].iter().enumerate() {
            for key in ["precision", "recall", "orientation"] {
                if key == "orientation" && mi > 0 {
                    continue;
                }
                let e = &exp["curves"][m][key];
                for c in 0..3 {
                    for d in 0..3 {
                        for k in 0..2 {
                            let cv = &r.ap.curves[c][d][k][mi];
                            let got: &[f64] = match key {
                                "precision" => &cv.precision,
                                "recall" => &cv.recall,
                                _ => cv.orientation.as_ref().unwrap(),
                            };
                            for (i, g) in got.iter().enumerate() {
                                let w = e[c][d][k][i].as_f64().unwrap();
                                max_d = max_d.max((g - w).abs());
                                assert!(
                                    (g - w).abs() < 1e-6,
                                    "{m} {key} [{c}][{d}][{k}][{i}]: {g} vs {w}"
                                );
                            }
                        }
                    }
                }
            }
        }
        eprintln!("{}: max curve |Δ| = {max_d:.3e}", set.display());
    }
}

#[test]
fn overlaps_match_iou_pairs() {
    for set in sets() {
        let pairs_path = set.join("iou_pairs.json");
        if !pairs_path.is_file() {
            continue;
        }
        let pairs = read_json(&pairs_path);
        let (frames, cfg) = load(&set);
        let prepared = prepare_frames(&frames, &cfg).unwrap();
        let (mut max_bbox, mut max_exact, mut max_sim) = (0.0f64, 0.0f64, 0.0f64);
        let mut over_3e4 = 0;
        let mut total = 0;
        for (f, p) in frames.iter().zip(&prepared) {
            let fp = &pairs["frames"][&f.id];
            assert!(fp.is_object(), "frame {} missing in iou_pairs.json", f.id);
            for (m, key_exact, key_sim) in [
                (Metric::Bbox, "bbox", "bbox"),
                (Metric::Bev, "bev_exact", "bev_cudasim"),
                (Metric::D3, "d3_exact", "d3_cudasim"),
            ] {
                let ex = fp[key_exact].as_array().unwrap();
                assert_eq!(ex.len(), p.num_pred(), "frame {} rows", f.id);
                for j in 0..p.num_pred() {
                    let row = ex[j].as_array().unwrap();
                    assert_eq!(row.len(), p.num_gt());
                    for i in 0..p.num_gt() {
                        let got = p.overlap(m, j, i);
                        let want = row[i].as_f64().unwrap();
                        let sim = fp[key_sim][j][i].as_f64().unwrap();
                        // The fixture stores float32 values with 9 significant digits.
                        if m == Metric::Bbox {
                            max_bbox = max_bbox.max((got - want).abs());
                            assert!(
                                (got - want).abs() <= 1e-7,
                                "bbox {} {j} {i}: {got} vs {want}",
                                f.id
                            );
                        } else {
                            total += 1;
                            max_exact = max_exact.max((got - want).abs());
                            assert!(
                                (got - want).abs() <= 1e-6,
                                "{key_exact} {} {j} {i}: {got} vs {want}",
                                f.id
                            );
                            let ds = (got - sim).abs();
                            max_sim = max_sim.max(ds);
                            if ds > 3e-4 {
                                over_3e4 += 1;
                            }
                        }
                    }
                }
            }
        }
        eprintln!(
            "{}: bbox max |Δ| {max_bbox:.2e}; bev/3d vs exact {max_exact:.2e}, vs cudasim {max_sim:.2e} ({over_3e4} of {total} > 3e-4)",
            set.display()
        );
        // README: on the random sets, max |Δ| 4.4e-3 and 8 pairs above 3e-4 (bev); the float32
        // kernel's cancellation noise. Degenerate coincident boxes (edge sets) differ more.
        if !set.ends_with("set_a") {
            continue;
        }
        assert!(max_sim < 5e-3, "{max_sim}");
        assert!(over_3e4 <= 16, "{over_3e4}");
    }
}

#[test]
fn frame_order_does_not_change_ap() {
    let set = &sets()[0];
    let (mut frames, cfg) = load(set);
    let a = evaluate(&frames, &cfg).unwrap();
    // Keep the first frame first (the AOS switch reads it) and reverse the rest.
    frames[1..].reverse();
    let b = evaluate(&frames, &cfg).unwrap();
    for c in 0..3 {
        for d in 0..3 {
            for k in 0..2 {
                for m in Metric::ALL {
                    for am in [ApMetric::R40, ApMetric::R11] {
                        assert!((a.ap.ap(c, d, k, m, am) - b.ap.ap(c, d, k, m, am)).abs() < 1e-9);
                    }
                }
                let (x, y) = (
                    a.ap.aos(c, d, k, ApMetric::R40).unwrap(),
                    b.ap.aos(c, d, k, ApMetric::R40).unwrap(),
                );
                assert!((x - y).abs() < 1e-9);
            }
        }
    }
}

#[test]
fn unrounded_iou_inputs_give_the_same_ap() {
    // The f64 variant of the rotated-IoU inputs moves overlaps by ~1e-6, far from any
    // threshold on these sets, so every AP stays within 1e-4.
    for set in sets() {
        let (frames, mut cfg) = load(&set);
        let a = evaluate(&frames, &cfg).unwrap();
        cfg.rotated_iou_input = cobev_eval::config::IouInput::F64;
        let b = evaluate(&frames, &cfg).unwrap();
        for c in 0..3 {
            for d in 0..3 {
                for k in 0..2 {
                    for m in Metric::ALL {
                        let (x, y) = (
                            a.ap.ap(c, d, k, m, ApMetric::R40),
                            b.ap.ap(c, d, k, m, ApMetric::R40),
                        );
                        assert!((x - y).abs() < 1e-4, "{x} {y}");
                    }
                }
            }
        }
    }
}
