//! Gradient-norm clipping as `torch.nn.utils.clip_grad_norm_` (Lightning's
//! `gradient_clip_val=5`, algorithm "norm"): the global L2 norm over every gradient, and when it
//! exceeds `max_norm` every gradient is multiplied by `max_norm / (norm + 1e-6)`.

use candle_core::backprop::GradStore;
use candle_core::{DType, Var};

use crate::error::Result;

/// The global L2 norm of the gradients of `vars` (in the given order, accumulated in f64).
/// Vars without a gradient count as zero. Non-finite gradients give a non-finite norm.
pub fn grad_norm<'a>(grads: &GradStore, vars: impl IntoIterator<Item = &'a Var>) -> Result<f64> {
    let mut sq = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt())
}

/// Clips in place and returns the norm before clipping. A non-finite norm is returned as is and
/// nothing is scaled (the caller stops training on it).
pub fn clip_grad_norm<'a>(
    grads: &mut GradStore,
    vars: impl IntoIterator<Item = &'a Var> + Clone,
    max_norm: f64,
) -> Result<f64> {
    let norm = grad_norm(grads, vars.clone())?;
    if !norm.is_finite() {
        return Ok(norm);
    }
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = g.affine(coef, 0.0)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    fn setup() -> (Var, Var, GradStore) {
        let a = Var::from_tensor(&Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[3.0f32], &Device::Cpu).unwrap()).unwrap();
        // loss = 3·a0 + 4·a1 + 12·b → grads (3, 4) and 12: global norm 13.
        let w = Tensor::new(&[3.0f32, 4.0], &Device::Cpu).unwrap();
        let l = ((a.as_tensor() * w).unwrap().sum_all().unwrap()
            + b.as_tensor().affine(12.0, 0.0).unwrap().sum_all().unwrap())
        .unwrap();
        let g = l.backward().unwrap();
        (a, b, g)
    }

    #[test]
    fn clips_to_max_norm_like_pytorch() {
        let (a, b, mut g) = setup();
        let n = clip_grad_norm(&mut g, [&a, &b], 5.0).unwrap();
        assert!((n - 13.0).abs() < 1e-9);
        let after = grad_norm(&g, [&a, &b]).unwrap();
        assert!((after - 5.0 * 13.0 / (13.0 + 1e-6)).abs() < 1e-5, "{after}");
        let ga: Vec<f32> = g.get(a.as_tensor()).unwrap().to_vec1().unwrap();
        assert!((ga[0] - 3.0 * 5.0 / 13.0).abs() < 1e-5);
    }

    #[test]
    fn leaves_small_gradients_alone() {
        let (a, b, mut g) = setup();
        let n = clip_grad_norm(&mut g, [&a, &b], 100.0).unwrap();
        assert!((n - 13.0).abs() < 1e-9);
        let gb: Vec<f32> = g.get(b.as_tensor()).unwrap().to_vec1().unwrap();
        assert_eq!(gb, vec![12.0]);
    }

    #[test]
    fn non_finite_norm_is_reported() {
        let a = Var::from_tensor(&Tensor::new(&[1.0f32], &Device::Cpu).unwrap()).unwrap();
        let l = a
            .as_tensor()
            .affine(f64::INFINITY, 0.0)
            .unwrap()
            .sum_all()
            .unwrap();
        let mut g = l.backward().unwrap();
        let n = clip_grad_norm(&mut g, [&a], 5.0).unwrap();
        assert!(!n.is_finite());
    }
}
