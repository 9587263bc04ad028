//! The training and inference pipeline through the real binary, on a generated synthetic set
//! and the tiny config: train → checkpoint → (kill) → resume → eval → perturb → export →
//! infer, and the bad-input errors. A few optimizer steps only; nothing about accuracy or time
//! is asserted here (see scripts/learning_benchmark.sh).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::common::*;

/// (step, loss) of every training record of a run.
fn trace(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
        .collect()
}

/// The tiny model config, with decoding opened up so that an (almost) untrained model still
/// writes KITTI rows to compare.
fn model_config() -> serde_json::Value {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny.json");
    let mut m = json(&p);
    m["decode"]["score_threshold"] = 0.0.into();
    m["decode"]["kitti_score_threshold"] = 0.0.into();
    m["decode"]["max_num"] = 30.into();
    m["decode"]["post_max_size"] = 30.into();
    m
}

struct Setup {
    _dir: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    config: PathBuf,
}

fn setup() -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let data = root.join("data");
    synth_small(&data, &[]);
    let split = data.join("single-infrastructure-split-data.json");
    let spec = |split_name: &str| {
        serde_json::json!({"format": "dair", "root": data, "split": split_name,
                           "split_file": split})
    };
    let cfg = serde_json::json!({
        "model": model_config(),
        "data": {"train": spec("train"), "val": spec("val")},
        "train": {"epochs": 3, "batch_size": 2, "seed": 0, "lr": 0.001,
                  "schedule": {"milestones": [2], "gamma": 0.5},
                  "checkpoint_every_steps": 1, "val_every_epochs": 0, "prefetch": 1},
        "eval": {"protocol": "dair-v2x-i"}
    });
    let config = root.join("train.json");
    std::fs::write(&config, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    Setup {
        _dir: dir,
        root,
        data,
        config,
    }
}

fn det(score: f64, hwl: [f64; 3], loc: [f64; 3]) -> cobev_data::formats::kitti::KittiObject {
    let row = format!(
        "Car 0 0 0 0 0 10 10 {} {} {} {} {} {} 0.5 {score}",
        hwl[0], hwl[1], hwl[2], loc[0], loc[1], loc[2]
    );
    cobev_data::formats::kitti::parse_labels(&row, Path::new("test.txt"))
        .unwrap()
        .remove(0)
}

#[test]
fn pairing_follows_the_centres_not_a_sort_order() {
    // Two detections of equal rounded score whose sizes differ by 1e-4 the other way round in
    // the second list: sorting by (score, h, w, l) pairs each with the other object.
    let a = [
        det(0.9636, [1.5, 1.8, 4.2001], [5.0, 1.5, 40.0]),
        det(0.9636, [1.5, 1.8, 4.2000], [-6.0, 1.5, 25.0]),
    ];
    let b = [
        det(0.9636, [1.5, 1.8, 4.2000], [5.0, 1.5, 40.0002]),
        det(0.9636, [1.5, 1.8, 4.2001], [-6.0, 1.5, 25.0]),
    ];
    let mut sa = a.to_vec();
    let mut sb = b.to_vec();
    let key = |o: &cobev_data::formats::kitti::KittiObject| (o.l * 1e4).round() as i64;
    sa.sort_by_key(key);
    sb.sort_by_key(key);
    assert!(
        sa[0].location != sb[0].location,
        "the sort order pairs the wrong objects"
    );
    assert_eq!(
        pairing::pair_detections(&a, &b, 2e-3).unwrap(),
        [(0, 0), (1, 1)]
    );
    assert_eq!(
        pairing::pair_detections(&b, &a, 2e-3).unwrap(),
        [(0, 0), (1, 1)]
    );
    // Listed in the other order, the same pairs.
    let rev = [b[1].clone(), b[0].clone()];
    assert_eq!(
        pairing::pair_detections(&a, &rev, 2e-3).unwrap(),
        [(0, 1), (1, 0)]
    );
    // A field beyond the tolerance, a centre too far, a missing detection: errors.
    let mut far = b.to_vec();
    far[1].location[0] += 0.01;
    assert!(pairing::pair_detections(&a, &far, 2e-3)
        .unwrap_err()
        .contains("no partner"));
    let mut big = b.to_vec();
    big[0].h += 0.01;
    assert!(pairing::pair_detections(&a, &big, 2e-3)
        .unwrap_err()
        .starts_with("h:"));
    assert!(pairing::pair_detections(&a, &b[..1], 2e-3)
        .unwrap_err()
        .contains("2 detections against 1"));
    // The heading wraps: π and −π are one yaw.
    let (mut p, mut q) = (a.to_vec(), a.to_vec());
    p[0].rotation_y = std::f64::consts::PI - 1e-4;
    q[0].rotation_y = -std::f64::consts::PI + 1e-4;
    assert!(pairing::pair_detections(&p, &q, 2e-3).is_ok());
}

