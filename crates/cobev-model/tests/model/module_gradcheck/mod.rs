//! Finite-difference gradient checks of whole modules (every parameter and the input), in
//! f64, through `cobev_ops::gradcheck`.
//!
//! The module is built once on a `VarMap` to learn its parameter names and shapes; the check
//! then rebuilds it from plain tensors (`VarBuilder::from_tensors`) at every evaluation, so
//! each parameter is one input of the checked function. BatchNorm running statistics are
//! constants.
//!
//! Every parameter is drawn from a seeded generator (candle cannot seed its own): BN γ around
//! 1, biases and β around 0, weights N(0, 1/fan_in). That makes each check reproducible — a
//! finite difference is only meaningful away from the kinks of ReLU, max and |·|, and with
//! unseeded weights an occasional run would straddle one — and it keeps any γ off 0 (mmdet's
//! `zero_init_residual`) and the DCN offsets off the integer grid (zero-initialised offset
//! convs sample exactly on the kinks of bilinear interpolation).

#![allow(dead_code)]

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_ops::gradcheck::{check_gradients, seeded_randn, GradCheckConfig, GradCheckReport};

pub fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// Checks d(forward(module, x))/d(x, every parameter). Returns the report and the parameter
/// names in input order (input 0 is `x`).
pub fn check_module<M>(
    build: &dyn Fn(VarBuilder) -> Result<M>,
    forward: &dyn Fn(&M, &Tensor) -> Result<Tensor>,
    x: Tensor,
    max_elems: usize,
    seed: u64,
) -> (GradCheckReport, Vec<String>) {
    check_module_params(build, forward, x, max_elems, seed, &|_| true)
}

/// [`check_module`] with only the parameters `select` accepts as checked inputs (the others
/// stay at their drawn values as constants).
pub fn check_module_params<M>(
    build: &dyn Fn(VarBuilder) -> Result<M>,
    forward: &dyn Fn(&M, &Tensor) -> Result<Tensor>,
    x: Tensor,
    max_elems: usize,
    seed: u64,
    select: &dyn Fn(&str) -> bool,
) -> (GradCheckReport, Vec<String>) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    build(VarBuilder::from_varmap(&vm, DType::F64, &dev)).unwrap();
    let mut all: Vec<(String, Tensor)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    let (params, mut buffers): (Vec<_>, Vec<_>) = all.into_iter().partition(|(n, _)| !is_buffer(n));
    let mut inputs = vec![x];
    let mut names = vec!["<input>".to_string()];
    let mut checked = Vec::new();
    for (i, (n, t)) in params.iter().enumerate() {
        let noise = seeded_randn(t.dims(), seed * 1000 + i as u64, &dev).unwrap();
        let v = if t.rank() == 1 && n.ends_with(".weight") {
            // BN γ around 1.
            (noise * 0.2).unwrap().affine(1.0, 1.0).unwrap()
        } else if t.rank() == 1 {
            (noise * 0.1).unwrap()
        } else {
            let fan_in: usize = t.dims()[1..].iter().product();
            (noise / (fan_in.max(1) as f64).sqrt()).unwrap()
        };
        if select(n) {
            inputs.push(v);
            names.push(n.clone());
            checked.push(n.clone());
        } else {
            buffers.push((n.clone(), v));
        }
    }
    let param_names = checked;
    let f = |ts: &[Tensor]| -> Result<Tensor> {
        let mut map: HashMap<String, Tensor> = buffers.iter().cloned().collect();
        for (n, t) in param_names.iter().zip(&ts[1..]) {
            map.insert(n.clone(), t.clone());
        }
        let m = build(VarBuilder::from_tensors(map, DType::F64, &Device::Cpu))?;
        forward(&m, &ts[0])
    };
    let cfg = GradCheckConfig {
        max_elems_per_input: Some(max_elems),
        seed,
        ..Default::default()
    };
    let rep =
        check_gradients(f, &inputs, &cfg).unwrap_or_else(|e| panic!("{e}\ninputs: {names:?}"));
    (rep, names)
}

/// Every input must have received a non-zero gradient (a check of zeros proves nothing).
pub fn assert_all_touched(rep: &GradCheckReport, names: &[String]) {
    for (r, n) in rep.inputs.iter().zip(names) {
        assert!(r.max_abs_grad > 0.0, "`{n}` got no gradient: {r:?}");
    }
}
