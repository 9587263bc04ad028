//! The compute device of a run: `--device cpu|cuda[:N]`.
//!
//! The choice is made once per process, before any model is built ([`select`]); everything that
//! creates weights or batches asks [`current`]. Datasets, plans, decoding and metrics stay on
//! the host: only the network's tensors live on the device.

use std::sync::RwLock;

use candle_core::Device;

use crate::error::{PipelineError, Result};

/// A device as the user names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    #[default]
    Cpu,
    /// CUDA device ordinal `N` (`cuda` is `cuda:0`).
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let s = s.trim().to_ascii_lowercase();
        match s.as_str() {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" | "gpu" => Ok(DeviceSpec::Cuda(0)),
            _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(DeviceSpec::Cuda(n)),
                _ => Err(format!(
                    "`{s}` is not a device: use `cpu`, `cuda` or `cuda:N` (N = 0, 1, …)"
                )),
            },
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// Whether this binary was built with the `cuda` feature.
pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

impl DeviceSpec {
    /// Opens the device: an error, not a panic, when the binary lacks CUDA or no GPU answers.
    pub fn open(self) -> Result<Device> {
        match self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => open_cuda(n),
        }
    }
}

/// Each GPU is opened once per process: every `Device::new_cuda` is a new context whose
/// tensors candle refuses to mix with another's, so switching devices (`device-check` goes
/// CPU → GPU → CPU → GPU) must get the same one back.
#[cfg(feature = "cuda")]
fn open_cuda(n: usize) -> Result<Device> {
    static OPENED: std::sync::Mutex<Vec<(usize, Device)>> = std::sync::Mutex::new(Vec::new());
    let mut opened = OPENED.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, d)) = opened.iter().find(|(i, _)| *i == n) {
        return Ok(d.clone());
    }
    let dev = Device::new_cuda(n).map_err(|e| {
        PipelineError::invalid(format!(
            "--device cuda:{n}: no usable CUDA GPU {n} ({e}). Check `nvidia-smi`, the driver \
             (libcuda.so.1) and that the CUDA libraries are on LD_LIBRARY_PATH (docs/gpu.md)"
        ))
    })?;
    opened.push((n, dev.clone()));
    Ok(dev)
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(n: usize) -> Result<Device> {
    Err(PipelineError::invalid(format!(
        "--device cuda:{n}: this cobev was built without the `cuda` feature; build the CUDA \
         binary with scripts/build_cuda.sh (docs/gpu.md)"
    )))
}

static CURRENT: RwLock<Option<Device>> = RwLock::new(None);

/// Opens `spec` and makes it the device of this process's models and batches.
pub fn select(spec: DeviceSpec) -> Result<Device> {
    let dev = spec.open()?;
    *CURRENT.write().unwrap_or_else(|p| p.into_inner()) = Some(dev.clone());
    if !dev.is_cpu() {
        tracing::info!(device = %spec, "compute device");
    }
    Ok(dev)
}

/// The device chosen by [`select`]; the CPU when none was.
pub fn current() -> Device {
    CURRENT
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .clone()
        .unwrap_or(Device::Cpu)
}

/// Whether the selected device is a GPU.
pub fn on_gpu() -> bool {
    !current().is_cpu()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_bad_ones_say_what_is_allowed() {
        for (s, want) in [
            ("cpu", DeviceSpec::Cpu),
            ("CUDA", DeviceSpec::Cuda(0)),
            ("cuda:3", DeviceSpec::Cuda(3)),
            ("gpu", DeviceSpec::Cuda(0)),
        ] {
            assert_eq!(s.parse::<DeviceSpec>().unwrap(), want, "{s}");
        }
        for bad in ["cuda:", "cuda:x", "metal", "cuda:-1", ""] {
            let e = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(e.contains("cpu") && e.contains("cuda:N"), "{bad}: {e}");
        }
        assert_eq!(DeviceSpec::Cuda(2).to_string(), "cuda:2");
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_is_a_clear_error() {
        let e = DeviceSpec::Cuda(0).open().unwrap_err().to_string();
        assert!(
            e.contains("without the `cuda` feature") && e.contains("build_cuda.sh"),
            "{e}"
        );
        assert!(DeviceSpec::Cpu.open().unwrap().is_cpu());
    }
}
