//! Per-channel affine map `y[n, c, …] = x[n, c, …] · s[c] + t[c]` (channel = dim 1), the
//! normalisation step of every BatchNorm, as a custom op with its own backward.
//!
//! Written with candle's broadcast ops, the backward of `s` and `t` is `sum_keepdim` over dims
//! (0, 2, 3, …) of an activation-sized tensor, which candle 0.11 runs as a strided scalar loop:
//! it was a fifth of a CPU training step (docs/performance.md). Here the backward is one pass
//! over contiguous planes: `dx = dy · s[c]`, `ds[c] = Σ dy · x`, `dt[c] = Σ dy`.

use crate::kernel::{contiguous_slice, Real};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// (channels, elements per (n, c) plane) of a `[N, C, …]` shape.
fn plane_dims(shape: &Shape) -> Result<(usize, usize, usize)> {
    let d = shape.dims();
    if d.len() < 2 {
        bail!("channel_affine: input {d:?} must be [N, C, ...]");
    }
    let plane: usize = d[2..].iter().product();
    Ok((d[0], d[1], plane))
}

fn affine_kernel<T: Real>(x: &[T], s: &[T], t: &[T], c: usize, plane: usize, relu: bool) -> Vec<T> {
    let mut out = vec![T::ZERO; x.len()];
    if plane == 0 {
        return out;
    }
    out.par_chunks_mut(plane)
        .zip(x.par_chunks(plane))
        .enumerate()
        .for_each(|(i, (o, xi))| {
            let (sc, sh) = (s[i % c], t[i % c]);
            if relu {
                for (o, &v) in o.iter_mut().zip(xi) {
                    let y = v * sc + sh;
                    *o = if y > T::ZERO { y } else { T::ZERO };
                }
            } else {
                for (o, &v) in o.iter_mut().zip(xi) {
                    *o = v * sc + sh;
                }
            }
        });
    out
}

/// `[2, C]`: row 0 = Σ dy · x, row 1 = Σ dy per channel (planes summed in order per thread
/// block, then the blocks in order, so the result does not depend on the thread count).
fn sums_kernel<T: Real>(dy: &[T], x: &[T], c: usize, plane: usize) -> Vec<T> {
    let n_planes = dy.len().checked_div(plane).unwrap_or(0);
    let per: Vec<(T, T)> = (0..n_planes)
        .into_par_iter()
        .map(|i| {
            let g = &dy[i * plane..(i + 1) * plane];
            let xi = &x[i * plane..(i + 1) * plane];
            let (mut a, mut b) = (T::ZERO, T::ZERO);
            for (&g, &v) in g.iter().zip(xi) {
                a += g * v;
                b += g;
            }
            (a, b)
        })
        .collect();
    let mut out = vec![T::ZERO; 2 * c];
    for (i, (a, b)) in per.into_iter().enumerate() {
        out[i % c] += a;
        out[c + i % c] += b;
    }
    out
}

/// `x · s + t`, followed by a ReLU when `relu` (BatchNorm + ReLU in one pass each way).
struct ChannelAffine {
    relu: bool,
}

impl CustomOp3 for ChannelAffine {
    fn name(&self) -> &'static str {
        "channel-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, plane) = plane_dims(l1.shape())?;
        if l2.shape().dims() != [c] || l3.shape().dims() != [c] {
            bail!(
                "channel_affine: scale {:?} and shift {:?} must be [{c}]",
                l2.shape(),
                l3.shape()
            );
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(s), CpuStorage::F32(t)) => {
                CpuStorage::F32(affine_kernel(
                    contiguous_slice(x, l1, "x")?,
                    contiguous_slice(s, l2, "scale")?,
                    contiguous_slice(t, l3, "shift")?,
                    c,
                    plane,
                    self.relu,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(s), CpuStorage::F64(t)) => {
                CpuStorage::F64(affine_kernel(
                    contiguous_slice(x, l1, "x")?,
                    contiguous_slice(s, l2, "scale")?,
                    contiguous_slice(t, l3, "shift")?,
                    c,
                    plane,
                    self.relu,
                ))
            }
            _ => bail!("channel_affine: x, scale and shift must all be f32 or all f64"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        s: &Tensor,
        _t: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = if self.relu {
            crate::relu::relu_mask(grad, res)?
        } else {
            grad.contiguous()?
        };
        let zeros = s.zeros_like()?;
        let dx = grad.apply_op3_no_bwd(s, &zeros, &ChannelAffine { relu: false })?;
        let sums = grad.apply_op2_no_bwd(x, &ChannelSums)?;
        let ds = sums.get(0)?;
        let dt = sums.get(1)?;
        Ok((Some(dx), Some(ds), Some(dt)))
    }
}

struct ChannelSums;

impl CustomOp2 for ChannelSums {
    fn name(&self) -> &'static str {
        "channel-affine-backward-sums"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, plane) = plane_dims(l1.shape())?;
        if l1.shape() != l2.shape() {
            bail!(
                "channel_affine backward: gradient {:?} vs input {:?}",
                l1.shape(),
                l2.shape()
            );
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(x)) => CpuStorage::F32(sums_kernel(
                contiguous_slice(g, l1, "grad")?,
                contiguous_slice(x, l2, "x")?,
                c,
                plane,
            )),
            (CpuStorage::F64(g), CpuStorage::F64(x)) => CpuStorage::F64(sums_kernel(
                contiguous_slice(g, l1, "grad")?,
                contiguous_slice(x, l2, "x")?,
                c,
                plane,
            )),
            _ => bail!("channel_affine backward: mixed or unsupported dtypes"),
        };
        Ok((out, Shape::from((2, c))))
    }
}

