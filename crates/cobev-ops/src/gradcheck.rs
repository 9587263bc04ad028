//! Finite-difference gradient checker for candle graphs (custom ops and compositions alike).
//!
//! The check: everything runs in f64, the scalar under test is
//! `loss = Σ f(x) · R` with a fixed random cotangent `R` (so every output element matters, with
//! a different weight), and the analytic gradients from `loss.backward()` are compared with
//! central differences `(loss(x + ε e_k) − loss(x − ε e_k)) / 2ε`.
//!
//! An element passes when `|fd − an| ≤ atol + rtol · max(|fd|, |an|)`. Large inputs can be
//! checked on a random subset of their elements (`max_elems_per_input`); the subset is drawn
//! from the seeded RNG, so a failure is reproducible.

use candle_core::{bail, DType, Device, Result, Tensor, Var};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Settings of [`check_gradients`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradCheckConfig {
    /// Step of the central difference.
    pub eps: f64,
    pub atol: f64,
    pub rtol: f64,
    /// Check at most this many elements of each input (all of them when `None`).
    pub max_elems_per_input: Option<usize>,
    /// Seed of the cotangent `R` and of the element subset.
    pub seed: u64,
}

impl Default for GradCheckConfig {
    fn default() -> Self {
        GradCheckConfig {
            eps: 1e-6,
            atol: 1e-6,
            rtol: 1e-5,
            max_elems_per_input: None,
            seed: 0,
        }
    }
}

/// Worst disagreement found for one input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputReport {
    /// Number of elements compared.
    pub checked: usize,
    pub max_abs_err: f64,
    /// Largest `|fd − an| / max(|fd|, |an|, 1e-12)` over the compared elements.
    pub max_rel_err: f64,
    /// Largest analytic gradient magnitude seen (to judge whether the check was meaningful).
    pub max_abs_grad: f64,
}

/// Per-input results of a passing check, in the order of the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct GradCheckReport {
    pub inputs: Vec<InputReport>,
}

impl GradCheckReport {
    pub fn max_abs_err(&self) -> f64 {
        self.inputs
            .iter()
            .map(|r| r.max_abs_err)
            .fold(0.0, f64::max)
    }
    pub fn max_rel_err(&self) -> f64 {
        self.inputs
            .iter()
            .map(|r| r.max_rel_err)
            .fold(0.0, f64::max)
    }
}

/// max |a − b| over all elements (any float dtype, computed in f64): the comparison every
/// fast-vs-reference test makes.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    if a.dims() != b.dims() {
        bail!("max_abs_diff: shapes {:?} and {:?}", a.dims(), b.dims());
    }
    (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f64>()
}

/// Standard-normal f64 tensor of the given shape from a seeded RNG (candle has no CPU seeding).
pub fn seeded_randn(shape: &[usize], seed: u64, device: &Device) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    Tensor::from_vec(v, shape, device)
}

/// Uniform f64 tensor in `[lo, hi)` of the given shape from a seeded RNG.
pub fn seeded_uniform(
    shape: &[usize],
    lo: f64,
    hi: f64,
    seed: u64,
    device: &Device,
) -> Result<Tensor> {
    use rand::Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.gen_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, device)
}

/// How far two implementations of one function are apart on one input: their values and their
/// gradients for one random cotangent (see [`compare_paths`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PathDiff {
    /// max |a − b| of the outputs, and max |a| (the scale to judge it by).
    pub value: (f64, f64),
    /// Per input, the same pair for its gradient.
    pub grads: Vec<(f64, f64)>,
}

impl PathDiff {
    /// The largest error relative to its scale, over the value and every gradient.
    pub fn max_rel(&self) -> f64 {
        std::iter::once(self.value)
            .chain(self.grads.iter().copied())
            .map(|(d, s)| d / s.max(f64::MIN_POSITIVE))
            .fold(0.0, f64::max)
    }
}

/// Runs `a` on `inputs` and `b` on copies of them moved to `b_device`, backpropagates
/// `Σ f(x) · R` (one seeded cotangent `R`) through both, and compares outputs and gradients on
/// the CPU. This is how a device-generic path is held to the CPU kernels: on the CPU in the
/// tests, on a GPU in `cobev device-check`.
pub fn compare_paths<A, B>(
    a: A,
    b: B,
    inputs: &[Tensor],
    b_device: &Device,
    seed: u64,
) -> Result<PathDiff>
where
    A: Fn(&[Tensor]) -> Result<Tensor>,
    B: Fn(&[Tensor]) -> Result<Tensor>,
{
    let run = |f: &dyn Fn(&[Tensor]) -> Result<Tensor>, dev: &Device| -> Result<_> {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|x| Var::from_tensor(&x.detach().to_device(dev)?))
            .collect::<Result<_>>()?;
        let xs: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&xs)?;
        let r = seeded_randn(y.dims(), seed, &Device::Cpu)?
            .to_dtype(y.dtype())?
            .to_device(dev)?;
        let grads = (&y * &r)?.sum_all()?.backward()?;
        let gs = vars
            .iter()
            .map(|v| match grads.get(v.as_tensor()) {
                Some(g) => g.to_device(&Device::Cpu),
                None => v.as_tensor().zeros_like()?.to_device(&Device::Cpu),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((y.to_device(&Device::Cpu)?, gs))
    };
    let (ya, ga) = run(
        &a,
        &inputs.first().map_or(Device::Cpu, |x| x.device().clone()),
    )?;
    let (yb, gb) = run(&b, b_device)?;
    let pair = |a: &Tensor, b: &Tensor| -> Result<(f64, f64)> {
        let scale = a
            .to_dtype(DType::F64)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f64>()?;
        Ok((max_abs_diff(a, b)?, scale))
    };
    Ok(PathDiff {
        value: pair(&ya, &yb)?,
        grads: ga
            .iter()
            .zip(&gb)
            .map(|(a, b)| pair(a, b))
            .collect::<Result<_>>()?,
    })
}

