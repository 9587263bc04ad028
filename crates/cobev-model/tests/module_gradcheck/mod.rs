//! Finite-difference gradient checks of whole modules (every parameter and the input), in
//! f64, through `cobev_ops::gradcheck`.
//!
//! The module is built once on a `VarMap` to learn its parameter names and shapes; the check
//! then rebuilds it from plain tensors (`VarBuilder::from_tensors`) at every evaluation, so
//! each parameter is one input of the checked function. BatchNorm running statistics are
//! constants. Parameter values are re-drawn (seeded) so no γ starts at 0 (mmdet's
//! `zero_init_residual`), which would hide gradients behind it.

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
    let (params, buffers): (Vec<_>, Vec<_>) = all.into_iter().partition(|(n, _)| !is_buffer(n));
    let mut inputs = vec![x];
    let mut names = vec!["<input>".to_string()];
    for (i, (n, t)) in params.iter().enumerate() {
        let noise = seeded_randn(t.dims(), seed * 1000 + i as u64, &dev).unwrap();
        let v = if t.rank() == 1 && n.ends_with(".weight") {
            // BN γ around 1.
            (noise * 0.2).unwrap().affine(1.0, 1.0).unwrap()
        } else if t.rank() == 1 {
            (noise * 0.1).unwrap()
        } else {
            t.clone()
        };
        inputs.push(v);
        names.push(n.clone());
    }
    let param_names: Vec<String> = params.iter().map(|(n, _)| n.clone()).collect();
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
