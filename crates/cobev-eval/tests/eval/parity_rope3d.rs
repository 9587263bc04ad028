//! Parity with the official Rope3D similarity tool on `tests/fixtures/reference/rope3d-eval/set_a`:
//! ACS, AOS, AAS, AGD, S, AGD4 (mean, Q90, Q99), matched counts, the per-distance table and
//! every match of `matches.json`.

use std::path::PathBuf;

use cobev_eval::config::{IdsFrom, Rope3dConfig};
use cobev_eval::labels::{load_folders, FolderSpec};
use cobev_eval::rope3d::evaluate_similarity;
use cobev_eval::{evaluate, EvalConfig};
use cobev_testkit::fixtures::fixture_path;
use serde_json::Value;

fn set_dir() -> PathBuf {
    fixture_path("reference/rope3d-eval/set_a")
}

fn frames() -> Vec<cobev_eval::FrameLabels> {
    let d = set_dir();
    let spec = FolderSpec {
        gt: d.join("label_2"),
        pred: d.join("pred"),
        denorm: Some(d.join("denorm")),
        calib: Some(d.join("calib")),
        // The tool lists the prediction folder (sorted) and skips frames without GT.
        ids_from: IdsFrom::Pred,
    };
    load_folders(&spec, &|| {}).unwrap().frames
}

fn json(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(set_dir().join(name)).unwrap()).unwrap()
}

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!(
        (a - b).abs() <= tol,
        "{what}: {a} vs {b} (|Δ| {:.3e})",
        (a - b).abs()
    );
}

#[test]
fn similarity_terms_match_the_official_tool() {
    let frames = frames();
    let sims = evaluate_similarity(&frames, &Rope3dConfig::default()).unwrap();
    let reference = json("reference.json");
    let mut max_d = 0.0f64;
    let mut n = 0;
    for s in &sims {
        let thr = format!("{:.1}", s.iou_threshold);
        let e = &reference["results"][&thr][&s.class];
        assert!(e.is_object(), "no reference for {thr} {}", s.class);
        assert_eq!(
            s.matched_count as u64,
            e["matched_count"].as_u64().unwrap(),
            "{thr} {}",
            s.class
        );
        assert_eq!(
            s.count_in_range as u64,
            e["count_dist_0_120"].as_u64().unwrap()
        );
        let t = s.all.as_ref().expect("matches");
        for (key, got) in [
            ("ACS", t.acs),
            ("AOS", t.aos),
            ("AAS", t.aas),
            ("AGD", t.agd),
            ("mean_S", t.mean_s),
            ("AGD4_abs_m", t.agd4_abs_m),
            ("AGD4_abs_Q90_m", t.agd4_abs_q90_m),
            ("AGD4_abs_Q99_m", t.agd4_abs_q99_m),
        ] {
            let want = e[key].as_f64().unwrap();
            close(got, want, 1e-9, &format!("{thr} {} {key}", s.class));
            max_d = max_d.max((got - want).abs());
            n += 1;
        }
        for row in &s.by_distance {
            let key = format!("{:.0}-{:.0}", row.lo, row.hi);
            let eb = &e["by_distance"][&key];
            if eb.is_null() {
                assert_eq!(row.count, 0, "{key}");
                continue;
            }
            assert_eq!(
                row.count as u64,
                eb["count"].as_u64().unwrap(),
                "{thr} {} {key}",
                s.class
            );
            let tb = row.terms.as_ref().unwrap();
            for (k, got) in [
                ("ACS", tb.acs),
                ("AOS", tb.aos),
                ("AAS", tb.aas),
                ("AGD", tb.agd),
                ("mean_S", tb.mean_s),
                ("AGD4_abs_m", tb.agd4_abs_m),
            ] {
                close(
                    got,
                    eb[k].as_f64().unwrap(),
                    1e-9,
                    &format!("{thr} {} {key} {k}", s.class),
                );
            }
        }
        // The tool's own printed table (3 decimals) agrees too.
        let tab = &e["official_table"]["all"];
        close(t.acs, tab["ACS"].as_f64().unwrap(), 5e-4, "table ACS");
        close(t.agd, tab["AGS"].as_f64().unwrap(), 5e-4, "table AGS");
        close(
            s.range_mean_m.unwrap(),
            tab["mean-m"].as_f64().unwrap(),
            5e-4,
            "table mean-m",
        );
        close(
            s.range_q99_m.unwrap(),
            tab["Q99-m"].as_f64().unwrap(),
            5e-4,
            "table Q99-m",
        );
    }
    assert_eq!(sims.len(), 8);
    eprintln!("{n} aggregate terms, max |Δ| = {max_d:.3e}");
}