/// Checks the gradients of `f` with respect to every tensor of `inputs` (all f64).
///
/// `f` must be a pure function of its inputs (train-mode BatchNorm is fine only if its running
/// statistics don't feed back into the output). It is called once with `Var`s to get the
/// analytic gradients, then twice per checked element with plain tensors.
///
/// Returns the per-input report, or an error describing the worst failing element.
pub fn check_gradients<F>(f: F, inputs: &[Tensor], cfg: &GradCheckConfig) -> Result<GradCheckReport>
where
    F: Fn(&[Tensor]) -> Result<Tensor>,
{
    for (i, x) in inputs.iter().enumerate() {
        if x.dtype() != DType::F64 {
            bail!(
                "gradcheck input {i} is {:?}; finite differences need f64",
                x.dtype()
            );
        }
    }
    let device = inputs
        .first()
        .map(|t| t.device().clone())
        .unwrap_or(Device::Cpu);
    let vars: Vec<Var> = inputs
        .iter()
        .map(|x| Var::from_tensor(&x.detach()))
        .collect::<Result<_>>()?;
    let var_tensors: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&var_tensors)?;
    if y.dtype() != DType::F64 {
        bail!("gradcheck output is {:?}; it must stay f64", y.dtype());
    }
    let r = seeded_randn(y.dims(), cfg.seed ^ 0x9e37_79b9_7f4a_7c15, &device)?;
    let loss = (&y * &r)?.sum_all()?;
    let grads = loss.backward()?;

    let eval = |xs: &[Tensor]| -> Result<f64> {
        let y = f(xs)?;
        (&y * &r)?.sum_all()?.to_scalar::<f64>()
    };

    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut reports = Vec::with_capacity(inputs.len());
    for (i, x) in inputs.iter().enumerate() {
        let n = x.elem_count();
        let analytic: Vec<f64> = match grads.get(vars[i].as_tensor()) {
            Some(g) => g.flatten_all()?.to_vec1()?,
            None => vec![0.0; n],
        };
        let base: Vec<f64> = x.flatten_all()?.to_vec1()?;
        let elems: Vec<usize> = match cfg.max_elems_per_input {
            Some(m) if m < n => {
                let mut v = sample(&mut rng, n, m).into_vec();
                v.sort_unstable();
                v
            }
            _ => (0..n).collect(),
        };
        let mut rep = InputReport {
            checked: elems.len(),
            max_abs_err: 0.0,
            max_rel_err: 0.0,
            max_abs_grad: analytic.iter().fold(0.0, |m, g| f64::max(m, g.abs())),
        };
        let mut probe = base.clone();
        for &k in &elems {
            let mut at = |delta: f64| -> Result<f64> {
                probe[k] = base[k] + delta;
                let xk = Tensor::from_slice(&probe, x.dims(), &device)?;
                let mut xs: Vec<Tensor> = inputs.to_vec();
                xs[i] = xk;
                let l = eval(&xs);
                probe[k] = base[k];
                l
            };
            let fd = (at(cfg.eps)? - at(-cfg.eps)?) / (2.0 * cfg.eps);
            let an = analytic[k];
            let err = (fd - an).abs();
            let scale = fd.abs().max(an.abs());
            if err > cfg.atol + cfg.rtol * scale {
                bail!(
                    "gradcheck failed for input {i} (shape {:?}) element {k}: finite difference \
                     {fd:.9e}, backward {an:.9e}, |diff| {err:.3e}",
                    x.dims()
                );
            }
            rep.max_abs_err = rep.max_abs_err.max(err);
            rep.max_rel_err = rep.max_rel_err.max(err / scale.max(1e-12));
        }
        reports.push(rep);
    }
    Ok(GradCheckReport { inputs: reports })
}

