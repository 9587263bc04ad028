//! `max(x, 0)` with a one-pass backward.
//!
//! candle 0.11's ReLU backward builds `zeros_like(x)`, `x ≥ 0` as u8, that mask as floats and
//! the product with the gradient: four activation-sized tensors per ReLU. This op's backward
//! is one pass over the gradient and the output: `dx = dy · [y > 0]` (the subgradient at 0 is
//! 0, as in PyTorch; candle's is 1).

use crate::kernel::contiguous_slice;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per parallel chunk: big enough that a task outweighs its scheduling.
const CHUNK: usize = 1 << 14;

fn relu_kernel<T: Copy + Send + Sync + PartialOrd + Default>(x: &[T]) -> Vec<T> {
    let zero = T::default();
    let mut out = vec![zero; x.len()];
    out.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(o, x)| {
            for (o, &v) in o.iter_mut().zip(x) {
                *o = if v > zero { v } else { zero };
            }
        });
    out
}

fn mask_kernel<T: Copy + Send + Sync + PartialOrd + Default>(g: &[T], y: &[T]) -> Vec<T> {
    let zero = T::default();
    let mut out = vec![zero; g.len()];
    out.par_chunks_mut(CHUNK)
        .zip(g.par_chunks(CHUNK).zip(y.par_chunks(CHUNK)))
        .for_each(|(o, (g, y))| {
            for ((o, &g), &y) in o.iter_mut().zip(g).zip(y) {
                *o = if y > zero { g } else { zero };
            }
        });
    out
}

struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(x) => CpuStorage::F32(relu_kernel(contiguous_slice(x, l, "x")?)),
            CpuStorage::F64(x) => CpuStorage::F64(relu_kernel(contiguous_slice(x, l, "x")?)),
            _ => bail!("relu: x must be f32 or f64"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(relu_mask(grad, res)?))
    }
}

struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "relu-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            bail!(
                "relu backward: gradient {:?} vs output {:?}",
                l1.shape(),
                l2.shape()
            );
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(y)) => CpuStorage::F32(mask_kernel(
                contiguous_slice(g, l1, "grad")?,
                contiguous_slice(y, l2, "y")?,
            )),
            (CpuStorage::F64(g), CpuStorage::F64(y)) => CpuStorage::F64(mask_kernel(
                contiguous_slice(g, l1, "grad")?,
                contiguous_slice(y, l2, "y")?,
            )),
            _ => bail!("relu backward: mixed or unsupported dtypes"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// `grad · [y > 0]`, no gradient of its own: the backward of a ReLU whose output is `y` (also
/// used by the fused BatchNorm + ReLU, `channel_affine_relu`).
pub(crate) fn relu_mask(grad: &Tensor, y: &Tensor) -> Result<Tensor> {
    grad.contiguous()?
        .apply_op2_no_bwd(&y.contiguous()?, &ReluMask)
}

/// `max(x, 0)`; on the CPU in f32/f64 with the one-pass backward, elsewhere [`relu_generic`].
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !crate::dispatch::use_kernels(x) {
        return relu_generic(x);
    }
    x.contiguous()?.apply_op1(Relu)
}

/// The device-generic ReLU: `x · [x > 0]`, so that its gradient is `dy · [x > 0]` with the
/// kernels' (and PyTorch's) subgradient 0 at 0; candle's own `relu` would give 1 there.
pub fn relu_generic(x: &Tensor) -> Result<Tensor> {
    x.mul(&x.gt(0.0)?.to_dtype(x.dtype())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{check_gradients, max_abs_diff, seeded_randn, GradCheckConfig};
    use candle_core::{DType, Device};

    #[test]
    fn matches_candle_in_value_and_finite_differences_in_gradient() {
        let dev = Device::Cpu;
        // Values well away from the kink, where the finite difference is defined.
        let x = seeded_randn(&[3, 4, 5, 7], 1, &dev).unwrap();
        let x = (x.sign().unwrap() * 0.05 + &x).unwrap();
        let y = relu(&x).unwrap();
        assert_eq!(max_abs_diff(&y, &x.relu().unwrap()).unwrap(), 0.0);
        let y32 = relu(&x.to_dtype(DType::F32).unwrap()).unwrap();
        assert!(max_abs_diff(&y32.to_dtype(DType::F64).unwrap(), &y).unwrap() < 1e-6);
        let cfg = GradCheckConfig {
            eps: 1e-4,
            ..GradCheckConfig::default()
        };
        check_gradients(|v| relu(&v[0]), std::slice::from_ref(&x), &cfg).unwrap();
        // A non-contiguous input.
        let xt = x.transpose(1, 3).unwrap();
        assert_eq!(
            max_abs_diff(&relu(&xt).unwrap(), &xt.relu().unwrap()).unwrap(),
            0.0
        );
    }
}
