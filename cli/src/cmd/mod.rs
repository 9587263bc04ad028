pub mod analyze;
pub mod bench;
pub mod classes;
pub mod eval;
