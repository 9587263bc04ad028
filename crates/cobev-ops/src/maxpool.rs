//! 2-D max pooling with padding and a correct backward (PyTorch `nn.MaxPool2d(k, s, p)`,
//! `ceil_mode=False`, dilation 1), as a candle custom op.
//!
//! candle 0.11's own `max_pool2d` has no padding argument, scales its gradient by 1/(k·k) when
//! kernel == stride, and refuses a backward when kernel != stride, so the
//! ResNet stem pool (3×3, stride 2, padding 1) needs this op.
//!
//! Semantics as PyTorch's CPU kernel: padding is −∞; the window is scanned row-major and the first
//! strictly greater value wins (a NaN always wins); the whole gradient of an output goes to that
//! one winning element. The backward recomputes the winner instead of storing indices.

use crate::kernel::{contiguous_slice, Real};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Pooling window: square kernel, stride and padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MaxPool2dConfig {
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl MaxPool2dConfig {
    /// The ResNet stem pool: kernel 3, stride 2, padding 1.
    pub const RESNET_STEM: MaxPool2dConfig = MaxPool2dConfig {
        kernel: 3,
        stride: 2,
        padding: 1,
    };

    fn validate(&self) -> Result<()> {
        if self.kernel == 0 || self.stride == 0 {
            bail!("max_pool2d: kernel and stride must be >= 1, got {self:?}");
        }
        // PyTorch's rule; it guarantees every window holds at least one real element.
        if 2 * self.padding > self.kernel {
            bail!(
                "max_pool2d: padding {} must be at most half the kernel {}",
                self.padding,
                self.kernel
            );
        }
        Ok(())
    }

    /// Output size of one axis of length `n`.
    pub fn output_len(&self, n: usize) -> Result<usize> {
        self.validate()?;
        if n + 2 * self.padding < self.kernel {
            bail!(
                "max_pool2d: input size {n} with padding {} is smaller than the kernel {}",
                self.padding,
                self.kernel
            );
        }
        Ok((n + 2 * self.padding - self.kernel) / self.stride + 1)
    }
}

#[derive(Clone, Copy)]
struct Dims {
    planes: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

fn dims(shape: &Shape, cfg: &MaxPool2dConfig) -> Result<(Dims, Shape)> {
    let (b, c, h, w) = match shape.dims4() {
        Ok(d) => d,
        Err(_) => bail!("max_pool2d: input must be [B, C, H, W], got {shape:?}"),
    };
    let (ho, wo) = (cfg.output_len(h)?, cfg.output_len(w)?);
    Ok((
        Dims {
            planes: b * c,
            h,
            w,
            ho,
            wo,
        },
        Shape::from((b, c, ho, wo)),
    ))
}

/// Index (within the plane) of the winning element of output (oy, ox).
#[inline]
fn argmax<T: Real>(plane: &[T], d: &Dims, cfg: &MaxPool2dConfig, oy: usize, ox: usize) -> usize {
    let y_start = (oy * cfg.stride) as isize - cfg.padding as isize;
    let x_start = (ox * cfg.stride) as isize - cfg.padding as isize;
    let y0 = y_start.max(0) as usize;
    let x0 = x_start.max(0) as usize;
    let y1 = ((y_start + cfg.kernel as isize) as usize).min(d.h);
    let x1 = ((x_start + cfg.kernel as isize) as usize).min(d.w);
    let mut best = y0 * d.w + x0;
    let mut best_v = T::NEG_INFINITY;
    for y in y0..y1 {
        for x in x0..x1 {
            let v = plane[y * d.w + x];
            if v > best_v || v.is_nan_() {
                best_v = v;
                best = y * d.w + x;
            }
        }
    }
    best
}

fn forward_kernel<T: Real>(x: &[T], d: &Dims, cfg: &MaxPool2dConfig) -> Vec<T> {
    let (hw, ohw) = (d.h * d.w, d.ho * d.wo);
    let mut out = vec![T::ZERO; d.planes * ohw];
    out.par_chunks_mut(ohw).enumerate().for_each(|(pl, o)| {
        let plane = &x[pl * hw..(pl + 1) * hw];
        for oy in 0..d.ho {
            for ox in 0..d.wo {
                o[oy * d.wo + ox] = plane[argmax(plane, d, cfg, oy, ox)];
            }
        }
    });
    out
}

fn backward_kernel<T: Real>(x: &[T], g: &[T], d: &Dims, cfg: &MaxPool2dConfig) -> Vec<T> {
    let (hw, ohw) = (d.h * d.w, d.ho * d.wo);
    let mut gx = vec![T::ZERO; d.planes * hw];
    gx.par_chunks_mut(hw).enumerate().for_each(|(pl, gplane)| {
        let plane = &x[pl * hw..(pl + 1) * hw];
        let gp = &g[pl * ohw..(pl + 1) * ohw];
        for oy in 0..d.ho {
            for ox in 0..d.wo {
                gplane[argmax(plane, d, cfg, oy, ox)] += gp[oy * d.wo + ox];
            }
        }
    });
    gx
}

struct MaxPool2dOp(MaxPool2dConfig);

impl CustomOp1 for MaxPool2dOp {
    fn name(&self) -> &'static str {
        "max-pool2d-padded"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (d, shape) = dims(l.shape(), &self.0)?;
        let out = match s {
            CpuStorage::F32(v) => {
                CpuStorage::F32(forward_kernel(contiguous_slice(v, l, "x")?, &d, &self.0))
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(forward_kernel(contiguous_slice(v, l, "x")?, &d, &self.0))
            }
            _ => bail!("max_pool2d: only f32 and f64 are supported"),
        };
        Ok((out, shape))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let gx = arg.apply_op2_no_bwd(&grad.contiguous()?, &MaxPool2dBackwardOp(self.0))?;
        Ok(Some(gx))
    }
}

struct MaxPool2dBackwardOp(MaxPool2dConfig);

impl CustomOp2 for MaxPool2dBackwardOp {
    fn name(&self) -> &'static str {
        "max-pool2d-padded-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (d, out_shape) = dims(l1.shape(), &self.0)?;
        if l2.shape() != &out_shape {
            bail!(
                "max_pool2d backward: gradient {:?}, output {out_shape:?}",
                l2.shape()
            );
        }
        let gx = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(g)) => CpuStorage::F32(backward_kernel(
                contiguous_slice(x, l1, "x")?,
                contiguous_slice(g, l2, "grad")?,
                &d,
                &self.0,
            )),
            (CpuStorage::F64(x), CpuStorage::F64(g)) => CpuStorage::F64(backward_kernel(
                contiguous_slice(x, l1, "x")?,
                contiguous_slice(g, l2, "grad")?,
                &d,
                &self.0,
            )),
            _ => bail!("max_pool2d backward: mixed or unsupported dtypes"),
        };
        Ok((gx, l1.shape().clone()))
    }
}