#[test]
fn every_match_matches_matches_json() {
    let frames = frames();
    let sims = evaluate_similarity(&frames, &Rope3dConfig::default()).unwrap();
    let reference = json("matches.json");
    let mut max_d = 0.0f64;
    let mut total = 0;
    for s in &sims {
        let thr = format!("{:.1}", s.iou_threshold);
        let want = reference[&thr][&s.class].as_array().unwrap();
        assert_eq!(s.matches.len(), want.len(), "{thr} {}", s.class);
        for (i, (m, w)) in s.matches.iter().zip(want).enumerate() {
            assert_eq!(
                m.frame,
                w["frame"].as_str().unwrap(),
                "{thr} {} #{i}",
                s.class
            );
            for (k, got) in [
                ("dist_gt", m.dist_gt),
                ("delta_bottom4", m.delta_bottom4),
                ("ACS", m.acs),
                ("AOS", m.aos),
                ("AAS", m.aas),
                ("AGD", m.agd),
            ] {
                let v = w[k].as_f64().unwrap();
                max_d = max_d.max((got - v).abs());
                close(got, v, 1e-9, &format!("{thr} {} #{i} {k}", s.class));
            }
            total += 1;
        }
    }
    eprintln!("{total} matches, max |Δ| = {max_d:.3e}");
}

#[test]
fn rope3d_protocol_end_to_end() {
    // The full rope3d preset on the same set: the GT names are already coarse (car,
    // big_vehicle, …); a class map folds them to the AP classes Car and Bus.
    let d = set_dir();
    let mut cfg = EvalConfig::rope3d();
    let map = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(
        map.path(),
        r#"{"name":"coarse-to-kitti","map":{"car":"Car","big_vehicle":"Bus"}}"#,
    )
    .unwrap();
    cfg.class_map = Some(map.path().to_str().unwrap().to_string());
    let spec = FolderSpec {
        gt: d.join("label_2"),
        pred: d.join("pred"),
        denorm: Some(d.join("denorm")),
        calib: Some(d.join("calib")),
        ids_from: IdsFrom::Gt,
    };
    let r = cobev_eval::evaluate_folders(&spec, &cfg, &|| {}).unwrap();
    assert_eq!(r.similarity.len(), 8);
    // Rope = (8·AP + 2·S)/10 for Car and Bus at IoU 0.5 and 0.7.
    assert_eq!(r.rope_scores.len(), 4);
    for rs in &r.rope_scores {
        assert!((rs.rope - (8.0 * rs.ap + 2.0 * rs.s) / 10.0).abs() < 1e-12);
        let sim = r
            .similarity
            .iter()
            .find(|s| s.iou_threshold == rs.iou_threshold && s.class == rs.similarity_class)
            .unwrap();
        assert!((rs.s - 100.0 * sim.all.as_ref().unwrap().mean_s).abs() < 1e-12);
        let k = if rs.iou_threshold == 0.7 {
            "strict"
        } else {
            "loose"
        };
        assert_eq!(rs.setting, k);
        let ap =
            r.ap.ap_by_name(
                &rs.ap_class,
                "moderate",
                k,
                cobev_eval::Metric::D3,
                cobev_eval::ApMetric::R40,
            )
            .unwrap();
        assert_eq!(rs.ap, ap);
        assert!(rs.ap > 0.0);
    }
    // In-memory evaluation of the same frames gives the same similarity terms.
    let again = evaluate(&frames(), &cfg).unwrap();
    assert_eq!(again.similarity, r.similarity);
    let j = r.to_json();
    assert_eq!(j["rope3d"]["rope_scores"].as_array().unwrap().len(), 4);
    assert!(j["rope3d"]["similarity"][0].get("matches").is_none());
}
