//! `cobev bench`'s measurements: stock candle against the project's convolutions, side by side
//! in one run, on the conv shapes of the DAIR-V2X-I R50 configuration at 864×1536 (forward, and
//! forward + backward of input and weight), or on whole networks of the detector. Each returns
//! a markdown report (docs/performance.md keeps the figures); timings are medians over
//! interleaved repetitions, so compare ratios, not runs. Nothing here asserts a time.

use std::time::Instant;

use candle_core::{DType, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_data::augmentation::augment::{BdaParams, IdaParams};
use cobev_data::frames::CameraCalib;
use cobev_model::batch::Batch;
use cobev_model::config::DetectorConfig;
use cobev_model::detector::Detector;
use cobev_model::image::backbone::{ResNet, ResNetConfig};
use cobev_model::image::neck::{SecondFpn, SecondFpnConfig};
use cobev_model::lifting::camera_aware_hybrid_lifting::{DepthHeightNet, DepthHeightNetConfig};
use cobev_model::lifting::lifting_geometry::LiftingCamera;
use cobev_ops::conv2d::bench::{
    dair_r50_shapes, format_table, median, min, time_passes, time_shape, ConvKind,
};
use cobev_ops::conv2d::{set_conv_backend, ConvBackend};
use indicatif::{ProgressBar, ProgressStyle};

use crate::error::{PipelineError, Result};

/// The 1-minute load average, to say how busy the shared machine was.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "unknown".into())
}

/// `cobev bench`: the conv layers of the DAIR-V2X-I R50 configuration at 864×1536 whose name
/// contains `filter`, stock candle against the fast ops, `reps` interleaved repetitions each
/// (`passes`: the fast op's forward, grad-input and grad-weight timed separately instead);
/// `tile_px` forces the fast kernels' tile size (0: automatic). The markdown report.
pub fn bench_layers(
    filter: Option<&str>,
    reps: usize,
    passes: bool,
    tile_px: usize,
    progress: bool,
) -> Result<String> {
    let shapes: Vec<_> = dair_r50_shapes()
        .into_iter()
        .filter(|s| filter.as_ref().is_none_or(|f| s.name.contains(f)))
        .collect();
    if shapes.is_empty() {
        return Err(PipelineError::invalid(format!(
            "no layer name contains {:?}",
            filter
        )));
    }
    let load_before = load_average();
    cobev_ops::conv2d::set_tile_pixels_override(tile_px);
    if passes {
        let mut report = String::from(
            "| layer | shape | fwd ms | GFLOP/s | grad-input ms | GFLOP/s | grad-weight ms | GFLOP/s |\n\
             |---|---|---:|---:|---:|---:|---:|---:|\n",
        );
        for s in shapes.iter().filter(|s| s.kind == ConvKind::Conv) {
            let t = time_passes(s, reps)?;
            let gf = |t: f64| s.fwd_flops() / t * 1e-9;
            report += &format!(
                "| {} | {} | {:.1} | {:.0} | {:.1} | {:.0} | {:.1} | {:.0} |\n",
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
        report += &format!(
            "load average {load_before} before, {} after\n",
            load_average()
        );
        return Ok(report);
    }
    let pb = if progress {
        ProgressBar::new(shapes.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) = ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}") {
        pb.set_style(style);
    }
    let mut rows = Vec::with_capacity(shapes.len());
    for s in &shapes {
        pb.set_message(format!("{} {}", s.name, s.describe()));
        rows.push(
            time_shape(s, reps)
                .map_err(|e| PipelineError::invalid(format!("timing {}: {e}", s.name)))?,
        );
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut report = format!(
        "conv2d, batch 1, f32, {} rayon threads, {} reps per backend; load average {} before, {} after.\n\
         ms = median (min); speed-up = candle median / fast median; fwd+bwd GFLOP/s counts 3× the forward FLOPs.\n\n",
        rayon::current_num_threads(),
        reps,
        load_before,
        load_average(),
    );
    report += &format_table(&rows);
    Ok(report)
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
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &crate::device::current());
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
/// random 864×1536 image from the DAIR-like camera ([`CameraCalib::dair_like`]).
fn paper_detector() -> Result<(Detector, Batch, VarMap)> {
    let cfg = DetectorConfig::from_json(
        include_str!("../../../../configs/dair_r50_128x128.json"),
        std::path::Path::new("configs/dair_r50_128x128.json"),
    )?;
    let vars = VarMap::new();
    let det = Detector::new(
        cfg.clone(),
        VarBuilder::from_varmap(&vars, DType::F32, &crate::device::current()),
    )?;
    let calib = CameraCalib::dair_like();
    let [h, w] = cfg.frustum.final_dim;
    let ida = IdaParams::test_time((1920, 1080), [h as u32, w as u32], [0.0, 0.0]);
    let cam = LiftingCamera::new(calib, ida.matrix(), BdaParams::IDENTITY.matrix())
        .map_err(|e| PipelineError::invalid(format!("bench camera: {e}")))?;
    let vector: Vec<f32> = cam.camera_vector().iter().map(|&v| v as f32).collect();
    let batch = Batch {
        ids: vec!["bench".into()],
        images: (Tensor::rand(0f32, 1f32, (1, 3, h, w), &crate::device::current())? - 0.5)?,
        cameras: vec![cam],
        camera_vectors: Tensor::from_vec(vector, (1, 27), &crate::device::current())?,
        gt: vec![Vec::new()],
        lift_targets: None,
    };
    Ok((det, batch, vars))
}

/// `cobev bench --model r50|image|detector`: the whole network at 864×1536, batch 1, with
/// candle's convs and with the fast ones, interleaved `reps` times; the markdown report.
pub fn bench_network(which: &str, reps: usize, progress: bool) -> Result<String> {
    if !matches!(which, "r50" | "image" | "detector") {
        return Err(PipelineError::invalid(format!(
            "bench network {which:?}: expected r50, image or detector"
        )));
    }
    let load_before = load_average();
    // (name, pass) pairs; every pass runs under both backends, interleaved.
    type Pass<'a> = Box<dyn Fn() -> candle_core::Result<()> + 'a>;
    let (net, detector);
    let img = (Tensor::rand(0f32, 1f32, (1, 3, 864, 1536), &crate::device::current())? - 0.5)?;
    let camera = Tensor::rand(0f32, 1f32, (1, 27), &crate::device::current())?;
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
    let pb = if progress {
        ProgressBar::new((passes.len() * backends.len() * reps) as u64)
    } else {
        ProgressBar::hidden()
    };
    for _ in 0..reps {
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
        reps,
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
    Ok(report)
}
