//! `cobev eval` and `cobev analyze` through the real binary, on the reference fixtures.

use cobev_testkit::fixtures::fixture_path;

use crate::common::*;

#[test]
fn eval_prints_the_reference_table_and_writes_json() {
    let set = fixture_path("reference/kitti-eval/set_a");
    let (pred, gt) = (set.join("pred"), set.join("gt"));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval.json");
    let text = ok(&[
        "eval",
        "--pred",
        pred.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--protocol",
        "kitti",
        "--ids-from",
        "pred",
        "--json",
        out.to_str().unwrap(),
    ]);
    let reference = json(&set.join("reference.json"));
    let table = reference["results"]["R40"]["result_text"].as_str().unwrap();
    assert!(
        text.contains(table),
        "printed table differs from the reference:\n{text}"
    );
    let j = json(&out);
    assert_eq!(j["protocol"], "kitti");
    for (m, key) in [("3d", "3d"), ("bev", "bev"), ("bbox", "bbox")] {
        let got = j["results"]["R11"]["ap"]["Cyclist"]["loose"][m]["hard"]
            .as_f64()
            .unwrap();
        let want = reference["results"]["R11"]["ap"]["Cyclist"]["loose"][key]["hard"]
            .as_f64()
            .unwrap();
        assert!((got - want).abs() < 1e-4, "{m}: {got} vs {want}");
    }
}

#[test]
fn bad_inputs_fail_with_the_file_named() {
    let set = fixture_path("reference/kitti-eval/set_a");
    let dir = tempfile::tempdir().unwrap();
    let pred = dir.path().join("pred");
    std::fs::create_dir_all(&pred).unwrap();
    std::fs::write(
        pred.join("000000.txt"),
        "Car -1 -1 0.1 1 2 3 4 1.5 1.8 4.2 0 1.6 20 0.3 nan\n",
    )
    .unwrap();
    let out = run(&[
        "eval",
        "--pred",
        pred.to_str().unwrap(),
        "--gt",
        set.join("gt").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("000000.txt:1") && err.contains("not finite"),
        "{err}"
    );
    // Rope3D similarity without ground planes: an actionable error.
    let out = run(&[
        "eval",
        "--protocol",
        "rope3d",
        "--pred",
        pred.to_str().unwrap(),
        "--gt",
        set.join("gt").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--denorm"));
}

#[test]
fn rope3d_eval_and_analyze_write_their_files() {
    let set = fixture_path("reference/rope3d-eval/set_a");
    let dir = tempfile::tempdir().unwrap();
    let (res, m) = (dir.path().join("r.json"), dir.path().join("m.json"));
    let p = |s: &str| set.join(s).to_str().unwrap().to_string();
    let text = ok(&[
        "eval",
        "--protocol",
        "rope3d",
        "--pred",
        &p("pred"),
        "--gt",
        &p("label_2"),
        "--denorm",
        &p("denorm"),
        "--json",
        res.to_str().unwrap(),
        "--matches",
        m.to_str().unwrap(),
    ]);
    assert!(text.contains("Rope3D similarity"), "{text}");
    let j = json(&res);
    let sims = j["rope3d"]["similarity"].as_array().unwrap();
    assert_eq!(sims.len(), 8);
    let reference = json(&set.join("reference.json"));
    let car = sims
        .iter()
        .find(|s| s["class"] == "car" && s["iou_threshold"] == 0.5)
        .unwrap();
    let want = reference["results"]["0.5"]["car"]["ACS"].as_f64().unwrap();
    assert!((car["all"]["ACS"].as_f64().unwrap() - want).abs() < 1e-9);
    assert_eq!(
        json(&m)["0.7"]["pedestrian"].as_array().unwrap().len() as u64,
        reference["results"]["0.7"]["pedestrian"]["matched_count"]
            .as_u64()
            .unwrap()
    );

    let (aj, ap) = (dir.path().join("a.json"), dir.path().join("a.png"));
    ok(&[
        "analyze",
        "--by",
        "height",
        "--protocol",
        "kitti",
        "--class-map",
        "rope3d-kitti",
        "--pred",
        &p("pred"),
        "--gt",
        &p("label_2"),
        "--denorm",
        &p("denorm"),
        "--json",
        aj.to_str().unwrap(),
        "--png",
        ap.to_str().unwrap(),
    ]);
    let a = json(&aj);
    assert_eq!(a["analysis"], "height");
    let frames: u64 = a["bins"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["num_frames"].as_u64().unwrap())
        .sum();
    assert_eq!(frames, 200);
    let img = image::open(&ap).unwrap();
    assert_eq!((img.width(), img.height()), (1200, 700));
}
