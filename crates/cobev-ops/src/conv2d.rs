//! Fast 2-D convolution (and transposed convolution) on the CPU, as candle custom ops with
//! hand-written backward passes.
//!
//! Stock candle 0.11 runs a CPU conv2d at 12–25 GFLOP/s, its grad-input through a direct loop
//! kernel with no GEMM, and grouped convs as one conv per group. Here the
//! forward, the grad-input and the grad-weight are all im2col/col2im in cache-sized tiles plus a
//! single-threaded AVX-512 GEMM per core ([`crate::matmul::gemm`]), grouped convs are batched GEMMs, and the
//! kernels are generic over f32 (training) and f64 (gradient checks). See `kernels.rs` for the
//! tiling and the parallel decomposition of each pass.
//!
//! Layouts are PyTorch's: input `[N, C, H, W]`, conv weight `[O, C/groups, kh, kw]`,
//! transposed-conv weight `[C_in, C_out/groups, kh, kw]`, bias `[O]`. Stride, padding and
//! dilation are per axis (`[h, w]`).
//!
//! Dispatch: [`conv2d`] / [`conv_transpose2d`] pick the backend from [`conv_backend`]: the
//! environment variable `COBEV_CONV` (`fast`, the default, or `candle`), overridable in-process
//! with [`set_conv_backend`] (the benchmark compares both in one run). The fast path runs for
//! CPU tensors of f32/f64; other devices (CUDA keeps cuDNN/cuBLAS) and dtypes go to stock
//! candle, through [`conv2d_candle`], which sidesteps candle's stride-2 backward bug.

pub mod bench;
mod geom;
mod im2col;
mod kernels;
mod op;
pub mod scratch;

use candle_core::{bail, DType, Result, Tensor};
#[doc(hidden)]
pub use kernels::set_tile_pixels_override;
use kernels::Geom;
use op::{ConvKind, ConvOp, Forward, Transposed};
use std::sync::atomic::{AtomicU8, Ordering};

/// Stride, zero padding, dilation (each `[along H, along W]`) and groups of a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dParams {
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    pub dilation: [usize; 2],
    pub groups: usize,
}

impl Default for Conv2dParams {
    fn default() -> Self {
        Conv2dParams {
            stride: [1; 2],
            padding: [0; 2],
            dilation: [1; 2],
            groups: 1,
        }
    }
}

impl Conv2dParams {
    /// Square parameters, in the argument order of candle's `Tensor::conv2d`.
    pub fn new(padding: usize, stride: usize, dilation: usize, groups: usize) -> Self {
        Conv2dParams {
            stride: [stride; 2],
            padding: [padding; 2],
            dilation: [dilation; 2],
            groups,
        }
    }

    /// Output `(oh, ow)` for an `h × w` input and a `kh × kw` kernel.
    pub fn out_size(&self, h: usize, w: usize, kh: usize, kw: usize) -> Result<(usize, usize)> {
        let axis = |n: usize, k: usize, a: usize| -> Result<usize> {
            let (s, p, d) = (self.stride[a], self.padding[a], self.dilation[a]);
            if s == 0 || d == 0 || k == 0 {
                bail!("conv2d: stride, dilation and kernel must be ≥ 1 (got {self:?}, kernel {kh}x{kw})");
            }
            let span = d * (k - 1) + 1;
            if n + 2 * p < span {
                bail!(
                    "conv2d: input {h}x{w} padded by {:?} is smaller than the dilated kernel {kh}x{kw} (dilation {:?})",
                    self.padding,
                    self.dilation
                );
            }
            Ok((n + 2 * p - span) / s + 1)
        };
        Ok((axis(h, kh, 0)?, axis(w, kw, 1)?))
    }

