pub mod analyze;
pub mod bench;
pub mod ceiling;
pub mod classes;
pub mod demo;
pub mod device_check;
pub mod eval;
pub mod export;
pub mod import;
pub mod infer;
pub mod inspect;
pub mod learning_curve;
pub mod model_info;
pub mod perturb;
pub mod plot;
pub mod synth;
pub mod train;

/// `--device`, shared by the subcommands that run the network.
#[derive(clap::Args, Debug, Clone)]
pub struct DeviceArg {
    /// Compute device: `cpu`, `cuda` or `cuda:N`. A GPU needs the binary built with
    /// `--features cuda` (scripts/build_cuda.sh); data loading, decoding and metrics stay on
    /// the CPU.
    #[arg(long, default_value = "cpu", value_name = "DEVICE")]
    pub device: cobev_pipeline::device::DeviceSpec,
}

impl DeviceArg {
    /// Opens the device and makes it the one the models and batches of this run use.
    pub fn select(&self) -> anyhow::Result<()> {
        cobev_pipeline::device::select(self.device)?;
        Ok(())
    }
}

/// A flag value in [0, 1] (a score threshold).
pub fn unit_interval(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?}: expected a number from 0 to 1")),
    }
}