/// Checks the gradient of a whole module with respect to its input and every parameter.
///
/// The module is built once on a `VarMap` to learn its parameter names and shapes, and every
/// value is then drawn from the seeded RNG (candle's own init cannot be seeded): weights of
/// rank ≥ 2 ~ N(0, 1/fan_in), rank-1 `*.weight` (norm γ) ~ 1 + N(0, 0.2²), other rank-1
/// parameters ~ N(0, 0.1²); buffers (`running_mean` ~ N(0, 0.1²), `running_var` ~ U[0.5, 1.5])
/// stay constant. Each evaluation rebuilds the module from plain tensors
/// (`VarBuilder::from_tensors`), so every parameter is one input of the checked function:
/// input 0 is `x`, then the parameters in name order (returned alongside the report).
pub fn check_module_gradients<M>(
    build: &dyn Fn(candle_nn::VarBuilder) -> Result<M>,
    forward: &dyn Fn(&M, &Tensor) -> Result<Tensor>,
    x: &Tensor,
    cfg: &GradCheckConfig,
) -> Result<(GradCheckReport, Vec<String>)> {
    use candle_nn::{VarBuilder, VarMap};
    use rand::Rng;
    use std::collections::HashMap;
    let dev = x.device().clone();
    let vm = VarMap::new();
    build(VarBuilder::from_varmap(&vm, DType::F64, &dev))?;
    let mut shapes: Vec<(String, Vec<usize>)> = vm
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap poisoned".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    shapes.sort();
    let is_buffer = |n: &str| n.ends_with("running_mean") || n.ends_with("running_var");
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed);
    let mut draw = |shape: &[usize], f: &mut dyn FnMut(&mut ChaCha8Rng) -> f64| -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| f(&mut rng)).collect();
        Tensor::from_vec(v, shape, &dev)
    };
    let normal = |r: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(r) };
    let mut buffers = HashMap::new();
    let mut names = vec!["<input>".to_string()];
    let mut inputs = vec![x.clone()];
    for (name, shape) in &shapes {
        let t = if name.ends_with("running_var") {
            draw(shape, &mut |r| r.gen_range(0.5..1.5))?
        } else if is_buffer(name) {
            draw(shape, &mut |r| 0.1 * normal(r))?
        } else if shape.len() >= 2 {
            let fan_in = shape[1..].iter().product::<usize>().max(1) as f64;
            draw(shape, &mut |r| normal(r) / fan_in.sqrt())?
        } else if name.ends_with(".weight") {
            draw(shape, &mut |r| 1.0 + 0.2 * normal(r))?
        } else {
            draw(shape, &mut |r| 0.1 * normal(r))?
        };
        if is_buffer(name) {
            buffers.insert(name.clone(), t);
        } else {
            names.push(name.clone());
            inputs.push(t);
        }
    }
    let f = |ts: &[Tensor]| -> Result<Tensor> {
        let mut map = buffers.clone();
        for (n, t) in names[1..].iter().zip(&ts[1..]) {
            map.insert(n.clone(), t.clone());
        }
        let m = build(VarBuilder::from_tensors(map, DType::F64, &dev))?;
        forward(&m, &ts[0])
    };
    let rep = check_gradients(f, &inputs, cfg)
        .map_err(|e| candle_core::Error::Msg(format!("{e}\ninputs: {names:?}")))?;
    Ok((rep, names))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_on_a_correct_composition() {
        let dev = Device::Cpu;
        let a = seeded_randn(&[3, 4], 1, &dev).unwrap();
        let b = seeded_randn(&[4, 2], 2, &dev).unwrap();
        let rep = check_gradients(
            |x| x[0].matmul(&x[1])?.tanh(),
            &[a, b],
            &GradCheckConfig::default(),
        )
        .unwrap();
        assert_eq!(rep.inputs.len(), 2);
        assert_eq!(rep.inputs[0].checked, 12);
        assert!(rep.max_abs_err() < 1e-8, "{rep:?}");
    }

    /// The checker must catch a wrong gradient: candle 0.11's max_pool2d scales its gradient by
    /// 1/(k·k).
    #[test]
    fn detects_a_wrong_backward() {
        let dev = Device::Cpu;
        let x = seeded_randn(&[1, 1, 4, 4], 3, &dev).unwrap();
        let res = check_gradients(|x| x[0].max_pool2d(2), &[x], &GradCheckConfig::default());
        assert!(res.is_err(), "a known-wrong gradient passed: {res:?}");
    }

    #[test]
    fn rejects_f32_inputs() {
        let x = Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(check_gradients(|x| Ok(x[0].clone()), &[x], &GradCheckConfig::default()).is_err());
    }

    #[test]
    fn subset_is_respected() {
        let x = seeded_randn(&[50], 4, &Device::Cpu).unwrap();
        let cfg = GradCheckConfig {
            max_elems_per_input: Some(7),
            ..Default::default()
        };
        let rep = check_gradients(|x| x[0].sqr(), &[x], &cfg).unwrap();
        assert_eq!(rep.inputs[0].checked, 7);
    }
}
