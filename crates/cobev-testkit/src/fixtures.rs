//! The reference fixtures and real dataset files the tests read, and readers of the reference
//! tensors. They live inside the repository, in `tests/fixtures/` (see its README for where each
//! came from), so a fresh clone tests itself with nothing beside it. There is deliberately no
//! lookup of anything outside the repository (no environment variable, no search of parent
//! folders). Everything here panics with the path on a problem: a missing or unreadable fixture
//! is a broken checkout, and the test should say which file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

/// The repository's `tests/fixtures/` folder, resolved from this crate's manifest directory at
/// compile time (`crates/cobev-testkit/../../tests/fixtures`).
pub fn fixtures_dir() -> PathBuf {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    // crates/cobev-testkit → the workspace root.
    let root = crate_dir.ancestors().nth(2).unwrap_or(crate_dir);
    root.join("tests/fixtures")
}

/// `tests/fixtures/<rel>`, e.g. `fixture_path("reference/kitti-eval/set_a")` or
/// `fixture_path("real/rope3d-demo")`. Panics with the path when it does not exist.
pub fn fixture_path(rel: impl AsRef<Path>) -> PathBuf {
    let p = fixtures_dir().join(rel);
    assert!(
        p.exists(),
        "test fixture {} is missing from the repository (tests/fixtures/README.md lists them)",
        p.display()
    );
    p
}

/// `tests/fixtures/reference/<rel>`: a file the reference implementations produced.
pub fn reference(rel: &str) -> PathBuf {
    fixture_path(format!("reference/{rel}"))
}

/// The tensors of a reference safetensors file, on the CPU.
pub fn load(rel: &str) -> HashMap<String, Tensor> {
    let p = reference(rel);
    candle_core::safetensors::load(&p, &Device::Cpu)
        .unwrap_or_else(|e| panic!("reading {}: {e}", p.display()))
}

/// A reference case's JSON metadata.
pub fn meta(rel: &str) -> serde_json::Value {
    let p = reference(rel);
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn get<'a>(m: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    m.get(k)
        .unwrap_or_else(|| panic!("fixture tensor {k} missing"))
}

/// Any numeric tensor as a flat f64 vector.
pub fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .unwrap_or_else(|e| panic!("tensor to f64: {e}"))
}

/// max |a − b| over all elements, in f64; NaN when any difference is NaN, so that a tolerance
/// check fails on it. Panics when the shapes differ.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "max_abs_diff: shapes differ");
    f64s(a).iter().zip(f64s(b)).fold(0.0f64, |m, (x, y)| {
        let d = (x - y).abs();
        if m.is_nan() || d.is_nan() {
            f64::NAN
        } else {
            m.max(d)
        }
    })
}

/// max |a − b| / max(|b|_∞, tiny): the error relative to the reference's largest magnitude.
pub fn max_rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = f64s(b)
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(1e-30);
    max_abs_diff(a, b) / scale
}
