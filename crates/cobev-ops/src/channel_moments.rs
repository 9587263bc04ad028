//! Per-channel mean and (biased) variance of `x` `[N, C, …]` (channel = dim 1): the batch
//! statistics of a training-mode BatchNorm, as one op with its own backward.
//!
//! Written with candle's ops (transpose to `[C, M]`, mean, subtract, square, mean), the forward
//! copies the activation once and makes three more activation-sized tensors, and the backward
//! walks those again through broadcasts and another transpose: about a dozen passes over each
//! BatchNorm's input per training step. Here the forward reads `x` twice (sum, then the squared
//! deviations from the mean, the numerically safe order) and the backward writes `dx` in one pass:
//! `dx = dmean[c] / M + dvar[c] · 2 (x − mean[c]) / M`, M = elements per channel.
//! Sums are accumulated in f64 per (n, c) plane and added in plane order, so the result does not
//! depend on the thread count.

use crate::kernel::{contiguous_slice, Real};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// (N, C, elements per plane) of a `[N, C, …]` shape.
fn dims(shape: &Shape) -> Result<(usize, usize, usize)> {
    let d = shape.dims();
    if d.len() < 2 {
        bail!("channel_moments: input {d:?} must be [N, C, ...]");
    }
    Ok((d[0], d[1], d[2..].iter().product()))
}

/// Σ over each plane of `f(x)`, then over the planes of each channel in order.
fn per_channel<T: Real>(
    x: &[T],
    c: usize,
    plane: usize,
    f: impl Fn(usize, f64) -> f64 + Sync,
) -> Vec<f64> {
    let sums: Vec<f64> = x
        .par_chunks(plane.max(1))
        .enumerate()
        .map(|(i, p)| p.iter().map(|&v| f(i % c, v.into())).sum())
        .collect();
    let mut out = vec![0.0; c];
    for (i, s) in sums.into_iter().enumerate() {
        out[i % c] += s;
    }
    out
}

fn moments_kernel<T: Real>(x: &[T], n: usize, c: usize, plane: usize) -> Vec<T> {
    let m = (n * plane) as f64;
    if plane == 0 || n == 0 {
        return vec![T::of(f64::NAN); 2 * c];
    }
    let mean: Vec<f64> = per_channel(x, c, plane, |_, v| v)
        .into_iter()
        .map(|s| s / m)
        .collect();
    let var = per_channel(x, c, plane, |k, v| (v - mean[k]) * (v - mean[k]));
    mean.iter()
        .map(|&v| T::of(v))
        .chain(var.into_iter().map(|s| T::of(s / m)))
        .collect()
}

/// `dx` from `coef` `[3, C]` = (mean, dmean, dvar).
fn backward_kernel<T: Real>(x: &[T], coef: &[T], n: usize, c: usize, plane: usize) -> Vec<T> {
    let m = (n * plane) as f64;
    let mut dx = vec![T::of(0.0); x.len()];
    if plane == 0 {
        return dx;
    }
    dx.par_chunks_mut(plane)
        .zip(x.par_chunks(plane))
        .enumerate()
        .for_each(|(i, (d, p))| {
            let k = i % c;
            let (mean, dmean, dvar): (f64, f64, f64) =
                (coef[k].into(), coef[c + k].into(), coef[2 * c + k].into());
            let (a, b) = (dmean / m, 2.0 * dvar / m);
            for (d, &v) in d.iter_mut().zip(p) {
                *d = T::of(a + b * (v.into() - mean));
            }
        });
    dx
}

struct ChannelMoments;

impl CustomOp1 for ChannelMoments {
    fn name(&self) -> &'static str {
        "channel-moments"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, plane) = dims(l.shape())?;
        let out = match s {
            CpuStorage::F32(x) => {
                CpuStorage::F32(moments_kernel(contiguous_slice(x, l, "x")?, n, c, plane))
            }
            CpuStorage::F64(x) => {
                CpuStorage::F64(moments_kernel(contiguous_slice(x, l, "x")?, n, c, plane))
            }
            _ => bail!("channel_moments: x must be f32 or f64"),
        };
        Ok((out, Shape::from((2, c))))
    }

    fn bwd(&self, x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let coef = Tensor::cat(&[&res.get(0)?.unsqueeze(0)?, grad], 0)?.contiguous()?;
        Ok(Some(x.apply_op2_no_bwd(&coef, &MomentsBackward)?))
    }
}

struct MomentsBackward;

