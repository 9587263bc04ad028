//! cobev-pipeline's integration tests as one test binary (each file a module). Run one file's
//! tests with `cargo test -p cobev-pipeline --test pipeline <file>::`.

// Shared with the other crates' tests.
#[path = "../../../cobev-model/tests/model/common/mod.rs"]
mod common;
#[path = "../../../cobev-data/tests/data/fuzz_budget.rs"]
mod fuzz_budget;

mod fuzz_configs;
mod fuzz_torch_files;
mod import;