#[test]
fn train_kill_resume_eval_perturb_export_infer() {
    let t = setup();
    let c = s(&t.config);

    // An uninterrupted run of 4 steps.
    let full = t.root.join("full");
    let out = ok(&[
        "train",
        "--config",
        c,
        "--out",
        s(&full),
        "--max-steps",
        "4",
        "--quiet",
    ]);
    assert!(out.contains("trained to step 4"), "{out}");
    let full_trace = trace(&full);
    assert_eq!(full_trace.len(), 4);
    assert!(full_trace.iter().all(|p| p.1.is_finite()));
    assert!(full.join("loss.png").is_file());
    let st = json(&checkpoint(&full, 4).join("state.json"));
    assert_eq!(st["global_step"], 4);
    assert!(st["optimizer"]["steps"].as_object().unwrap().len() > 10);

    // The same run killed (SIGKILL) once its step-2 checkpoint exists, then resumed.
    let killed = t.root.join("killed");
    let mut child = cobev()
        .args([
            "train",
            "--config",
            c,
            "--out",
            s(&killed),
            "--max-steps",
            "4",
            "--quiet",
        ])
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !checkpoint(&killed, 2).join("state.json").is_file() {
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no checkpoint after 10 min"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("training ended before it was killed: {status}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    ok(&[
        "train",
        "--config",
        c,
        "--out",
        s(&killed),
        "--resume",
        "--max-steps",
        "4",
        "--quiet",
    ]);
    assert_eq!(trace(&killed), full_trace, "resumed trace differs");
    let leftovers: Vec<String> = std::fs::read_dir(killed.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // Without --resume an existing run is not overwritten.
    let err = fails(&[
        "train",
        "--config",
        c,
        "--out",
        s(&killed),
        "--max-steps",
        "1",
    ]);
    assert!(err.contains("--resume"), "{err}");

    // Evaluation of the checkpoint on the val split.
    let ck = checkpoint(&full, 4);
    let ev = t.root.join("eval");
    let text = ok(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--config",
        c,
        "--split",
        "val",
        "--out",
        s(&ev),
    ]);
    assert!(text.contains("AP|R40"), "{text}");
    let r = json(&ev.join("eval.json"));
    assert_eq!(r["protocol"], "dair-v2x-i");
    assert_eq!(r["num_frames"], 4);
    let preds: Vec<PathBuf> = std::fs::read_dir(ev.join("pred"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(preds.len(), 4);
    for p in &preds {
        let rows = cobev_data::formats::kitti::read_labels(p).unwrap();
        assert!(rows.iter().all(|o| o.score.is_some()));
    }
    let ev2 = t.root.join("eval-range");
    ok(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--config",
        c,
        "--split",
        "val",
        "--range",
        "0-30",
        "--out",
        s(&ev2),
    ]);
    let w = json(&ev2.join("eval.json"))["warnings"].to_string();
    assert!(w.contains("range 0–30 m"), "{w}");
    // BatchNorm statistics re-estimated on one batch: the command reads back what it wrote
    // (issue 24: a diverged size of 79 km was written, then refused by the reader). More
    // batches than the training split holds (2 of 2 frames) is an error, not a silent cap.
    let ev3 = t.root.join("eval-recal");
    let recal = |n: &str| {
        let mut a = vec![
            "eval",
            "--checkpoint",
            s(&ck),
            "--config",
            c,
            "--split",
            "val",
        ];
        a.extend_from_slice(&["--out", s(&ev3), "--recalibrate-bn", n, "--force"]);
        a.iter().map(|x| x.to_string()).collect::<Vec<String>>()
    };
    let args = recal("1");
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let args = recal("18446744073709551615");
    let err = fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        err.contains("--recalibrate-bn 18446744073709551615") && err.contains("allowed 1..=2"),
        "{err}"
    );

    // Robustness sweep: clean and roll rows.
    let pt = t.root.join("perturb");
    let text = ok(&[
        "perturb",
        "--checkpoint",
        s(&ck),
        "--config",
        c,
        "--roll",
        "--trials",
        "1",
        "--limit",
        "2",
        "--out",
        s(&pt),
    ]);
    assert!(text.contains("clean") && text.contains("roll"), "{text}");
    let r = json(&pt.join("robustness.json"));
    let rows: Vec<&str> = r["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["name"].as_str().unwrap())
        .collect();
    assert_eq!(rows, ["clean", "roll"]);

    // Export with the fixed camera of a val frame, then run the bundle on that frame's image.
    let first = preds
        .iter()
        .map(|p| p.file_stem().unwrap().to_string_lossy().to_string())
        .min()
        .unwrap();
    let bundle = t.root.join("bundle");
    ok(&[
        "export",
        "--checkpoint",
        s(&ck),
        "--config",
        c,
        "--camera",
        &first,
        "--out",
        s(&bundle),
    ]);
    let info = json(&bundle.join("bundle.json"));
    assert!(info["folded"].as_array().unwrap().len() > 40);
    assert!(bundle.join("camera_tables.safetensors").is_file());
    let img = t.data.join(format!("image/{first}.jpg"));
    let inf = t.root.join("infer");
    ok(&["infer", "--bundle", s(&bundle), s(&img), "--out", s(&inf)]);
    assert!(inf.join(format!("{first}.png")).is_file());
    let mine = cobev_data::formats::kitti::read_labels(inf.join(format!("{first}.txt"))).unwrap();
    let theirs =
        cobev_data::formats::kitti::read_labels(ev.join(format!("pred/{first}.txt"))).unwrap();
    assert!(!theirs.is_empty());
    assert_eq!(mine.len(), theirs.len());
    // Paired by centre, not by sorting: equal rounded scores would order by size, and a 1e-4
    // difference between the two paths would then swap two different objects.
    if let Err(e) = pairing::pair_detections(&mine, &theirs, 2e-3) {
        panic!("bundle against checkpoint on {first}: {e}");
    }
}

#[test]
fn bad_inputs_are_clear_errors_without_partial_checkpoints() {
    let t = setup();
    let base: serde_json::Value = json(&t.config);

    // Bad config values: named, nothing written.
    for (section, key, value) in [
        ("train", "batch_size", serde_json::json!(0)),
        ("train", "batch_size", serde_json::json!(1)),
        ("train", "lr", serde_json::json!(-1.0)),
    ] {
        let mut bad = base.clone();
        bad[section][key] = value;
        let p = t.root.join("bad.json");
        std::fs::write(&p, bad.to_string()).unwrap();
        let out = t.root.join("run-bad");
        let err = fails(&["train", "--config", s(&p), "--out", s(&out)]);
        assert!(
            err.contains(&format!("{section}.{key}")) && err.contains("bad.json"),
            "{err}"
        );
        assert!(!out.exists());
    }

    // A dataset with a missing image: named before anything is written.
    let img = t.data.join("image/000000.jpg");
    let saved = std::fs::read(&img).unwrap();
    std::fs::remove_file(&img).unwrap();
    let out = t.root.join("run-missing");
    let err = fails(&["train", "--config", s(&t.config), "--out", s(&out)]);
    assert!(
        err.contains("000000.jpg") && err.contains("missing"),
        "{err}"
    );
    assert!(!out.join("checkpoints").exists());
    std::fs::write(&img, saved).unwrap();

    // A checkpoint evaluated with another model config.
    let run = t.root.join("run");
    ok(&[
        "train",
        "--config",
        s(&t.config),
        "--out",
        s(&run),
        "--max-steps",
        "1",
        "--quiet",
    ]);
    let mut other = base.clone();
    other["model"]["head"]["head_conv"] = 8.into();
    let p2 = t.root.join("other.json");
    std::fs::write(&p2, other.to_string()).unwrap();
    let ck = checkpoint(&run, 1);
    let err = fails(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--config",
        s(&p2),
        "--out",
        s(&t.root.join("e")),
    ]);
    assert!(
        err.contains("another model config") && err.contains("head.head_conv"),
        "{err}"
    );
    // …and resumed with it: refused, the run folder unchanged.
    let err = fails(&["train", "--config", s(&p2), "--out", s(&run), "--resume"]);
    assert!(err.contains("head.head_conv"), "{err}");
    let names: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(names, ["step-00000001"]);
    // Decoding thresholds are not part of what the weights mean: a changed one is accepted.
    let mut loose = base.clone();
    loose["model"]["decode"]["kitti_score_threshold"] = 0.3.into();
    let p3 = t.root.join("loose.json");
    std::fs::write(&p3, loose.to_string()).unwrap();
    ok(&[
        "eval",
        "--checkpoint",
        s(&ck),
        "--config",
        s(&p3),
        "--limit",
        "1",
        "--out",
        s(&t.root.join("e3")),
    ]);
    // Not a checkpoint at all.
    let err = fails(&["eval", "--checkpoint", s(&t.data), "--config", s(&t.config)]);
    assert!(err.contains("state.json"), "{err}");
}
