//! cobev-data's integration tests as one test binary (each file a module). Run one file's tests
//! with `cargo test -p cobev-data --test data <file>::`.

mod augment;
mod dair_split;
mod frame_props;
mod fuzz_parsers;
mod input_policy;
mod malformed_inputs;
mod perturb;
mod real_rope3d;
mod roundtrip;
