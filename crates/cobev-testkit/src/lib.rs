//! Test support shared by the workspace's test binaries, and by nothing a user runs: every crate
//! takes it as a dev-dependency only. It depends on no cobev crate, so any of them can use it
//! without a dependency circle.
//!
//! - [`fixtures`]: the files vendored in `tests/fixtures/` (reference tensors and metrics, real
//!   dataset files) and the readers of the reference tensors;
//! - [`fuzz`]: how long a fuzz target runs, and the seeded generator its mutations come from.
//!
//! (The finite-difference checker `cobev_ops::gradcheck` and the op cases
//! `cobev_ops::parity_cases` stay in the library: `cobev device-check` runs them on a GPU.)

pub mod fixtures;
pub mod fuzz;

/// Makes a FIFO at `p` (the hostile-input tests put one where an input file belongs).
#[cfg(unix)]
pub fn mkfifo(p: &std::path::Path) {
    let ok = std::process::Command::new("mkfifo")
        .arg(p)
        .status()
        .is_ok_and(|st| st.success());
    assert!(ok, "mkfifo {} failed", p.display());
}