/// `x · scale[c] + shift[c]` along dim 1 of `x` (`[N, C, …]`, any rank ≥ 2); `scale` and
/// `shift` are `[C]`. Gradients flow to all three. CPU f32/f64 only; other devices and dtypes
/// use candle's broadcast ops (same values, slower backward).
pub fn channel_affine(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
    affine(x, scale, shift, false)
}

/// `max(x · scale[c] + shift[c], 0)`: [`channel_affine`] and a ReLU in one op (BatchNorm +
/// ReLU), with the one-pass ReLU backward of [`crate::relu`].
pub fn channel_affine_relu(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
    affine(x, scale, shift, true)
}

fn affine(x: &Tensor, scale: &Tensor, shift: &Tensor, relu: bool) -> Result<Tensor> {
    let (_, c, _) = plane_dims(x.shape())?;
    if scale.dims() != [c] || shift.dims() != [c] {
        bail!(
            "channel_affine: scale {:?} and shift {:?} must be [{c}] for input {:?}",
            scale.dims(),
            shift.dims(),
            x.dims()
        );
    }
    if !crate::dispatch::use_kernels(x) {
        return channel_affine_generic(x, scale, shift, relu);
    }
    x.contiguous()?.apply_op3(
        &scale.to_dtype(x.dtype())?.contiguous()?,
        &shift.to_dtype(x.dtype())?.contiguous()?,
        ChannelAffine { relu },
    )
}

/// The device-generic [`channel_affine`] / [`channel_affine_relu`] (`relu`): broadcast ops and
/// [`crate::relu::relu_generic`].
pub fn channel_affine_generic(
    x: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    relu: bool,
) -> Result<Tensor> {
    let mut shape = vec![1usize; x.rank()];
    shape[1] = x.dim(1)?;
    let y = x
        .broadcast_mul(&scale.to_dtype(x.dtype())?.reshape(shape.as_slice())?)?
        .broadcast_add(&shift.to_dtype(x.dtype())?.reshape(shape.as_slice())?)?;
    if relu {
        crate::relu::relu_generic(&y)
    } else {
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::{check_gradients, max_abs_diff, seeded_randn, GradCheckConfig};
    use candle_core::{DType, Device};

    fn reference(x: &Tensor, s: &Tensor, t: &Tensor) -> Tensor {
        let mut shape = vec![1usize; x.rank()];
        shape[1] = x.dim(1).unwrap();
        x.broadcast_mul(&s.reshape(shape.as_slice()).unwrap())
            .unwrap()
            .broadcast_add(&t.reshape(shape.as_slice()).unwrap())
            .unwrap()
    }

    #[test]
    fn matches_broadcast_ops_in_value_and_gradient() {
        let dev = Device::Cpu;
        for shape in [vec![2, 3, 4, 5], vec![3, 2, 2, 3, 2], vec![4, 3]] {
            let x = seeded_randn(&shape, 1, &dev).unwrap();
            let s = seeded_randn(&[shape[1]], 2, &dev).unwrap();
            let t = seeded_randn(&[shape[1]], 3, &dev).unwrap();
            let y = channel_affine(&x, &s, &t).unwrap();
            assert!(max_abs_diff(&y, &reference(&x, &s, &t)).unwrap() < 1e-14);
            // f32 agrees too.
            let f = |v: &Tensor| v.to_dtype(DType::F32).unwrap();
            let y32 = channel_affine(&f(&x), &f(&s), &f(&t)).unwrap();
            let d = max_abs_diff(&y32.to_dtype(DType::F64).unwrap(), &y).unwrap();
            assert!(d < 1e-5, "{shape:?}: f32 {d}");
            check_gradients(
                |v| channel_affine(&v[0], &v[1], &v[2]),
                &[x, s, t],
                &GradCheckConfig::default(),
            )
            .unwrap();
        }
    }

    #[test]
    fn fused_relu_matches_affine_then_relu() {
        let dev = Device::Cpu;
        let x = seeded_randn(&[2, 3, 4, 5], 7, &dev).unwrap();
        let s = seeded_randn(&[3], 8, &dev).unwrap();
        let t = seeded_randn(&[3], 9, &dev).unwrap();
        let y = channel_affine_relu(&x, &s, &t).unwrap();
        let want = reference(&x, &s, &t).relu().unwrap();
        assert!(max_abs_diff(&y, &want).unwrap() < 1e-14);
        // Away from the kink (|x·s + t| ≥ 0.05 everywhere), finite differences are defined.
        let pre = reference(&x, &s, &t);
        let x = (pre.sign().unwrap() * 0.05 + &pre).unwrap();
        let one = Tensor::ones(3, DType::F64, &dev).unwrap();
        let zero = Tensor::zeros(3, DType::F64, &dev).unwrap();
        let cfg = GradCheckConfig {
            eps: 1e-4,
            ..GradCheckConfig::default()
        };
        check_gradients(
            |v| channel_affine_relu(&v[0], &v[1], &v[2]),
            &[x, one, zero],
            &cfg,
        )
        .unwrap();
    }

    #[test]
    fn non_contiguous_input_and_bad_shapes() {
        let dev = Device::Cpu;
        let x = seeded_randn(&[3, 2, 4, 5], 4, &dev).unwrap();
        let xt = x.transpose(0, 1).unwrap(); // [2, 3, 4, 5], not contiguous
        let s = seeded_randn(&[3], 5, &dev).unwrap();
        let t = seeded_randn(&[3], 6, &dev).unwrap();
        let y = channel_affine(&xt, &s, &t).unwrap();
        assert!(max_abs_diff(&y, &reference(&xt, &s, &t)).unwrap() < 1e-14);
        assert!(channel_affine(&x, &s, &t).is_err()); // C = 2, scale of 3
        assert!(channel_affine(&seeded_randn(&[4], 1, &dev).unwrap(), &s, &t).is_err());
    }
}
