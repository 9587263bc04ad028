//! Helpers shared by the tests that drive the real `cobev` binary.
#![allow(dead_code)] // each test file uses its own subset

pub mod pairing;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn cobev() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cobev"));
    c.env("RUST_LOG", "warn");
    c
}

pub fn run(args: &[&str]) -> Output {
    cobev().args(args).output().expect("run cobev")
}

/// Runs a command that must succeed; returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let out = run(args);
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "cobev {args:?} failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// Runs a command that must fail cleanly; returns its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = run(args);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "cobev {args:?} should fail");
    assert!(!err.contains("panicked"), "cobev {args:?} panicked:\n{err}");
    err
}

pub fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The checkpoint folder of `step` in a run.
pub fn checkpoint(run: &Path, step: u64) -> PathBuf {
    run.join("checkpoints").join(format!("step-{step:08}"))
}

/// The small synthetic set the CLI tests train on: 2 intersections × 4 frames at half scale,
/// every second frame in val, no heterologous cameras; `extra` adds flags (`--lidar`).
pub fn synth_small(data: &Path, extra: &[&str]) {
    let mut args = vec!["synth", "--out", s(data)];
    args.extend_from_slice(extra);
    args.extend_from_slice(&[
        "--intersections",
        "2",
        "--frames-per-intersection",
        "4",
        "--heterologous-every",
        "0",
        "--val-every",
        "2",
        "--image-scale",
        "0.5",
    ]);
    ok(&args);
}

/// The small synthetic set (`synth_small`) under `dir/data` and a training config of the tiny
/// model on its training split (batch 2), written to `dir/train.json`.
pub fn tiny_train_config(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    synth_small(&data, &[]);
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny.json");
    let cfg = serde_json::json!({
        "model": model,
        "data": {"train": {"format": "dair", "root": data, "split": "train",
                           "split_file": data.join("single-infrastructure-split-data.json")}},
        "train": {"epochs": 1, "batch_size": 2, "lr": 0.002},
        "eval": {"protocol": "dair-v2x-i"}
    });
    let config = dir.join("train.json");
    std::fs::write(&config, cfg.to_string()).unwrap();
    config
}
