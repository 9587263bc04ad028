//! The conv kernels' element type: [`Real`] with a per-thread scratch buffer.

use crate::kernel::Real;

/// The float types the conv kernels are generic over ([`Real`]: f32 for training, f64 for
/// gradient checks), with a per-thread scratch buffer.
pub trait Float: Real + Default + PartialEq + std::fmt::Debug {
    /// Runs `f` on this thread's scratch buffer of at least `len` elements (contents
    /// unspecified). The conv kernels' column tiles live there, so repeated convs reuse warm,
    /// already-mapped memory instead of page-faulting fresh multi-MiB buffers on every tile
    /// (first-touch costs as much as the write itself on this machine). Reentrant use on one
    /// thread gets a fresh buffer.
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
}

macro_rules! impl_float {
    ($t:ty, $tls:ident) => {
        thread_local! {
            static $tls: std::cell::RefCell<Vec<$t>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        impl Float for $t {
            fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                $tls.with(|cell| match cell.try_borrow_mut() {
                    Ok(mut v) => {
                        if v.len() < len {
                            v.resize(len, 0.0);
                        }
                        f(&mut v[..len])
                    }
                    Err(_) => f(&mut vec![0.0; len]),
                })
            }
        }
    };
}
impl_float!(f32, SCRATCH_F32);
impl_float!(f64, SCRATCH_F64);
