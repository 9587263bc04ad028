//! Whole commands under hostile input (issue 24): special files in place of inputs, absurd
//! numbers, and the log's colour codes. Each case must end in a clean error that names the
//! input, never a hang or a panic.

use std::time::{Duration, Instant};

use crate::common::*;

/// Runs `cobev args` and kills it after 60 s: a command that opens a FIFO blocks until some
/// writer comes, which would otherwise hang the suite. Returns (success, stderr).
fn run_watched(args: &[&str]) -> (bool, String) {
    let mut child = cobev()
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run cobev");
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            return (status.success(), err);
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("cobev {args:?} hung for 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[cfg(unix)]
#[test]
fn special_files_in_place_of_inputs_are_errors_that_name_them() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("config.json");
    cobev_testkit::mkfifo(&fifo);
    let f = s(&fifo);
    let out = dir.path().join("out");
    let o = s(&out);
    let cases: Vec<Vec<&str>> = vec![
        vec!["train", "--config", f, "--out", o],
        vec!["model-info", "--config", f],
        vec!["ceiling", "--config", f],
        vec!["model-info", "--config", "/dev/zero"],
    ];
    for args in cases {
        let (ok, err) = run_watched(&args);
        assert!(!ok, "cobev {args:?} should fail");
        assert!(!err.contains("panicked"), "cobev {args:?} panicked:\n{err}");
        let input = args[2];
        assert!(
            err.contains(input),
            "cobev {args:?}: the error does not name {input}:\n{err}"
        );
        assert!(
            err.contains("FIFO") || err.contains("character device"),
            "cobev {args:?}: {err}"
        );
    }
    assert!(
        !out.exists(),
        "a refused training created its output folder"
    );
}

#[test]
fn a_budget_beyond_a_year_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_train_config(dir.path());
    let out = dir.path().join("run");
    for m in ["1e300", "inf", "0", "-3"] {
        let flag = format!("--minutes={m}");
        let err = fails(&["train", "--config", s(&config), "--out", s(&out), &flag]);
        assert!(
            err.contains("--minutes") && err.contains("525600"),
            "{m}: {err}"
        );
    }
    assert!(!out.exists());
}

/// No colour codes in the log when stderr is not a terminal, nor with --color never; with
/// --color always they are there.
#[test]
fn the_log_has_no_colour_codes_unless_asked() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let log = |color: Option<&str>| {
        let _ = std::fs::remove_dir_all(&data);
        let mut c = cobev();
        c.env("RUST_LOG", "info");
        if let Some(v) = color {
            c.args(["--color", v]);
        }
        let out = c
            .args(["synth", "--out", s(&data), "--intersections", "1"])
            .args(["--frames-per-intersection", "1", "--image-scale", "0.25"])
            .output()
            .unwrap();
        assert!(out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    for color in [None, Some("never"), Some("auto")] {
        let err = log(color);
        assert!(err.contains("INFO"), "{color:?}: no log line: {err}");
        assert!(
            !err.contains('\u{1b}'),
            "{color:?}: ANSI codes in a piped log: {err:?}"
        );
    }
    assert!(log(Some("always")).contains('\u{1b}'));
}
