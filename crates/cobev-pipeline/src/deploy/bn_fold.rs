//! Folding an eval-mode BatchNorm into the convolution before it.
//!
//! BatchNorm in eval mode is `y = x·s + (β − μ·s)` per channel with `s = γ/√(σ² + ε)`
//! (`cobev_model::nn::BatchNorm`). After a convolution `x = W∗u + b` this is the convolution
//! with `W′ = W·s` (scaled along the output-channel axis) and `b′ = (b − μ)·s + β`. The output
//! channel axis is 0 for `Conv2d`/`Conv3d` weights `[C_out, C_in, …]` and 1 for
//! `ConvTranspose2d` weights `[C_in, C_out, …]`. The arithmetic is done in f64 and the result
//! cast back to the weight's dtype.

use candle_core::{DType, Tensor};

use crate::error::{PipelineError, Result};

/// The statistics and affine parameters of one BatchNorm.
#[derive(Debug, Clone)]
pub struct BnParams {
    pub gamma: Option<Tensor>,
    pub beta: Option<Tensor>,
    pub mean: Tensor,
    pub var: Tensor,
    pub eps: f64,
}

/// The folded weight and bias.
pub fn fold_conv_bn(
    weight: &Tensor,
    bias: Option<&Tensor>,
    bn: &BnParams,
    out_axis: usize,
) -> Result<(Tensor, Tensor)> {
    let dt = weight.dtype();
    let dims = weight.dims();
    if out_axis >= dims.len() || dims.len() < 2 {
        return Err(PipelineError::invalid(format!(
            "BN folding: weight {dims:?} has no output axis {out_axis}"
        )));
    }
    let c = dims[out_axis];
    let f = |t: &Tensor, what: &str| -> Result<Tensor> {
        if t.dims() != [c] {
            return Err(PipelineError::invalid(format!(
                "BN folding: {what} {:?} does not match {c} output channels of weight {dims:?}",
                t.dims()
            )));
        }
        Ok(t.to_dtype(DType::F64)?)
    };
    let mean = f(&bn.mean, "running_mean")?;
    let var = f(&bn.var, "running_var")?;
    let inv_std = (var + bn.eps)?.sqrt()?.recip()?;
    let scale = match &bn.gamma {
        Some(g) => (f(g, "weight")? * &inv_std)?,
        None => inv_std,
    };
    let b0 = match bias {
        Some(b) => f(b, "conv bias")?,
        None => Tensor::zeros(c, DType::F64, weight.device())?,
    };
    let mut new_b = ((b0 - mean)? * &scale)?;
    if let Some(beta) = &bn.beta {
        new_b = (new_b + f(beta, "bias")?)?;
    }
    let mut shape = vec![1usize; dims.len()];
    shape[out_axis] = c;
    let w = weight
        .to_dtype(DType::F64)?
        .broadcast_mul(&scale.reshape(shape.as_slice())?)?;
    Ok((w.to_dtype(dt)?, new_b.to_dtype(dt)?))
}

