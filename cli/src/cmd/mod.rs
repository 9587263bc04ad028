pub mod analyze;
pub mod bench;
pub mod classes;
pub mod demo;
pub mod eval;
pub mod inspect;
pub mod model_info;
pub mod synth;
