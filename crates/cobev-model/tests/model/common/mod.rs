//! The reference fixtures of the parity tests (`cobev_testkit::fixtures`), and the frustum and
//! grid of a reference case.
#![allow(dead_code)]

pub use cobev_testkit::fixtures::{
    f64s, get, load, max_abs_diff, max_rel_diff, meta, reference as fixture,
};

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
