//! Loading the reference fixtures (`shared/fixtures`, see its README) for the parity tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use cobev_data::shared::shared_path;

pub fn fixture(rel: &str) -> PathBuf {
    shared_path(format!("fixtures/{rel}"))
}

pub fn load(rel: &str) -> HashMap<String, Tensor> {
    let p = fixture(rel);
    candle_core::safetensors::load(&p, &Device::Cpu)
        .unwrap_or_else(|e| panic!("reading {}: {e}", p.display()))
}

pub fn meta(rel: &str) -> serde_json::Value {
    let p = fixture(rel);
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

pub fn get<'a>(m: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    m.get(k)
        .unwrap_or_else(|| panic!("fixture tensor {k} missing"))
}

/// Any numeric tensor as a flat f64 vector.
pub fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    cobev_ops::gradcheck::max_abs_diff(a, b).unwrap()
}

/// max |a − b| / max(|b|_∞, tiny): the error relative to the reference's largest magnitude.
pub fn max_rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    let scale = f64s(b)
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(1e-30);
    max_abs_diff(a, b) / scale
}