/// Max pooling with padding (`nn.MaxPool2d(kernel, stride, padding)`); gradients are correct
/// for any kernel/stride combination. CPU f32/f64 run the kernel, everything else
/// [`max_pool2d_generic`].
pub fn max_pool2d(x: &Tensor, cfg: &MaxPool2dConfig) -> Result<Tensor> {
    dims(x.shape(), cfg)?;
    if !crate::dispatch::use_kernels(x) {
        return max_pool2d_generic(x, cfg);
    }
    x.contiguous()?.apply_op1(MaxPool2dOp(*cfg))
}

/// The device-generic [`max_pool2d`]: the `k²` strided taps of the −∞-padded input (index_select
/// per axis), their running maximum, and for each output the *first* tap (row-major) that
/// reaches it, selected with `where_cond` — so the value and the whole gradient go to the
/// kernel's winner, not split over ties as a chain of `maximum`s would. (A NaN does not win
/// here as it does in the kernel: candle's comparisons are false for it.)
pub fn max_pool2d_generic(x: &Tensor, cfg: &MaxPool2dConfig) -> Result<Tensor> {
    let (_, shape) = dims(x.shape(), cfg)?;
    let (b, c, h, w) = x.dims4()?;
    let (ho, wo) = (shape.dims()[2], shape.dims()[3]);
    let (k, s, p) = (cfg.kernel, cfg.stride, cfg.padding);
    // −∞ border: p before, and after it as much as the last window reaches.
    let pad = |x: &Tensor, dim: usize, n: usize, out: usize| -> Result<Tensor> {
        let after = ((out - 1) * s + k).saturating_sub(n + p);
        let border = |len: usize| -> Result<Tensor> {
            let mut d = x.dims().to_vec();
            d[dim] = len;
            Tensor::full(f32::NEG_INFINITY, d, x.device())?.to_dtype(x.dtype())
        };
        let mut parts = Vec::with_capacity(3);
        if p > 0 {
            parts.push(border(p)?);
        }
        parts.push(x.clone());
        if after > 0 {
            parts.push(border(after)?);
        }
        let parts: Vec<&Tensor> = parts.iter().collect();
        Tensor::cat(&parts, dim)
    };
    let xp = pad(&pad(x, 2, h, ho)?, 3, w, wo)?;
    let strided = |t: &Tensor, dim: usize, start: usize, len: usize| -> Result<Tensor> {
        let ids: Vec<u32> = (0..len).map(|j| (start + j * s) as u32).collect();
        t.index_select(&Tensor::new(ids.as_slice(), t.device())?, dim)
    };
    let mut taps = Vec::with_capacity(k * k);
    for i in 0..k {
        let rows = strided(&xp, 2, i, ho)?;
        for j in 0..k {
            taps.push(strided(&rows, 3, j, wo)?);
        }
    }
    let mut best = taps[0].detach();
    for t in &taps[1..] {
        best = best.maximum(&t.detach())?;
    }
    // Walk the taps in order; `taken` marks the outputs whose winner is already placed.
    let mut out = taps[0].zeros_like()?;
    let mut taken = Tensor::zeros((b, c, ho, wo), DType::U8, x.device())?;
    for t in &taps {
        let wins = t.eq(&best)?.gt(&taken)?;
        out = wins.where_cond(t, &out)?;
        taken = (&taken + &wins)?;
    }
    Ok(out)
}
