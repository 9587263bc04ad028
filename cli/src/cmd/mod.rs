pub mod analyze;
pub mod classes;
pub mod eval;
