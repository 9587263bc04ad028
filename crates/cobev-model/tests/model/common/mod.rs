//! Loading the reference fixtures (`tests/fixtures/reference`, see its README) for the parity tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use cobev_data::fixtures::fixture_path;

pub fn fixture(rel: &str) -> PathBuf {
    fixture_path(format!("reference/{rel}"))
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

pub fn arr3(v: &serde_json::Value) -> [f64; 3] {
    let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    [a[0], a[1], a[2]]
}

/// The frustum and grid of a reference fixture case (`meta["config"]`: the reference's
/// `d_bound`, `height_bound`, `final_dim`, `downsample_factor` and `x/y/z_bound`).
pub fn fixture_configs(
    meta: &serde_json::Value,
) -> (
    cobev_model::lifting::frustum::FrustumConfig,
    cobev_model::config::GridConfig,
) {
    use cobev_model::lifting::frustum::{DepthBins, FrustumConfig, HeightBins};
    let c = &meta["config"];
    let [dmin, dmax, dstep] = arr3(&c["d_bound"]);
    let [hmin, hmax, hn] = arr3(&c["height_bound"]);
    let fd: Vec<usize> = serde_json::from_value(c["final_dim"].clone()).unwrap();
    let frustum = FrustumConfig {
        final_dim: [fd[0], fd[1]],
        downsample: c["downsample_factor"].as_u64().unwrap() as usize,
        depth: DepthBins {
            min: dmin,
            max: dmax,
            step: dstep,
        },
        height: HeightBins {
            min: hmin,
            max: hmax,
            count: hn as usize,
            alpha: 1.5,
        },
        rays: None,
    };
    let grid = cobev_model::config::GridConfig {
        x_bound: arr3(&c["x_bound"]),
        y_bound: arr3(&c["y_bound"]),
        z_bound: arr3(&c["z_bound"]),
    };
    (frustum, grid)
}