/// The parameters that make a BatchNorm (of epsilon `eps`) the identity in eval mode:
/// γ = 1, β = 0, μ = 0 and σ² = 1 − ε, so `√(σ² + ε)` is 1 up to one rounding.
pub fn identity_bn(c: usize, eps: f64, dtype: DType) -> Result<BnParams> {
    let dev = candle_core::Device::Cpu;
    Ok(BnParams {
        gamma: Some(Tensor::ones(c, dtype, &dev)?),
        beta: Some(Tensor::zeros(c, dtype, &dev)?),
        mean: Tensor::zeros(c, dtype, &dev)?,
        var: Tensor::full(1.0 - eps, c, &dev)?.to_dtype(dtype)?,
        eps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};

    fn rand(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor {
        let mut rng = crate::training::init::var_rng(seed, "t");
        let n: usize = shape.iter().product();
        let v = crate::training::init::init_values(
            &candle_nn::Init::Uniform { lo, up: hi },
            &candle_core::Shape::from(n),
            &mut rng,
        );
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn bn_eval(x: &Tensor, p: &BnParams) -> Tensor {
        // The eval-mode formula of cobev_model's BatchNorm, along dim 1.
        let c = x.dim(1).unwrap();
        let mut shape = vec![1usize; x.rank()];
        shape[1] = c;
        let inv = (p.var.clone() + p.eps)
            .unwrap()
            .sqrt()
            .unwrap()
            .recip()
            .unwrap();
        let scale = (p.gamma.clone().unwrap() * &inv).unwrap();
        let shift = (p.beta.clone().unwrap() - (&p.mean * &scale).unwrap()).unwrap();
        x.broadcast_mul(&scale.reshape(shape.as_slice()).unwrap())
            .unwrap()
            .broadcast_add(&shift.reshape(shape.as_slice()).unwrap())
            .unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    fn params(c: usize) -> BnParams {
        BnParams {
            gamma: Some(rand(&[c], 2, 0.5, 1.5)),
            beta: Some(rand(&[c], 3, -1.0, 1.0)),
            mean: rand(&[c], 4, -0.5, 0.5),
            var: rand(&[c], 5, 0.1, 2.0),
            eps: 1e-3,
        }
    }

    #[test]
    fn folded_conv_equals_conv_then_bn() {
        let x = rand(&[2, 3, 9, 7], 1, -1.0, 1.0);
        let w = rand(&[5, 3, 3, 3], 6, -0.5, 0.5);
        let b = rand(&[5], 7, -0.2, 0.2);
        let p = params(5);
        let conv = candle_nn::Conv2d::new(w.clone(), Some(b.clone()), Default::default());
        let want = bn_eval(&conv.forward(&x).unwrap(), &p);
        let (w2, b2) = fold_conv_bn(&w, Some(&b), &p, 0).unwrap();
        let got = candle_nn::Conv2d::new(w2, Some(b2), Default::default())
            .forward(&x)
            .unwrap();
        assert!(max_diff(&want, &got) < 1e-12, "{}", max_diff(&want, &got));
        // Without a conv bias too.
        let conv = candle_nn::Conv2d::new(w.clone(), None, Default::default());
        let want = bn_eval(&conv.forward(&x).unwrap(), &p);
        let (w2, b2) = fold_conv_bn(&w, None, &p, 0).unwrap();
        let got = candle_nn::Conv2d::new(w2, Some(b2), Default::default())
            .forward(&x)
            .unwrap();
        assert!(max_diff(&want, &got) < 1e-12);
    }

    #[test]
    fn folded_transposed_conv_scales_axis_one() {
        let x = rand(&[1, 4, 5, 5], 8, -1.0, 1.0);
        let w = rand(&[4, 6, 2, 2], 9, -0.5, 0.5);
        let p = params(6);
        let cfg = candle_nn::ConvTranspose2dConfig {
            stride: 2,
            ..Default::default()
        };
        let want = bn_eval(
            &candle_nn::ConvTranspose2d::new(w.clone(), None, cfg)
                .forward(&x)
                .unwrap(),
            &p,
        );
        let (w2, b2) = fold_conv_bn(&w, None, &p, 1).unwrap();
        let got = candle_nn::ConvTranspose2d::new(w2, Some(b2), cfg)
            .forward(&x)
            .unwrap();
        assert!(max_diff(&want, &got) < 1e-12);
    }

    #[test]
    fn identity_bn_is_the_identity_and_mismatches_are_errors() {
        let x = rand(&[2, 3, 4, 4], 10, -3.0, 3.0)
            .to_dtype(DType::F32)
            .unwrap();
        let p = identity_bn(3, 1e-5, DType::F32).unwrap();
        let y = bn_eval(&x, &p);
        let d = max_diff(
            &x.to_dtype(DType::F64).unwrap(),
            &y.to_dtype(DType::F64).unwrap(),
        );
        assert!(d < 1e-6, "{d}");
        let w = rand(&[5, 3, 1, 1], 11, -1.0, 1.0);
        let e = fold_conv_bn(&w, None, &params(4), 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not match 5 output channels"), "{e}");
    }
}
