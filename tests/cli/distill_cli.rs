//! BEV feature distillation through the real binary on a synthetic set with LiDAR
//! (docs/distillation.md): the teacher (tiny detector + LiDAR branch + fuser) trains a few
//! steps, a student distils a few steps from its checkpoint, the student checkpoint evaluates
//! and exports like any detector, and neither the teacher's nor the adapter's tensors reach the
//! bundle. Nothing about accuracy or time is asserted (scripts/distill_benchmark.sh measures
//! that).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::common::*;

fn tensor_names(p: &Path) -> BTreeSet<String> {
    candle_core::safetensors::load(p, &candle_core::Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .into_keys()
        .collect()
}

/// The training records of a run: (step, the `losses` parts).
fn records(run: &Path) -> Vec<(u64, serde_json::Value)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .map(|v| (v["step"].as_u64().unwrap(), v["losses"].clone()))
        .collect()
}

#[test]
fn teacher_trains_student_distils_export_has_only_the_student() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let data = root.join("data");
    synth_small(&data, &["--lidar"]);
    assert!(std::fs::read_dir(data.join("velodyne")).unwrap().count() >= 8);
    let split = data.join("single-infrastructure-split-data.json");
    let spec = |name: &str, points: bool| {
        serde_json::json!({"format": "dair", "root": data, "split": name, "split_file": split,
                           "load_points": points})
    };
    let model = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny.json");
    let train = serde_json::json!({"epochs": 2, "batch_size": 2, "seed": 0, "lr": 0.001,
                                   "checkpoint_every_steps": 2, "val_every_epochs": 0,
                                   "prefetch": 1});
    let teacher_cfg = serde_json::json!({
        "model": model,
        "data": {"train": spec("train", true), "val": spec("val", true)},
        "train": train,
        "teacher": {"lidar": {"z_bound": [-1.0, 3.0, 0.5], "channels": [4, 8],
                              "out_channels": 8}},
        "eval": {"protocol": "dair-v2x-i"}
    });
    let student_cfg = serde_json::json!({
        "model": model,
        "data": {"train": spec("train", true), "val": spec("val", false)},
        "train": train,
        "distill": {"low_weight": 1.0, "high_weight": 1.0, "response_weight": 1.0},
        "eval": {"protocol": "dair-v2x-i"}
    });
    let write = |name: &str, v: &serde_json::Value| {
        let p = root.join(name);
        std::fs::write(&p, serde_json::to_string_pretty(v).unwrap()).unwrap();
        p
    };
    let tcfg = write("teacher.json", &teacher_cfg);
    let scfg = write("student.json", &student_cfg);

    // Teacher: a few steps; its checkpoint holds the LiDAR branch and the fuser, and its stored
    // model config the teacher section.
    let truns = root.join("teacher");
    ok(&[
        "train",
        "--config",
        s(&tcfg),
        "--out",
        s(&truns),
        "--max-steps",
        "3",
        "--quiet",
    ]);
    let tck = checkpoint(&truns, 3);
    let tnames = tensor_names(&tck.join("model.safetensors"));
    assert!(tnames.iter().any(|n| n.starts_with("lidar_encoder.")));
    assert!(tnames.iter().any(|n| n.starts_with("fuser.")));
    assert!(tnames.iter().any(|n| n.starts_with("head.task_heads.")));
    assert!(json(&tck.join("state.json"))["model_config"]["teacher"]["lidar"].is_object());
    let trec = records(&truns);
    assert_eq!(trec.len(), 3);
    // The teacher evaluates like a detector, reading the frames' LiDAR too.
    let teval = root.join("teacher-eval");
    ok(&[
        "eval",
        "--config",
        s(&tcfg),
        "--checkpoint",
        s(&tck),
        "--split",
        "val",
        "--out",
        s(&teval),
    ]);
    assert!(
        json(&teval.join("eval.json"))["num_frames"]
            .as_u64()
            .unwrap()
            > 0
    );

    // Student: distils from the teacher's run folder (its latest checkpoint).
    let sruns = root.join("student");
    ok(&[
        "train",
        "--config",
        s(&scfg),
        "--out",
        s(&sruns),
        "--max-steps",
        "3",
        "--quiet",
        "--teacher",
        s(&truns),
    ]);
    let rec = records(&sruns);
    assert_eq!(rec.len(), 3);
    for (step, parts) in &rec {
        for k in [
            "heatmap",
            "bbox",
            "distill_low",
            "distill_high",
            "distill_response",
        ] {
            let v = parts[k]
                .as_f64()
                .unwrap_or_else(|| panic!("step {step}: no {k}"));
            assert!(v.is_finite() && v >= 0.0, "step {step}: {k} = {v}");
        }
        assert!(parts["distill_low"].as_f64().unwrap() > 0.0);
    }
    let sck = checkpoint(&sruns, 3);
    let snames = tensor_names(&sck.join("model.safetensors"));
    // The adapter is in the student's checkpoint (exact resume); the teacher is not.
    assert!(snames.iter().any(|n| n.starts_with("distill_adapter.")));
    assert!(!snames
        .iter()
        .any(|n| n.starts_with("lidar_encoder.") || n.starts_with("fuser.")));
    let st = json(&sck.join("state.json"));
    assert!(st["model_config"].get("teacher").is_none());
    assert_eq!(
        st["train_config"]["distill_teacher"]["global_step"].as_u64(),
        Some(3)
    );
    // Resuming the distillation continues from the checkpoint.
    ok(&[
        "train",
        "--config",
        s(&scfg),
        "--out",
        s(&sruns),
        "--max-steps",
        "4",
        "--quiet",
        "--resume",
        "--teacher",
        s(&tck),
    ]);
    let resumed = records(&sruns);
    assert_eq!(resumed.len(), 4);
    // … exactly: an uninterrupted 4-step distillation logs the same losses bit for bit (the
    // adapter and its optimizer moments are in the checkpoint, the teacher is deterministic).
    let straight = root.join("student-straight");
    ok(&[
        "train",
        "--config",
        s(&scfg),
        "--out",
        s(&straight),
        "--max-steps",
        "4",
        "--quiet",
        "--teacher",
        s(&tck),
    ]);
    assert_eq!(records(&straight), resumed);

    // The distilled student is a plain detector for evaluation and export.
    ok(&[
        "eval",
        "--config",
        s(&scfg),
        "--checkpoint",
        s(&checkpoint(&sruns, 4)),
        "--split",
        "val",
        "--out",
        s(&root.join("eval")),
    ]);
    let bundle = root.join("bundle");
    ok(&[
        "export",
        "--config",
        s(&scfg),
        "--checkpoint",
        s(&checkpoint(&sruns, 4)),
        "--out",
        s(&bundle),
    ]);
    let bnames = tensor_names(&bundle.join("weights.safetensors"));
    assert!(!bnames.is_empty());
    for n in &bnames {
        assert!(
            !n.starts_with("distill_adapter.")
                && !n.starts_with("lidar_encoder.")
                && !n.starts_with("fuser."),
            "training-only tensor {n} in the bundle"
        );
    }
    assert!(bnames.iter().any(|n| n.starts_with("head.task_heads.")));

    // Wrong uses are clear errors: a student checkpoint as the teacher, a teacher config as a
    // student, a teacher on data without LiDAR.
    let e = fails(&[
        "train",
        "--config",
        s(&scfg),
        "--out",
        s(&root.join("bad1")),
        "--max-steps",
        "1",
        "--teacher",
        s(&sck),
    ]);
    assert!(e.contains("not a teacher checkpoint"), "{e}");
    let e = fails(&[
        "train",
        "--config",
        s(&tcfg),
        "--out",
        s(&root.join("bad2")),
        "--max-steps",
        "1",
        "--teacher",
        s(&tck),
    ]);
    assert!(e.contains("teacher"), "{e}");
    // One frame's point cloud goes missing.
    let pcd = std::fs::read_dir(data.join("velodyne"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    std::fs::remove_file(pcd).unwrap();
    let e = fails(&[
        "train",
        "--config",
        s(&tcfg),
        "--out",
        s(&root.join("bad3")),
        "--max-steps",
        "1",
    ]);
    assert!(e.contains("point-cloud file") || e.contains(".pcd"), "{e}");
}