    /// Validates the shapes and builds the kernel geometry.
    fn geom(&self, x: &[usize], w: &[usize]) -> Result<Geom> {
        let (&[n, c, h, wi], &[o, cg, kh, kw]) = (x, w) else {
            bail!("conv2d: input {x:?} and weight {w:?} must both be 4-D");
        };
        let g = self.groups;
        if g == 0 || c != cg * g || o % g != 0 {
            bail!(
                "conv2d: input channels {c}, weight {w:?} and groups {g} disagree \
                 (need C = weight dim 1 × groups and O divisible by groups)"
            );
        }
        let (oh, ow) = self.out_size(h, wi, kh, kw)?;
        Ok(Geom {
            n,
            c,
            h,
            w: wi,
            o,
            kh,
            kw,
            sh: self.stride[0],
            sw: self.stride[1],
            ph: self.padding[0],
            pw: self.padding[1],
            dh: self.dilation[0],
            dw: self.dilation[1],
            groups: g,
            oh,
            ow,
        })
    }
}

/// Stride, padding, output padding, dilation (each `[h, w]`) and groups of a transposed
/// convolution (PyTorch's `ConvTranspose2d`): output size `(H−1)·s − 2p + d·(k−1) + op + 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvTranspose2dParams {
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    pub output_padding: [usize; 2],
    pub dilation: [usize; 2],
    pub groups: usize,
}

impl Default for ConvTranspose2dParams {
    fn default() -> Self {
        ConvTranspose2dParams {
            stride: [1; 2],
            padding: [0; 2],
            output_padding: [0; 2],
            dilation: [1; 2],
            groups: 1,
        }
    }
}

impl ConvTranspose2dParams {
    /// Square parameters, in the argument order of candle's `Tensor::conv_transpose2d`.
    pub fn new(padding: usize, output_padding: usize, stride: usize, dilation: usize) -> Self {
        ConvTranspose2dParams {
            stride: [stride; 2],
            padding: [padding; 2],
            output_padding: [output_padding; 2],
            dilation: [dilation; 2],
            groups: 1,
        }
    }

    /// The transposed conv is the adjoint of this conv: its output is our input.
    fn as_conv(&self) -> Conv2dParams {
        Conv2dParams {
            stride: self.stride,
            padding: self.padding,
            dilation: self.dilation,
            groups: self.groups,
        }
    }

    /// Geometry of the adjoint conv, whose input `[n, c_out, H_out, W_out]` is our output.
    fn geom(&self, x: &[usize], w: &[usize]) -> Result<Geom> {
        let (&[n, cin, h, wi], &[wcin, coutg, kh, kw]) = (x, w) else {
            bail!("conv_transpose2d: input {x:?} and weight {w:?} must both be 4-D");
        };
        let g = self.groups;
        if g == 0 || cin != wcin || cin % g != 0 {
            bail!("conv_transpose2d: input channels {cin}, weight {w:?} and groups {g} disagree");
        }
        let mut out = [0; 2];
        for (a, (&n_in, &k)) in [h, wi].iter().zip(&[kh, kw]).enumerate() {
            let (s, p, op, d) = (
                self.stride[a],
                self.padding[a],
                self.output_padding[a],
                self.dilation[a],
            );
            if s == 0 || d == 0 || k == 0 || n_in == 0 {
                bail!("conv_transpose2d: stride, dilation, kernel and input must be ≥ 1 ({self:?}, input {x:?}, weight {w:?})");
            }
            if op >= s && op >= d {
                bail!("conv_transpose2d: output padding {op} must be smaller than the stride or the dilation ({self:?})");
            }
            let full = (n_in - 1) * s + d * (k - 1) + op + 1;
            if full <= 2 * p {
                bail!("conv_transpose2d: padding {p} leaves no output ({self:?}, input {x:?})");
            }
            out[a] = full - 2 * p;
        }
        let mut geom = self.as_conv().geom(&[n, coutg * g, out[0], out[1]], w)?;
        // The adjoint conv of our output has our input's size, except when the output padding
        // reaches a full stride (allowed when it is below the dilation): then it would have
        // extra rows/columns that x doesn't have, i.e. zeros in dY. The kernels bound every
        // loop by (oh, ow), so capping them is exact.
        debug_assert!(geom.oh >= h && geom.ow >= wi);
        (geom.oh, geom.ow) = (h, wi);
        Ok(geom)
    }
}

