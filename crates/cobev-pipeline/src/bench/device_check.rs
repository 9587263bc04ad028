//! `cobev device-check`: does a device compute what the CPU kernels compute?
//!
//! Three parts, each against the CPU kernels of the same binary:
//! 1. every op case of `cobev_ops::parity_cases` (values and gradients for one cotangent);
//! 2. one training step (forward with the losses, backward) of each given training config,
//!    same seed, same batch: the loss terms and the global gradient norm;
//! 3. timings on the device: steps per second of each config, and the eval forward of its
//!    input size.
//!
//! On a GPU the reference side runs on the CPU and the other side on the GPU (the generic
//! paths). With `--device cpu` the other side is the generic paths forced on the CPU
//! (`COBEV_OPS=generic`), which is what CI can check without a GPU.

use std::collections::BTreeMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use cobev_ops::dispatch::{ops_path, set_ops_path, OpsPath};
use cobev_ops::gradcheck::compare_paths;
use cobev_ops::parity_cases::op_cases;
use serde::Serialize;

use crate::bench::step_bench::seeded_batch;
use crate::config::TrainConfig;
use crate::device::DeviceSpec;
use crate::training::clip::grad_norm;
use crate::training::train::TrainModel;
use crate::Result;

/// Allowed relative difference of an op's f32 value or gradient on a GPU (different summation
/// orders in cuBLAS, atomics in index_add / scatter-add).
pub const GPU_OP_REL: f64 = 1e-4;
/// Allowed relative difference of a training step's loss and gradient norm: tens of layers of
/// f32 with train-mode BatchNorm amplify the summation-order differences.
pub const STEP_REL: f64 = 2e-3;

