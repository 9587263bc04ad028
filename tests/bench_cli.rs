//! `cobev bench` through the real binary, on one small BEV layer (about a second):
//! it must time both backends, print the table with its totals and write it atomically.
//! No timing is asserted.

use std::process::Command;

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
    ] {
        let res = Command::new(env!("CARGO_BIN_EXE_cobev"))
            .args(args)
            .output()
            .expect("run cobev");
        assert!(!res.status.success(), "cobev {args:?} should fail");
    }
}