/// Which implementation [`conv2d`] and [`conv_transpose2d`] run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvBackend {
    /// This module's kernels on CPU f32/f64 (stock candle elsewhere).
    Fast,
    /// Stock candle everywhere (for comparison; CUDA always uses it).
    Candle,
}

impl std::str::FromStr for ConvBackend {
    type Err = candle_core::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "fast" => Ok(ConvBackend::Fast),
            "candle" => Ok(ConvBackend::Candle),
            other => bail!("COBEV_CONV must be 'fast' or 'candle', got '{other}'"),
        }
    }
}

/// 0: not decided yet (read `COBEV_CONV` on first use), 1: fast, 2: candle.
static BACKEND: AtomicU8 = AtomicU8::new(0);

/// The process-wide backend: set by [`set_conv_backend`], else `COBEV_CONV`, else `Fast` (an
/// unknown value: [`crate::dispatch::env_switch`]).
pub fn conv_backend() -> ConvBackend {
    match BACKEND.load(Ordering::Relaxed) {
        1 => ConvBackend::Fast,
        2 => ConvBackend::Candle,
        _ => {
            let b = crate::dispatch::env_switch("COBEV_CONV", ConvBackend::Fast);
            set_conv_backend(b);
            b
        }
    }
}

/// Overrides the backend for the whole process (all threads).
pub fn set_conv_backend(b: ConvBackend) {
    let code = match b {
        ConvBackend::Fast => 1,
        ConvBackend::Candle => 2,
    };
    BACKEND.store(code, Ordering::Relaxed);
}

/// Whether the fast kernels handle these tensors (CPU, f32 or f64, same dtype).
pub fn fast_path_supported(x: &Tensor, w: &Tensor) -> bool {
    x.device().is_cpu()
        && w.device().is_cpu()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && w.dtype() == x.dtype()
}

/// Whether [`ConvBackend::Fast`] runs the kernels for these tensors: [`fast_path_supported`]
/// and the process not sent down the generic path ([`crate::dispatch::ops_path`]).
pub(crate) fn kernels_handle(x: &Tensor, w: &Tensor) -> bool {
    fast_path_supported(x, w) && crate::dispatch::ops_path() == crate::dispatch::OpsPath::Kernels
}

/// `conv2d(x, w) (+ bias)` through the process-wide backend ([`conv_backend`]).
pub fn conv2d(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, p: &Conv2dParams) -> Result<Tensor> {
    conv2d_with(conv_backend(), x, w, bias, p)
}

/// `conv2d` through an explicit backend (`Fast` falls back to candle off CPU f32/f64).
pub fn conv2d_with(
    backend: ConvBackend,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &Conv2dParams,
) -> Result<Tensor> {
    route(backend, x, w, bias, p, conv2d_fast, conv2d_candle)
}

/// The backend choice both directions share: under autocast, stock candle in the half type;
/// else the fast kernels where they handle the tensors, stock candle where not.
fn route<P>(
    backend: ConvBackend,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &P,
    fast: fn(&Tensor, &Tensor, Option<&Tensor>, &P) -> Result<Tensor>,
    candle: fn(&Tensor, &Tensor, Option<&Tensor>, &P) -> Result<Tensor>,
) -> Result<Tensor> {
    if let Some(half) = crate::autocast::half_for(x) {
        let bias = bias.map(|b| b.to_dtype(half)).transpose()?;
        let y = candle(&x.to_dtype(half)?, &w.to_dtype(half)?, bias.as_ref(), p)?;
        return y.to_dtype(DType::F32);
    }
    if backend == ConvBackend::Fast && kernels_handle(x, w) {
        fast(x, w, bias, p)
    } else {
        candle(x, w, bias, p)
    }
}

