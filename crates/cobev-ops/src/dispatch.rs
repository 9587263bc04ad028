//! Which implementation the ops of this crate run: their CPU kernels, or a device-generic
//! composition of stock candle ops.
//!
//! The kernels (`cpu_fwd` of each custom op) exist only for CPU f32/f64. Everywhere else — a
//! CUDA device, another dtype — every op takes its *generic path*: the same function written
//! with candle tensor ops that candle's CUDA backend implements (gather, index_add, conv2d,
//! matmul, comparisons, where_cond), differentiated by candle's autograd. The generic paths run
//! on the CPU device too, so they are tested there against the kernels (values and gradients,
//! `tests/generic_paths.rs`), and `COBEV_OPS=generic` (or [`set_ops_path`]) sends a whole model
//! through them on the CPU: that is how a training step proves no CPU-only op is left on the path
//! a GPU takes.

use candle_core::{bail, DType, Result, Tensor};
use std::sync::atomic::{AtomicU8, Ordering};

/// The implementation the ops of this crate pick for CPU f32/f64 tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpsPath {
    /// The CPU kernels (the default).
    Kernels,
    /// The device-generic compositions, even on the CPU (what a GPU runs).
    Generic,
}

impl std::str::FromStr for OpsPath {
    type Err = candle_core::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "kernels" | "fast" => Ok(OpsPath::Kernels),
            "generic" => Ok(OpsPath::Generic),
            other => bail!("COBEV_OPS must be 'kernels' or 'generic', got '{other}'"),
        }
    }
}

/// 0: not decided yet (read `COBEV_OPS` on first use), 1: kernels, 2: generic.
static PATH: AtomicU8 = AtomicU8::new(0);

/// The process-wide choice: [`set_ops_path`], else `COBEV_OPS`, else [`OpsPath::Kernels`]
/// (an unknown value: see [`env_switch`]).
pub fn ops_path() -> OpsPath {
    match PATH.load(Ordering::Relaxed) {
        1 => OpsPath::Kernels,
        2 => OpsPath::Generic,
        _ => {
            let p = env_switch("COBEV_OPS", OpsPath::Kernels);
            set_ops_path(p);
            p
        }
    }
}

/// A process-wide switch read from the environment variable `var`: unset, `default`; a value
/// its `FromStr` refuses is reported on stderr (the message names the variable and the values
/// it takes) and `default` is used. Every environment switch of this crate follows this rule
/// (`COBEV_OPS`, `COBEV_CONV`, `COBEV_CONV3D`), each read once and then kept.
pub fn env_switch<T>(var: &str, default: T) -> T
where
    T: std::str::FromStr<Err = candle_core::Error> + std::fmt::Debug,
{
    match std::env::var(var) {
        Ok(v) => v.parse().unwrap_or_else(|e| {
            eprintln!("warning: {e}; using {default:?}");
            default
        }),
        Err(_) => default,
    }
}

/// Overrides `COBEV_OPS` for the whole process (all threads).
pub fn set_ops_path(p: OpsPath) {
    PATH.store(
        match p {
            OpsPath::Kernels => 1,
            OpsPath::Generic => 2,
        },
        Ordering::Relaxed,
    );
}

/// Whether the CPU kernels handle `x`: on the CPU, f32 or f64, and not sent down the generic
/// path by [`ops_path`].
pub fn use_kernels(x: &Tensor) -> bool {
    x.device().is_cpu()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && ops_path() == OpsPath::Kernels
}

/// [`use_kernels`] for every tensor of a call (all must agree on device and dtype).
pub fn use_kernels_all(xs: &[&Tensor]) -> bool {
    xs.iter().all(|x| use_kernels(x)) && xs.windows(2).all(|w| w[0].dtype() == w[1].dtype())
}
