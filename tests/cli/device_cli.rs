//! `--device` and `cobev device-check` through the real binary. Without a GPU (and in the
//! default build, without the `cuda` feature) the check runs the device-generic paths on the
//! CPU: every op case and one training step of the tiny config against the CPU kernels.

use std::process::Command;

use crate::common::*;

#[test]
fn device_check_on_the_cpu_runs_every_op_and_a_training_step_through_the_generic_paths() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_train_config(dir.path());
    let out = dir.path().join("check.json");
    let stdout = ok(&[
        "device-check",
        "--device",
        "cpu",
        "--config",
        s(&config),
        "--timed",
        "0",
        "--json",
        s(&out),
    ]);
    assert!(stdout.contains("all checks passed"), "{stdout}");
    let r = json(&out);
    let ops = r["ops"].as_array().unwrap();
    for op in [
        "relu",
        "max_pool2d",
        "conv2d",
        "conv3d",
        "deform_conv2d",
        "voxel_pooling",
    ] {
        assert!(
            ops.iter()
                .any(|o| o["name"].as_str().unwrap().starts_with(op)),
            "no {op} case"
        );
    }
    let step = &r["steps"][0];
    let (a, b) = (
        step["reference"]["loss"].as_f64().unwrap(),
        step["device"]["loss"].as_f64().unwrap(),
    );
    assert!(
        a.is_finite() && a > 0.0 && (a - b).abs() <= 2e-3 * a,
        "{a} vs {b}"
    );
    assert!(step["device"]["grad_norm"].as_f64().unwrap() > 0.0);
    assert_eq!(r["passed"], true);
}

#[test]
fn a_gpu_without_the_cuda_build_or_a_bad_device_is_a_clear_error() {
    if cfg!(feature = "cuda") {
        return;
    }
    let e = fails(&["device-check", "--device", "cuda"]);
    assert!(
        e.contains("without the `cuda` feature") && e.contains("build_cuda.sh"),
        "{e}"
    );
    let e = fails(&[
        "train",
        "--config",
        "configs/train/tiny_synth.json",
        "--device",
        "cuda:1",
    ]);
    assert!(e.contains("without the `cuda` feature"), "{e}");
    let res = Command::new(env!("CARGO_BIN_EXE_cobev"))
        .args(["eval", "--device", "tpu"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success() && e.contains("cuda:N"), "{e}");
}
