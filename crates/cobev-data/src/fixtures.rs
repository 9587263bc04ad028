//! Locating the reference fixtures and real dataset files the tests read. They live inside the
//! repository, in `tests/fixtures/` (see its README for where each came from), so a fresh clone
//! tests itself with nothing beside it. There is deliberately no lookup of anything outside the
//! repository (no environment variable, no search of parent folders).

use std::path::{Path, PathBuf};

/// The repository's `tests/fixtures/` folder, resolved from this crate's manifest directory at
/// compile time (`crates/cobev-data/../../tests/fixtures`).
pub fn fixtures_dir() -> PathBuf {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    // crates/cobev-data → the workspace root.
    let root = crate_dir.ancestors().nth(2).unwrap_or(crate_dir);
    root.join("tests/fixtures")
}

/// `tests/fixtures/<rel>`, e.g. `fixture_path("reference/kitti-eval/set_a")` or
/// `fixture_path("real/rope3d-demo")`. Panics with the path when it does not exist: for tests
/// only (the fixtures are part of the repository, so a missing one is a broken checkout).
pub fn fixture_path(rel: impl AsRef<Path>) -> PathBuf {
    let p = fixtures_dir().join(rel);
    assert!(
        p.exists(),
        "test fixture {} is missing from the repository (tests/fixtures/README.md lists them)",
        p.display()
    );
    p
}
