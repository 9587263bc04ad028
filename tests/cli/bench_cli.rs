//! `cobev bench` through the real binary, on one small BEV layer (about a second):
//! it must time both backends, print the table with its totals and write it atomically.
//! No timing is asserted.

use std::process::Command;

use crate::common::*;

#[test]
fn bench_prints_and_writes_the_table() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("table.md");
    let res = Command::new(env!("CARGO_BIN_EXE_cobev"))
        .args(["bench", "--filter", "bev.l3.ds", "--reps", "1", "--out"])
        .arg(&out)
        .output()
        .expect("run cobev");
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&res.stderr)
    );
    // Only the layers whose name contains the filter, plus the totals.
    for name in ["bev.l3.ds", "1x1 s2 320→640 @32x32", "all layers"] {
        assert!(stdout.contains(name), "missing {name}:\n{stdout}");
    }
    assert!(!stdout.contains("bev.l3.3x3") && !stdout.contains("r50."));
    let written = std::fs::read_to_string(&out).unwrap();
    assert!(written.contains("| layer | shape |") && written.contains("speed-up"));
}

#[test]
fn bench_rejects_bad_arguments() {
    for args in [
        &["bench", "--reps", "0"][..],
        &["bench", "--filter", "no-such-layer"][..],
        &["bench", "--model", "r18"][..],
        &["bench", "--model", "train-step"][..],
        &["bench", "--config", "configs/train/tiny_synth.json"][..],
    ] {
        let res = Command::new(env!("CARGO_BIN_EXE_cobev"))
            .args(args)
            .output()
            .expect("run cobev");
        assert!(!res.status.success(), "cobev {args:?} should fail");
    }
}

/// `--model train-step` on the tiny config and the small synthetic set: every step timed in
/// its three parts, the medians and the peak RSS written as JSON, the loss finite and falling
/// on the repeated batch; the parameter count is `model-info`'s.
#[test]
fn train_step_bench_times_each_part_of_the_step() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_train_config(dir.path());
    let out = dir.path().join("step.json");
    let stdout = ok(&[
        "bench",
        "--model",
        "train-step",
        "--config",
        s(&config),
        "--steps",
        "3",
        "--warmup",
        "1",
        "--json",
        s(&out),
    ]);
    assert!(stdout.contains("median of 3 steps"), "{stdout}");
    let r = json(&out);
    let steps = r["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 4);
    assert_eq!(r["batch"], 2);
    assert!(steps[0]["warmup"].as_bool().unwrap() && !steps[1]["warmup"].as_bool().unwrap());
    for st in steps {
        for k in ["forward_s", "backward_s", "optimizer_s"] {
            assert!(st[k].as_f64().unwrap() > 0.0, "{k}: {st}");
        }
        assert!(st["loss"].as_f64().unwrap().is_finite());
    }
    let loss = |i: usize| steps[i]["loss"].as_f64().unwrap();
    assert!(
        loss(3) < loss(0),
        "the loss on one repeated batch should fall: {steps:?}"
    );
    assert!(r["peak_rss_bytes"].as_u64().unwrap() > 0);
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny.json");
    let info = ok(&["model-info", "--config", s(&model)]);
    let total = info.lines().find(|l| l.starts_with("total")).unwrap();
    assert!(
        total.contains(&r["parameters"].to_string()),
        "{total} vs {}",
        r["parameters"]
    );
}

/// `model-info --shapes` writes every tensor name and shape; the parameters among them (the
/// BatchNorm statistics aside) add up to the printed total.
#[test]
fn model_info_writes_the_tensor_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("shapes.json");
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny.json");
    let info = ok(&["model-info", "--config", s(&model), "--shapes", s(&out)]);
    let shapes = json(&out);
    let shapes = shapes.as_object().unwrap();
    assert_eq!(
        shapes["backbone.img_backbone.conv1.weight"],
        serde_json::json!([64, 3, 7, 7])
    );
    let params: u64 = shapes
        .iter()
        .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
        .map(|(_, v)| {
            v.as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap())
                .product::<u64>()
        })
        .sum();
    let total = info.lines().find(|l| l.starts_with("total")).unwrap();
    assert!(total.contains(&params.to_string()), "{total} vs {params}");
}
