//! cobev-pipeline's integration tests as one test binary (each file a module). Run one file's
//! tests with `cargo test -p cobev-pipeline --test pipeline <file>::`.

mod fuzz_configs;
mod fuzz_torch_files;
mod import;
