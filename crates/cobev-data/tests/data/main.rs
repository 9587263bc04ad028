//! cobev-data's integration tests as one test binary (each file a module). Run one file's tests
//! with `cargo test -p cobev-data --test data <file>::`.

use std::path::Path;

/// A KITTI label row (a real Rope3D car) for the malformed-input tests.
const ROW: &str =
    "car 0 0 4.6186 970.65 592.09 1233.72 874.64 1.0505 1.8402 4.3969 1.0406 1.8877 23.8995 4.6621";

/// Writes a file, creating its folder.
fn write(p: &Path, s: impl AsRef<[u8]>) {
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, s).unwrap();
}

/// Asserts that `r` is an error whose message contains every needle; returns the message.
fn has<T>(r: cobev_data::Result<T>, needles: &[&str]) -> String {
    let Err(e) = r else {
        panic!("expected an error mentioning {needles:?}, got Ok");
    };
    let m = e.to_string();
    for n in needles {
        assert!(m.contains(n), "`{n}` missing from: {m}");
    }
    m
}

mod augment;
mod dair_split;
mod frame_props;
mod fuzz_parsers;
mod input_policy;
mod malformed_inputs;
mod perturb;
mod real_rope3d;
mod roundtrip;
