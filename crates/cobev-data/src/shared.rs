//! Locating the project's shared reference material (`shared/`: the paper, the reference-code
//! fixtures and the real dataset files). It lives beside the repository, not in it.

use std::path::{Path, PathBuf};

/// The `shared/` directory: `$COBEV_SHARED` if set, otherwise the first `shared/` (holding a
/// `fixtures/` folder) found beside the current directory, the workspace, or any of their
/// ancestors. `None` if there is none: tests that need it fail with a message saying so.
pub fn shared_dir() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("COBEV_SHARED") {
        return Some(PathBuf::from(p));
    }
    let starts = [
        std::env::current_dir().ok(),
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR"))),
    ];
    for start in starts.into_iter().flatten() {
        for dir in start.ancestors() {
            for cand in [dir.join("shared"), dir.join("../shared")] {
                if cand.join("fixtures").is_dir() {
                    return Some(cand.canonicalize().unwrap_or(cand));
                }
            }
        }
    }
    None
}

/// `shared_dir()/rel`, panicking with an actionable message when the material is absent. For
/// tests only.
pub fn shared_path(rel: impl AsRef<Path>) -> PathBuf {
    let base = shared_dir().expect(
        "the shared reference material (shared/fixtures, shared/real) was not found beside the \
         repository; set COBEV_SHARED to its path",
    );
    base.join(rel)
}
