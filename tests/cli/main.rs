//! The end-to-end tests that drive the `cobev` binary, as one test binary (each file a module;
//! registered by `cli/Cargo.toml`). Run one file's tests with `cargo test -p cobev-cli --test cli
//! <file>::`.

mod common;

mod bench_cli;
mod demo_checkpoint;
mod device_cli;
mod distill_cli;
mod eval_cli;
mod hostile_cli;
mod import_cli;
mod outputs_cli;
mod pipeline_cli;
mod synth_inspect;