fn check_bias(bias: Option<&Tensor>, channels: usize, like: &Tensor) -> Result<()> {
    if let Some(b) = bias {
        if b.dims() != [channels] || b.dtype() != like.dtype() {
            bail!(
                "conv: bias {:?} {:?} must be [{channels}] {:?}",
                b.dims(),
                b.dtype(),
                like.dtype()
            );
        }
    }
    Ok(())
}

/// The fast kernels (CPU, f32/f64 only; an error otherwise). Differentiable in x, w and bias.
pub fn conv2d_fast(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &Conv2dParams,
) -> Result<Tensor> {
    require_fast("conv2d_fast", x, w)?;
    let geom = p.geom(x.dims(), w.dims())?;
    apply_fast::<Forward>(geom, geom.o, x, w, bias)
}

fn require_fast(name: &str, x: &Tensor, w: &Tensor) -> Result<()> {
    if !fast_path_supported(x, w) {
        bail!(
            "{name} needs CPU f32/f64 tensors of one dtype, got {:?} {:?} / {:?} {:?}",
            x.device().location(),
            x.dtype(),
            w.device().location(),
            w.dtype()
        );
    }
    Ok(())
}

/// Applies the custom op of kind `K` (a bias of `bias_len` channels, if any), operands made
/// contiguous.
fn apply_fast<K: ConvKind>(
    geom: Geom,
    bias_len: usize,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    check_bias(bias, bias_len, x)?;
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let op = ConvOp::<K>::new(geom);
    match bias {
        None => x.apply_op2(&w, op),
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
    }
}

/// Stock candle's conv2d, made safe to differentiate and given per-axis parameters:
/// - candle's backward takes the stride remainder of H for W too and fails
///   unless both agree, so the smaller remainder's axis gets extra zero rows/columns at its far
///   end, which changes neither the output nor the gradient;
/// - unequal paddings are applied by hand; unequal strides run at stride 1 and subsample;
///   unequal dilations are built into the kernel (zeros between the taps).
pub fn conv2d_candle(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &Conv2dParams,
) -> Result<Tensor> {
    let geom = p.geom(x.dims(), w.dims())?;
    check_bias(bias, geom.o, x)?;
    let mut x = x.clone();
    let mut w = w.clone();
    let mut pad = p.padding[0];
    if p.padding[0] != p.padding[1] {
        x = x
            .pad_with_zeros(2, p.padding[0], p.padding[0])?
            .pad_with_zeros(3, p.padding[1], p.padding[1])?;
        pad = 0;
    }
    let mut d = p.dilation[0];
    if p.dilation[0] != p.dilation[1] {
        w = dilate_kernel(&dilate_kernel(&w, 2, p.dilation[0])?, 3, p.dilation[1])?;
        d = 1;
    }
    let (_, _, kh, kw) = w.dims4()?;
    let s = if p.stride[0] == p.stride[1] {
        p.stride[0]
    } else {
        1
    };
    if s > 1 {
        let (_, _, h, wi) = x.dims4()?;
        let rem = |n: usize, k: usize| (n + 2 * pad - d * (k - 1) - 1) % s;
        let (rh, rw) = (rem(h, kh), rem(wi, kw));
        if rh < rw {
            x = x.pad_with_zeros(2, 0, rw - rh)?;
        } else if rw < rh {
            x = x.pad_with_zeros(3, 0, rh - rw)?;
        }
    }
    let mut y = x.conv2d(&w, pad, s, d, p.groups)?;
    if s == 1 {
        y = subsample(&y, 2, p.stride[0], geom.oh)?;
        y = subsample(&y, 3, p.stride[1], geom.ow)?;
    }
    match bias {
        None => Ok(y),
        Some(b) => y.broadcast_add(&b.reshape((1, geom.o, 1, 1))?),
    }
}

