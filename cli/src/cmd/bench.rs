//! `cobev bench`: stock candle against the project's convolutions, side by side in one run, on
//! the conv shapes of the DAIR-V2X-I R50 configuration at 864×1536 (forward, and forward +
//! backward of input and weight), or (`--model`) on whole networks of the detector built from
//! `cobev_model`. Prints a markdown table (docs/performance.md keeps the figures); timings are
//! medians over interleaved repetitions, so compare ratios, not runs.

use anyhow::Context;
use candle_core::{DType, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::augment::{BdaParams, IdaParams};
use cobev_data::frames::{rigid, rot_y, CameraCalib, Vec3};
use cobev_model::backbone::{ResNet, ResNetConfig};
use cobev_model::batch::Batch;
use cobev_model::camera_aware_hybrid_lifting::{DepthHeightNet, DepthHeightNetConfig};
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::lifting_geometry::LiftingCamera;
use cobev_model::neck::{SecondFpn, SecondFpnConfig};
use cobev_ops::conv2d::bench::{
    dair_r50_shapes, format_table, median, min, time_passes, time_shape, ConvKind,
};
use cobev_ops::conv2d::{set_conv_backend, ConvBackend};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Matrix3;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// Repetitions per shape and backend (after one warm-up).
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Only the layers whose name contains this (e.g. `r50.l3.3x3`, `dhn`, `head`).
    #[arg(long)]
    filter: Option<String>,
    /// Instead of the comparison, time the fast op's forward, grad-input and grad-weight
    /// passes separately (minimum over the repetitions).
    #[arg(long)]
    passes: bool,
    /// Force every tile of the fast kernels to this many output pixels (tuning only; 0 keeps
    /// the automatic choice).
    #[arg(long, default_value_t = 0)]
    tile_px: usize,
    /// Instead of single layers, time a whole network at 864×1536, batch 1: `r50` (the image
    /// backbone) or `image` (backbone + SECONDFPN + DepthHeightNet, everything before the
    /// voxel pooling). Forward in eval mode, and forward + backward in train mode (no warm-up
    /// round: the passes take seconds to minutes); or `detector`, the whole DAIR-V2X-I R50
    /// detector (configs/dair_r50_128x128.json: image branch, voxel pooling, CFS, BEV encoder,
    /// head), forward in eval mode only; or `train-step`, the training step of `--config` (a
    /// training config): forward with the losses, backward and AdamW on one batch of its
    /// training split, `--warmup` + `--steps` times.
    #[arg(long, value_parser = ["r50", "image", "detector", "train-step"])]
    model: Option<String>,
    /// The training config of `--model train-step` (e.g. configs/train/cpu_r18_synth.json).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Batch size of `--model train-step` (default: the config's).
    #[arg(long)]
    batch: Option<usize>,
    /// Timed steps of `--model train-step` (after the warm-up).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Untimed warm-up steps of `--model train-step`.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Write the `--model train-step` timings (every step, medians, peak RSS) to this JSON file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also write the markdown table to this file.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The 1-minute load average, to say how busy the shared machine was.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "unknown".into())
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    anyhow::ensure!(a.reps > 0, "--reps must be at least 1");
    if a.model.as_deref() == Some("train-step") {
        return run_train_step(&a);
    }
    anyhow::ensure!(
        a.config.is_none(),
        "--config is for --model train-step (the other benchmarks build fixed networks)"
    );
    if let Some(m) = &a.model {
        return run_model(m, &a);
    }
    let shapes: Vec<_> = dair_r50_shapes()
        .into_iter()
        .filter(|s| {
            a.filter
                .as_ref()
                .is_none_or(|f| s.name.contains(f.as_str()))
        })
        .collect();
    anyhow::ensure!(!shapes.is_empty(), "no layer name contains {:?}", a.filter);
    let load_before = load_average();
    cobev_ops::conv2d::set_tile_pixels_override(a.tile_px);
    if a.passes {
        println!("| layer | shape | fwd ms | GFLOP/s | grad-input ms | GFLOP/s | grad-weight ms | GFLOP/s |");
        println!("|---|---|---:|---:|---:|---:|---:|---:|");
        for s in shapes.iter().filter(|s| s.kind == ConvKind::Conv) {
            let t = time_passes(s, a.reps)?;
            let gf = |t: f64| s.fwd_flops() / t * 1e-9;
            println!(
                "| {} | {} | {:.1} | {:.0} | {:.1} | {:.0} | {:.1} | {:.0} |",
                s.name,
                s.describe(),
                1e3 * t[0],
                gf(t[0]),
                1e3 * t[1],
                gf(t[1]),
                1e3 * t[2],
                gf(t[2])
            );
        }
        println!(
            "load average {load_before} before, {} after",
            load_average()
        );
        return Ok(());
    }
    let pb = ProgressBar::new(shapes.len() as u64);
    pb.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}")?);
    let mut rows = Vec::with_capacity(shapes.len());
    for s in &shapes {
        pb.set_message(format!("{} {}", s.name, s.describe()));
        rows.push(time_shape(s, a.reps).with_context(|| format!("timing {}", s.name))?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut report = format!(
        "conv2d, batch 1, f32, {} rayon threads, {} reps per backend; load average {} before, {} after.\n\
         ms = median (min); speed-up = candle median / fast median; fwd+bwd GFLOP/s counts 3× the forward FLOPs.\n\n",
        rayon::current_num_threads(),
        a.reps,
        load_before,
        load_average(),
    );
    report += &format_table(&rows);
    println!("{report}");
    if let Some(path) = &a.out {
        cobev_data::error::write_atomic(path, report.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The network under `--model`, with randomly initialised weights.
struct Net {
    backbone: ResNet,
    neck_and_lifting: Option<(SecondFpn, DepthHeightNet)>,
    _vars: VarMap,
}

impl Net {
    fn new(which: &str) -> candle_core::Result<Self> {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &cobev_pipeline::device::current());
        let backbone = ResNet::new(ResNetConfig::image_backbone(50), vb.pp("backbone"))?;
        let neck_and_lifting = if which == "image" {
            let c = backbone.out_channels();
            let neck = SecondFpn::new(
                SecondFpnConfig::image_neck([c[0], c[1], c[2], c[3]]),
                vb.pp("neck"),
            )?;
            let dhn = DepthHeightNet::new(
                DepthHeightNetConfig::paper(512, 240, 90),
                vb.pp("depth_net"),
            )?;
            Some((neck, dhn))
        } else {
            None
        };
        Ok(Net {
            backbone,
            neck_and_lifting,
            _vars: vars,
        })
    }

    /// A scalar that depends on every output (its backward reaches every trained weight).
    fn loss(&self, img: &Tensor, camera: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let feats = self.backbone.forward_t(img, train)?;
        match &self.neck_and_lifting {
            None => {
                let means = feats
                    .iter()
                    .map(|f| f.mean_all())
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Tensor::stack(&means, 0)?.sum_all()
            }
            Some((neck, dhn)) => {
                let x = neck.forward_t(&feats, train)?;
                // DepthHeightNet stays in eval mode: its BatchNorm1d over the camera vector
                // can't use batch statistics of one sample (PyTorch refuses too). The backward
                // still runs through every conv.
                dhn.forward_t(&x, camera, false)?.concat()?.mean_all()
            }
        }
    }
}

/// The DAIR-V2X-I R50 detector (`configs/dair_r50_128x128.json`) with random weights and one
/// random 864×1536 image from a DAIR-like camera (6.5 m high, pitched 12.5°).
fn paper_detector() -> anyhow::Result<(Detector, Batch, VarMap)> {
    let cfg = DetectorConfig::from_json(
        include_str!("../../../configs/dair_r50_128x128.json"),
        std::path::Path::new("configs/dair_r50_128x128.json"),
    )?;
    let vars = VarMap::new();
    let det = Detector::new(
        cfg.clone(),
        VarBuilder::from_varmap(&vars, DType::F32, &cobev_pipeline::device::current()),
    )?;
    let r0 = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let calib = CameraCalib {
        k: Matrix3::new(2181.2, 0.0, 958.2, 0.0, 2176.5, 542.9, 0.0, 0.0, 1.0),
        cam2ego: rigid(
            &(rot_y(12.5f64.to_radians()) * r0),
            &Vec3::new(0.0, 0.0, 6.5),
        ),
        image_size: (1920, 1080),
    };
    let [h, w] = cfg.frustum.final_dim;
    let ida = IdaParams::test_time((1920, 1080), [h as u32, w as u32], [0.0, 0.0]);
    let cam = LiftingCamera::new(calib, ida.matrix(), BdaParams::IDENTITY.matrix())?;
    let vector: Vec<f32> = cam.camera_vector().iter().map(|&v| v as f32).collect();
    let batch = Batch {
        ids: vec!["bench".into()],
        images: (Tensor::rand(0f32, 1f32, (1, 3, h, w), &cobev_pipeline::device::current())?
            - 0.5)?,
        cameras: vec![cam],
        camera_vectors: Tensor::from_vec(vector, (1, 27), &cobev_pipeline::device::current())?,
        gt: vec![Vec::new()],
        lift_targets: None,
    };
    Ok((det, batch, vars))
}

/// `--model`: the whole network with candle's convs and with the fast ones, interleaved.
fn run_model(which: &str, a: &Args) -> anyhow::Result<()> {
    let load_before = load_average();
    // (name, pass) pairs; every pass runs under both backends, interleaved.
    type Pass<'a> = Box<dyn Fn() -> candle_core::Result<()> + 'a>;
    let (net, detector);
    let img = (Tensor::rand(
        0f32,
        1f32,
        (1, 3, 864, 1536),
        &cobev_pipeline::device::current(),
    )? - 0.5)?;
    let camera = Tensor::rand(0f32, 1f32, (1, 27), &cobev_pipeline::device::current())?;
    let passes: Vec<(&str, Pass)> = if which == "detector" {
        detector = paper_detector()?;
        let (det, batch, _) = &detector;
        // Eval mode only: train-mode BatchNorm1d over the camera vector needs a batch of two,
        // which at this size is beyond a CI-class machine's memory for the backward; the
        // training step is timed on the tiny config (scripts/train_step_bench.sh).
        vec![(
            "forward (eval)",
            Box::new(move || det.forward(batch, false).map(drop)),
        )]
    } else {
        net = Net::new(which)?;
        let (net, img, camera) = (&net, &img, &camera);
        vec![
            (
                "forward (eval)",
                // Eval mode (BN on running statistics); the graph is dropped at once.
                Box::new(move || net.loss(img, camera, false).map(|l| drop(l.detach()))),
            ),
            (
                "forward + backward (train)",
                Box::new(move || net.loss(img, camera, true)?.backward().map(drop)),
            ),
        ]
    };
    let backends = [ConvBackend::Candle, ConvBackend::Fast];
    let mut times = vec![[Vec::new(), Vec::new()]; passes.len()];
    // No warm-up round: each pass takes seconds to minutes, so one-time costs are noise.
    let pb = ProgressBar::new((passes.len() * backends.len() * a.reps) as u64);
    for _ in 0..a.reps {
        for (i, &b) in backends.iter().enumerate() {
            set_conv_backend(b);
            for (p, (name, pass)) in passes.iter().enumerate() {
                pb.set_message(format!("{which} {b:?} {name}"));
                let t = Instant::now();
                pass()?;
                times[p][i].push(t.elapsed().as_secs_f64());
                pb.inc(1);
            }
        }
    }
    pb.finish_and_clear();
    set_conv_backend(ConvBackend::Fast);
    let s = |v: &[f64]| format!("{:.2} ({:.2})", median(v), min(v));
    let mut report = format!(
        "`{which}` at 864×1536, batch 1, f32, {} rayon threads, {} reps; load average {} before, {} after.\n\
         s = median (min) seconds; speed-up = candle median / fast median.\n\n\
         | pass | candle s | fast s | speed-up |\n|---|---:|---:|---:|\n",
        rayon::current_num_threads(),
        a.reps,
        load_before,
        load_average(),
    );
    for ((name, _), [candle, fast]) in passes.iter().zip(&times) {
        report += &format!(
            "| {name} | {} | {} | {:.1}× |\n",
            s(candle),
            s(fast),
            median(candle) / median(fast)
        );
    }
    println!("{report}");
    if let Some(path) = &a.out {
        cobev_data::error::write_atomic(path, report.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// `--model train-step`: the project's training step (`cobev_pipeline::step_bench`).
fn run_train_step(a: &Args) -> anyhow::Result<()> {
    let path = a
        .config
        .as_ref()
        .context("--model train-step needs --config (a training config)")?;
    let cfg = cobev_pipeline::config::TrainConfig::from_file(path)?;
    let load_before = load_average();
    let r = cobev_pipeline::step_bench::bench_train_step(&cfg, a.batch, a.steps, a.warmup)?;
    let m = &r.median;
    println!(
        "{}: {} parameters, batch {}, {} rayon threads; load average {load_before} before, {} after\n\
         median of {} steps: step {:.3} s (forward {:.3}, backward {:.3}, optimizer {:.3}), \
         {:.0} minor faults per step, peak RSS {:.0} MiB",
        path.display(),
        r.parameters,
        r.batch,
        r.threads,
        load_average(),
        a.steps,
        m.step_s,
        m.forward_s,
        m.backward_s,
        m.optimizer_s,
        m.minor_faults,
        r.peak_rss_bytes as f64 / (1u64 << 20) as f64
    );
    if let Some(p) = &a.json {
        cobev_data::error::write_atomic(p, serde_json::to_string_pretty(&r)?.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
