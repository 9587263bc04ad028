//! The convolutions as candle custom ops. The forward ops record their backward; the backward
//! passes are themselves custom ops applied without a backward (candle has no second-order
//! gradients anyway). [`ConvOp`] is written once for both directions: a [`ConvKind`] says what
//! differs (the forward kernel, the output shape and which ops make the gradients).

use super::kernels::{self, Geom};
use super::scratch::Float;
use crate::kernel::storage_slice;
use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, WithDType,
};
use std::marker::PhantomData;

/// Runs `f` with the operands' element type (f32 or f64).
macro_rules! dispatch {
    ($s:expr, $name:expr, |$t:ident| $body:expr) => {
        match $s {
            CpuStorage::F32(_) => {
                type $t = f32;
                $body
            }
            CpuStorage::F64(_) => {
                type $t = f64;
                $body
            }
            other => bail!("{}: unsupported dtype {:?}", $name, other.dtype()),
        }
    };
}

/// One direction of the convolution.
pub(super) trait ConvKind: Send + Sync + 'static {
    /// The op's name without and with a bias operand.
    const NAME: &'static str;
    const NAME_BIAS: &'static str;
    /// `y = op(x, w) (+ b)` and the shape of `y`.
    fn forward<T: Float + WithDType>(
        g: &Geom,
        x: &[T],
        w: &[T],
        b: Option<&[T]>,
    ) -> Result<(Vec<T>, Shape)>;
    /// `∂L/∂x` from the contiguous `∂L/∂y`.
    fn grad_x(g: Geom, w: &Tensor, grad: &Tensor) -> Result<Tensor>;
    /// `∂L/∂w` from the contiguous `∂L/∂y`.
    fn grad_w(g: Geom, x: &Tensor, grad: &Tensor) -> Result<Tensor>;
}

/// `y = conv(x, w) (+ b)`.
pub(super) struct Forward;

/// `y = conv_transpose(x, w) (+ b)`, held as the geometry of the adjoint conv (whose output is
/// `x` and whose input is `y`).
pub(super) struct Transposed;

impl ConvKind for Forward {
    const NAME: &'static str = "cobev-conv2d";
    const NAME_BIAS: &'static str = "cobev-conv2d-bias";
    fn forward<T: Float + WithDType>(
        g: &Geom,
        x: &[T],
        w: &[T],
        b: Option<&[T]>,
    ) -> Result<(Vec<T>, Shape)> {
        Ok((kernels::forward(g, x, w, b)?, out_shape(g)))
    }
    /// The transposed convolution (bias-free) of `dy` by `w` is exactly the grad-input kernel.
    fn grad_x(g: Geom, w: &Tensor, grad: &Tensor) -> Result<Tensor> {
        grad.apply_op2_no_bwd(w, &ConvOp::<Transposed>::new(g))
    }
    fn grad_w(g: Geom, x: &Tensor, grad: &Tensor) -> Result<Tensor> {
        x.apply_op2_no_bwd(grad, &GradWeight(g))
    }
}

impl ConvKind for Transposed {
    const NAME: &'static str = "cobev-conv-transpose2d";
    const NAME_BIAS: &'static str = "cobev-conv-transpose2d-bias";
    fn forward<T: Float + WithDType>(
        g: &Geom,
        x: &[T],
        w: &[T],
        b: Option<&[T]>,
    ) -> Result<(Vec<T>, Shape)> {
        let mut y = kernels::grad_input(g, x, w)?;
        if let Some(b) = b {
            add_channel_bias(&mut y, b, g.h * g.w);
        }
        Ok((y, in_shape(g)))
    }
    fn grad_x(g: Geom, w: &Tensor, grad: &Tensor) -> Result<Tensor> {
        grad.apply_op2_no_bwd(w, &ConvOp::<Forward>::new(g))
    }
    fn grad_w(g: Geom, x: &Tensor, grad: &Tensor) -> Result<Tensor> {
        grad.apply_op2_no_bwd(x, &GradWeight(g))
    }
}

/// A convolution of kind `K`: a [`CustomOp2`] without bias, a [`CustomOp3`] with one.
pub(super) struct ConvOp<K>(Geom, PhantomData<K>);

impl<K: ConvKind> ConvOp<K> {
    pub(super) fn new(g: Geom) -> Self {
        Self(g, PhantomData)
    }

    fn run<T: Float + WithDType>(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let bias = b
            .map(|(s, l)| storage_slice::<T>(s, l, "conv: operand"))
            .transpose()?;
        let (y, shape) = K::forward(
            &self.0,
            storage_slice::<T>(x.0, x.1, "conv: operand")?,
            storage_slice::<T>(w.0, w.1, "conv: operand")?,
            bias,
        )?;
        Ok((storage(y), shape))
    }

    /// Gradients of x and w (each only if that operand is in the graph).
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dx = x
            .track_op()
            .then(|| K::grad_x(self.0, w, &grad))
            .transpose()?;
        let dw = w
            .track_op()
            .then(|| K::grad_w(self.0, x, &grad))
            .transpose()?;
        Ok((dx, dw))
    }
}

impl<K: ConvKind> CustomOp2 for ConvOp<K> {
    fn name(&self) -> &'static str {
        K::NAME
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(s1, K::NAME, |T| self.run::<T>((s1, l1), (s2, l2), None))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.grads(x, w, grad)
    }
}

impl<K: ConvKind> CustomOp3 for ConvOp<K> {
    fn name(&self) -> &'static str {
        K::NAME_BIAS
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
        dispatch!(s1, K::NAME_BIAS, |T| self.run::<T>(
            (s1, l1),
            (s2, l2),
            Some((s3, l3))
        ))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = self.grads(x, w, grad)?;
        let db = b.track_op().then(|| channel_sum(grad)).transpose()?;
        Ok((dx, dw, db))
    }
}

/// `(x, dy) ↦ dw` of the convolution (and, with the operands swapped, of the transposed one).
struct GradWeight(Geom);

impl CustomOp2 for GradWeight {
    fn name(&self) -> &'static str {
        "cobev-conv2d-grad-weight"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        dispatch!(s1, self.name(), |T| {
            let dw = kernels::grad_weight(
                &self.0,
                storage_slice::<T>(s1, l1, "conv: operand")?,
                storage_slice::<T>(s2, l2, "conv: operand")?,
            );
            Ok((storage(dw), weight_shape(&self.0)))
        })
    }
}

fn storage<T: WithDType>(v: Vec<T>) -> CpuStorage {
    T::to_cpu_storage_owned(v)
}

fn in_shape(g: &Geom) -> Shape {
    Shape::from((g.n, g.c, g.h, g.w))
}
fn out_shape(g: &Geom) -> Shape {
    Shape::from((g.n, g.o, g.oh, g.ow))
}
fn weight_shape(g: &Geom) -> Shape {
    Shape::from((g.o, g.c / g.groups, g.kh, g.kw))
}

/// Per-channel sum of `[N, C, H, W]` (the bias gradient), over the last axis first (candle's
/// reductions over a non-last axis are slow).
fn channel_sum(t: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = t.dims4()?;
    t.contiguous()?.reshape((n, c, h * w))?.sum(2)?.sum(0)
}

/// Adds `bias[c]` to every pixel of channel `c` of an `[N, C, P]` buffer.
fn add_channel_bias<T: Float>(y: &mut [T], bias: &[T], pixels: usize) {
    use rayon::prelude::*;
    if pixels == 0 {
        return;
    }
    y.par_chunks_mut(pixels)
        .enumerate()
        .for_each(|(i, row)| row.iter_mut().for_each(|v| *v += bias[i % bias.len()]));
}
