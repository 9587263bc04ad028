//! The CPU kernel layer every op of this crate shares: the element type the kernels are
//! generic over, the contiguous views of a storage, and the pointer that parallel tiles write
//! disjoint elements through. Each op's `cpu_fwd` / `cpu_bwd` matches its storage's f32 or
//! f64 and calls a kernel generic over [`Real`].

use candle_core::{bail, CpuStorage, Layout, Result, WithDType};

/// Element type of the kernels: f32 (training) or f64 (gradient checks), with f64 the
/// accumulator type ([`Real::of`] and `Into<f64>`).
pub trait Real:
    Copy
    + Send
    + Sync
    + PartialOrd
    + 'static
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::AddAssign
    + Into<f64>
{
    const ZERO: Self;
    const ONE: Self;
    const NEG_INFINITY: Self;
    fn is_nan_(self) -> bool;
    fn from_isize(v: isize) -> Self;
    fn floor_(self) -> Self;
    fn to_isize(self) -> isize;
    /// From the f64 accumulator.
    fn of(v: f64) -> Self;
}

impl Real for f32 {
    fn of(v: f64) -> Self {
        v as f32
    }
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const NEG_INFINITY: Self = f32::NEG_INFINITY;
    fn is_nan_(self) -> bool {
        self.is_nan()
    }
    fn from_isize(v: isize) -> Self {
        v as f32
    }
    fn floor_(self) -> Self {
        self.floor()
    }
    fn to_isize(self) -> isize {
        self as isize
    }
}

impl Real for f64 {
    fn of(v: f64) -> Self {
        v
    }
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const NEG_INFINITY: Self = f64::NEG_INFINITY;
    fn is_nan_(self) -> bool {
        self.is_nan()
    }
    fn from_isize(v: isize) -> Self {
        v as f64
    }
    fn floor_(self) -> Self {
        self.floor()
    }
    fn to_isize(self) -> isize {
        self as isize
    }
}

/// The elements of a contiguous layout of `v`; `what` names the operand in the error.
pub(crate) fn contiguous_slice<'a, T>(v: &'a [T], l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{what} must be contiguous"),
    }
}

/// [`contiguous_slice`] of a CPU storage of element type `T`.
pub(crate) fn storage_slice<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    contiguous_slice(T::cpu_storage_as_slice(s)?, l, what)
}

/// A raw pointer that may be shared between the threads of one kernel. Every use writes a set
/// of elements that no other thread touches (disjoint tiles, voxels or points), which is what
/// makes the `Sync` claim sound; the call sites say why theirs are disjoint.
#[derive(Clone, Copy)]
pub(crate) struct DisjointWrites<T>(pub(crate) *mut T);
// SAFETY: see the type's docs; only disjoint writes go through it.
unsafe impl<T: Send> Send for DisjointWrites<T> {}
unsafe impl<T: Send> Sync for DisjointWrites<T> {}

impl<T> DisjointWrites<T> {
    pub(crate) fn get(&self) -> *mut T {
        self.0
    }
}