impl CustomOp2 for MomentsBackward {
    fn name(&self) -> &'static str {
        "channel-moments-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, plane) = dims(l1.shape())?;
        if l2.shape().dims() != [3, c] {
            bail!(
                "channel_moments backward: coefficients {:?}, not [3, {c}]",
                l2.shape()
            );
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(k)) => CpuStorage::F32(backward_kernel(
                contiguous_slice(x, l1, "x")?,
                contiguous_slice(k, l2, "coef")?,
                n,
                c,
                plane,
            )),
            (CpuStorage::F64(x), CpuStorage::F64(k)) => CpuStorage::F64(backward_kernel(
                contiguous_slice(x, l1, "x")?,
                contiguous_slice(k, l2, "coef")?,
                n,
                c,
                plane,
            )),
            _ => bail!("channel_moments backward: mixed or unsupported dtypes"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// `[2, C]`: row 0 the mean of each channel of `x` (`[N, C, …]`, dim 1), row 1 its biased
/// variance (÷ M, as BatchNorm normalises with). Gradients flow back to `x` through both.
/// CPU f32/f64; other devices and dtypes use candle's reductions (same values).
pub fn channel_moments(x: &Tensor) -> Result<Tensor> {
    dims(x.shape())?;
    if crate::dispatch::use_kernels(x) {
        return x.contiguous()?.apply_op1(ChannelMoments);
    }
    channel_moments_generic(x)
}

/// The device-generic [`channel_moments`]: candle's reductions over `[C, M]`.
pub fn channel_moments_generic(x: &Tensor) -> Result<Tensor> {
    let (_, c, _) = dims(x.shape())?;
    let m = x.elem_count() / c.max(1);
    let xt = x.transpose(0, 1)?.reshape((c, m))?;
    let mean = xt.mean_keepdim(1)?;
    let var = xt.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?;
    Tensor::cat(&[mean.flatten_all()?, var.flatten_all()?], 0)?.reshape((2, c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{check_gradients, max_abs_diff, seeded_randn, GradCheckConfig};
    use candle_core::{DType, Device};

    /// candle's reductions, as BatchNorm computed the statistics before.
    fn reference(x: &Tensor) -> Tensor {
        let c = x.dim(1).unwrap();
        let m = x.elem_count() / c;
        let xt = x.transpose(0, 1).unwrap().reshape((c, m)).unwrap();
        let mean = xt.mean_keepdim(1).unwrap();
        let var = xt
            .broadcast_sub(&mean)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_keepdim(1)
            .unwrap();
        Tensor::cat(
            &[mean.flatten_all().unwrap(), var.flatten_all().unwrap()],
            0,
        )
        .unwrap()
        .reshape((2, c))
        .unwrap()
    }

    #[test]
    fn matches_candle_reductions_in_value_and_gradient() {
        let dev = Device::Cpu;
        for shape in [vec![2, 3, 4, 5], vec![3, 2, 2, 3, 2], vec![5, 3]] {
            let x = seeded_randn(&shape, 1, &dev)
                .unwrap()
                .affine(3.0, 1.5)
                .unwrap();
            let y = channel_moments(&x).unwrap();
            assert!(
                max_abs_diff(&y, &reference(&x)).unwrap() < 1e-12,
                "{shape:?}"
            );
            let x32 = x.to_dtype(DType::F32).unwrap();
            let d = max_abs_diff(
                &channel_moments(&x32).unwrap().to_dtype(DType::F64).unwrap(),
                &y,
            )
            .unwrap();
            assert!(d < 1e-5, "{shape:?}: f32 {d}");
            // Both rows reach x: weight them differently so neither hides the other.
            let w = Tensor::new(&[[0.7f64], [-1.3]], &dev).unwrap();
            check_gradients(
                |v| channel_moments(&v[0])?.broadcast_mul(&w),
                &[x],
                &GradCheckConfig::default(),
            )
            .unwrap();
        }
    }

    #[test]
    fn non_contiguous_input_and_bad_shapes() {
        let dev = Device::Cpu;
        let x = seeded_randn(&[3, 2, 4, 5], 4, &dev).unwrap();
        let xt = x.transpose(0, 1).unwrap();
        assert!(max_abs_diff(&channel_moments(&xt).unwrap(), &reference(&xt)).unwrap() < 1e-12);
        assert!(channel_moments(&seeded_randn(&[4], 1, &dev).unwrap()).is_err());
    }
}