/// The kernel with `d − 1` zeros between its taps along `dim` (dilation folded in).
fn dilate_kernel(w: &Tensor, dim: usize, d: usize) -> Result<Tensor> {
    let k = w.dim(dim)?;
    if d == 1 || k == 1 {
        return Ok(w.clone());
    }
    // [.., k, ..] → [.., k, d, ..] with the taps at offset 0 → [.., k·d, ..] → first (k−1)·d+1.
    let taps = w.unsqueeze(dim + 1)?;
    let mut zshape = taps.dims().to_vec();
    zshape[dim + 1] = d - 1;
    let zeros = Tensor::zeros(zshape, w.dtype(), w.device())?;
    let mut merged = w.dims().to_vec();
    merged[dim] = k * d;
    Tensor::cat(&[&taps, &zeros], dim + 1)?
        .reshape(merged)?
        .narrow(dim, 0, (k - 1) * d + 1)
}

/// Every `stride`-th element of `dim`, `len` of them (differentiable through index_select).
fn subsample(x: &Tensor, dim: usize, stride: usize, len: usize) -> Result<Tensor> {
    if stride == 1 {
        return x.narrow(dim, 0, len);
    }
    let ids: Vec<u32> = (0..len).map(|j| (j * stride) as u32).collect();
    x.contiguous()?
        .index_select(&Tensor::new(ids.as_slice(), x.device())?, dim)
}

/// `conv_transpose2d(x, w) (+ bias)` through the process-wide backend ([`conv_backend`]).
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &ConvTranspose2dParams,
) -> Result<Tensor> {
    conv_transpose2d_with(conv_backend(), x, w, bias, p)
}

/// `conv_transpose2d` through an explicit backend.
pub fn conv_transpose2d_with(
    backend: ConvBackend,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &ConvTranspose2dParams,
) -> Result<Tensor> {
    route(
        backend,
        x,
        w,
        bias,
        p,
        conv_transpose2d_fast,
        conv_transpose2d_candle,
    )
}

/// The fast transposed conv: the grad-input kernel of the adjoint conv (for SECONDFPN's k = s
/// the col2im never overlaps and is a pure reshape). Differentiable in x, w and bias.
pub fn conv_transpose2d_fast(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &ConvTranspose2dParams,
) -> Result<Tensor> {
    require_fast("conv_transpose2d_fast", x, w)?;
    let geom = p.geom(x.dims(), w.dims())?;
    apply_fast::<Transposed>(geom, geom.c, x, w, bias)
}

/// Stock candle's conv_transpose2d (one padding, output padding, stride and dilation for both
/// axes; groups by splitting the channels, which candle's op lacks).
pub fn conv_transpose2d_candle(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    p: &ConvTranspose2dParams,
) -> Result<Tensor> {
    let geom = p.geom(x.dims(), w.dims())?;
    check_bias(bias, geom.c, x)?;
    let sq = |v: [usize; 2]| v[0] == v[1];
    if !(sq(p.stride) && sq(p.padding) && sq(p.output_padding) && sq(p.dilation)) {
        bail!(
            "stock candle conv_transpose2d takes one value per parameter for both axes, got {p:?}"
        );
    }
    let run = |x: &Tensor, w: &Tensor| {
        x.conv_transpose2d(
            w,
            p.padding[0],
            p.output_padding[0],
            p.stride[0],
            p.dilation[0],
        )
    };
    let y = if p.groups == 1 {
        run(x, w)?
    } else {
        let (cin_g, g) = (geom.o / p.groups, p.groups);
        let parts = (0..g)
            .map(|i| {
                run(
                    &x.narrow(1, i * cin_g, cin_g)?,
                    &w.narrow(0, i * cin_g, cin_g)?,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&parts, 1)?
    };
    match bias {
        None => Ok(y),
        Some(b) => y.broadcast_add(&b.reshape((1, geom.c, 1, 1))?),
    }
}