#[derive(Debug, Clone, Serialize)]
pub struct OpCheck {
    pub name: String,
    pub max_rel: f64,
    pub tolerance: f64,
    pub passed: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepSide {
    pub loss: f64,
    pub parts: BTreeMap<String, f64>,
    pub grad_norm: f64,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepCheck {
    pub config: String,
    pub batch: usize,
    pub reference: StepSide,
    pub device: StepSide,
    pub loss_rel: f64,
    pub grad_norm_rel: f64,
    pub passed: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub config: String,
    pub batch: usize,
    /// Input size (H, W) of the network.
    pub input: [usize; 2],
    /// Median seconds of an eval-mode forward of one image.
    pub forward_s: f64,
    /// Median seconds of a training step (forward, backward, clipping, AdamW).
    pub step_s: f64,
    pub steps_per_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DeviceCheckReport {
    pub device: String,
    pub reference: String,
    pub ops: Vec<OpCheck>,
    pub steps: Vec<StepCheck>,
    pub timings: Vec<Timing>,
    pub passed: bool,
}

#[derive(Debug, Clone)]
pub struct DeviceCheckOptions {
    pub device: DeviceSpec,
    /// Training configs whose step is compared and timed.
    pub configs: Vec<std::path::PathBuf>,
    /// Batch of the step check (the config's when `None`).
    pub batch: Option<usize>,
    /// Timed repetitions (after one warm-up) of the forward and of the step; 0 skips timing.
    pub timed: usize,
    pub skip_ops: bool,
}

/// Runs `f` with `side`'s device selected and its ops path, restoring the CPU kernels after.
fn on_side<T>(side: &Side, f: impl FnOnce() -> Result<T>) -> Result<T> {
    crate::device::select(side.spec)?;
    set_ops_path(side.path);
    let out = f();
    set_ops_path(OpsPath::Kernels);
    // A timed config may have turned mixed precision on; the comparisons run in f32.
    cobev_ops::autocast::set_autocast(None)?;
    crate::device::select(DeviceSpec::Cpu)?;
    out
}

/// Where one side of a comparison runs.
struct Side {
    spec: DeviceSpec,
    path: OpsPath,
}

fn sides(device: DeviceSpec) -> (Side, Side) {
    let reference = Side {
        spec: DeviceSpec::Cpu,
        path: OpsPath::Kernels,
    };
    let other = Side {
        spec: device,
        path: if device == DeviceSpec::Cpu {
            OpsPath::Generic
        } else {
            OpsPath::Kernels // off the CPU every op takes its generic path anyway
        },
    };
    (reference, other)
}

pub fn run(opts: &DeviceCheckOptions) -> Result<DeviceCheckReport> {
    let before = ops_path();
    let dev = opts.device.open()?;
    let (reference, other) = sides(opts.device);
    let ops = if opts.skip_ops {
        Vec::new()
    } else {
        check_ops(&dev, &other)?
    };
    let mut steps = Vec::new();
    let mut timings = Vec::new();
    for path in &opts.configs {
        let cfg = TrainConfig::from_file(path)?;
        let bs = opts.batch.unwrap_or(cfg.train.batch_size);
        let a = on_side(&reference, || one_step(&cfg, bs))?;
        let b = on_side(&other, || one_step(&cfg, bs))?;
        let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1e-12);
        let (loss_rel, grad_norm_rel) = (rel(a.loss, b.loss), rel(a.grad_norm, b.grad_norm));
        tracing::info!(
            config = %path.display(),
            "step: loss {:.6} vs {:.6}, grad norm {:.6} vs {:.6}",
            a.loss,
            b.loss,
            a.grad_norm,
            b.grad_norm
        );
        steps.push(StepCheck {
            config: path.display().to_string(),
            batch: bs,
            passed: loss_rel <= STEP_REL && grad_norm_rel <= STEP_REL,
            reference: a,
            device: b,
            loss_rel,
            grad_norm_rel,
        });
        if opts.timed > 0 {
            timings.push(on_side(&other, || time_config(&cfg, path, bs, opts.timed))?);
        }
    }
    set_ops_path(before);
    let passed = ops.iter().all(|o| o.passed) && steps.iter().all(|s| s.passed);
    Ok(DeviceCheckReport {
        device: format!(
            "{}{}",
            opts.device,
            if opts.device == DeviceSpec::Cpu {
                " (generic paths)"
            } else {
                ""
            }
        ),
        reference: "cpu (kernels)".into(),
        ops,
        steps,
        timings,
        passed,
    })
}

fn check_ops(dev: &Device, other: &Side) -> Result<Vec<OpCheck>> {
    let mut out = Vec::new();
    for case in op_cases()? {
        let xs: Vec<Tensor> = case
            .inputs
            .iter()
            .map(|x| x.to_dtype(DType::F32))
            .collect::<candle_core::Result<_>>()?;
        let kernels = |v: &[Tensor]| {
            set_ops_path(OpsPath::Kernels);
            (case.run)(v)
        };
        let device_side = |v: &[Tensor]| {
            set_ops_path(other.path);
            let y = (case.run)(v);
            set_ops_path(OpsPath::Kernels);
            y
        };
        let d = compare_paths(kernels, device_side, &xs, dev, 7)?;
        let tolerance = if dev.is_cpu() {
            case.f32_rel
        } else {
            case.f32_rel.max(GPU_OP_REL)
        };
        out.push(OpCheck {
            passed: d.max_rel() <= tolerance,
            max_rel: d.max_rel(),
            tolerance,
            name: case.name,
        });
    }
    out.extend(check_autocast(dev)?);
    Ok(out)
}

/// Mixed precision: a 3×3 conv computed in bf16 / f16 on the device against f32 on the CPU
/// (within the half type's rounding). candle's CPU matmul has no bf16, so on the CPU only f16
/// is checked.
fn check_autocast(dev: &Device) -> Result<Vec<OpCheck>> {
    use cobev_ops::autocast::set_autocast;
    use cobev_ops::conv2d::{conv2d, Conv2dParams};
    let xs: Vec<Tensor> = [&[2usize, 32, 24, 20][..], &[32, 32, 3, 3], &[32]]
        .iter()
        .enumerate()
        .map(|(i, s)| {
            cobev_ops::gradcheck::seeded_randn(s, 50 + i as u64, &Device::Cpu)?.to_dtype(DType::F32)
        })
        .collect::<candle_core::Result<_>>()?;
    let p = Conv2dParams::new(1, 1, 1, 1);
    let conv = |v: &[Tensor]| conv2d(&v[0], &v[1], Some(&v[2]), &p);
    let mut out = Vec::new();
    let halves: &[(DType, f64)] = if dev.is_cpu() {
        &[(DType::F16, 1e-2)]
    } else {
        &[(DType::BF16, 5e-2), (DType::F16, 1e-2)]
    };
    for &(half, tolerance) in halves {
        let in_half = |v: &[Tensor]| {
            set_autocast(Some(half))?;
            let y = conv(v);
            set_autocast(None)?;
            y
        };
        let d = compare_paths(conv, in_half, &xs, dev, 7)?;
        out.push(OpCheck {
            name: format!("conv2d 3x3 32→32 autocast {half:?}"),
            passed: d.max_rel() <= tolerance && d.max_rel() > 0.0,
            max_rel: d.max_rel(),
            tolerance,
        });
    }
    Ok(out)
}

fn one_step(cfg: &TrainConfig, bs: usize) -> Result<StepSide> {
    let (varmap, trainee, batch) = seeded_batch(cfg, bs, "device check")?;
    let vars: Vec<Var> = trainee
        .trainable_vars(&varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    let t0 = Instant::now();
    trainee.begin_step(0);
    let losses = trainee.losses(&batch)?;
    let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
    let loss = scalar(&losses.total)?;
    let grads = losses.total.backward()?;
    let gn = grad_norm(&grads, vars.iter())?;
    let seconds = t0.elapsed().as_secs_f64();
    let parts = losses
        .parts
        .iter()
        .map(|(k, v)| Ok((k.clone(), scalar(v)?)))
        .collect::<Result<_>>()?;
    Ok(StepSide {
        loss,
        parts,
        grad_norm: gn,
        seconds,
    })
}

fn time_config(
    cfg: &TrainConfig,
    path: &std::path::Path,
    bs: usize,
    timed: usize,
) -> Result<Timing> {
    let (_, trainee, one) = seeded_batch(cfg, 1, "device check")?;
    let det = trainee.into_inner();
    let mut fwd = Vec::with_capacity(timed);
    for i in 0..=timed {
        let t0 = Instant::now();
        let out = det.forward(&one, false)?;
        // Reading a value waits for the device to finish.
        let mut sum = 0.0;
        for t in &out.tasks {
            sum += t
                .heatmap
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
        if i > 0 {
            fwd.push(t0.elapsed().as_secs_f64());
        }
        tracing::debug!(sum, "forward");
    }
    drop(det);
    let report = crate::bench::step_bench::bench_train_step(cfg, Some(bs), timed, 1)?;
    let [h, w] = cfg.model.frustum.final_dim;
    Ok(Timing {
        config: path.display().to_string(),
        batch: bs,
        input: [h, w],
        forward_s: cobev_ops::conv2d::bench::median(&fwd),
        step_s: report.median.step_s,
        steps_per_s: 1.0 / report.median.step_s.max(1e-12),
    })
}

impl DeviceCheckReport {
    /// The report as markdown tables.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "# device check: {} against {}\n\n",
            self.device, self.reference
        );
        if !self.ops.is_empty() {
            s += "| op case | max rel. difference | allowed | |\n|---|---:|---:|---|\n";
            for o in &self.ops {
                s += &format!(
                    "| {} | {:.2e} | {:.0e} | {} |\n",
                    o.name,
                    o.max_rel,
                    o.tolerance,
                    if o.passed { "ok" } else { "FAIL" }
                );
            }
            s += "\n";
        }
        if !self.steps.is_empty() {
            s += "| training step | batch | loss (ref / device) | grad norm (ref / device) | \
                  rel. diff loss / norm | seconds (ref / device) | |\n\
                  |---|---:|---|---|---|---|---|\n";
            for t in &self.steps {
                s += &format!(
                    "| {} | {} | {:.6} / {:.6} | {:.6} / {:.6} | {:.1e} / {:.1e} | {:.2} / {:.2} | {} |\n",
                    t.config,
                    t.batch,
                    t.reference.loss,
                    t.device.loss,
                    t.reference.grad_norm,
                    t.device.grad_norm,
                    t.loss_rel,
                    t.grad_norm_rel,
                    t.reference.seconds,
                    t.device.seconds,
                    if t.passed { "ok" } else { "FAIL" }
                );
            }
            s += "\n";
        }
        if !self.timings.is_empty() {
            s += &format!(
                "| timing on {} | input | batch | eval forward (1 image) s | training step s | steps/s |\n\
                 |---|---|---:|---:|---:|---:|\n",
                self.device
            );
            for t in &self.timings {
                s += &format!(
                    "| {} | {}×{} | {} | {:.3} | {:.3} | {:.2} |\n",
                    t.config, t.input[0], t.input[1], t.batch, t.forward_s, t.step_s, t.steps_per_s
                );
            }
            s += "\n";
        }
        s += if self.passed {
            "all checks passed\n"
        } else {
            "SOME CHECKS FAILED\n"
        };
        s
    }
}
