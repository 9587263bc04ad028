//! `cobev bench`: stock candle against the project's convolutions, side by side in one run, on
//! the conv shapes of the DAIR-V2X-I R50 configuration at 864×1536 (forward, and forward +
//! backward of input and weight), or (`--model`) on whole networks of the detector built from
//! `cobev_model`. Prints a markdown table (docs/performance.md keeps the figures); timings are
//! medians over interleaved repetitions, so compare ratios, not runs.

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cobev_model::backbone::{ResNet, ResNetConfig};
use cobev_model::camera_aware_hybrid_lifting::{DepthHeightNet, DepthHeightNetConfig};
use cobev_model::neck::{SecondFpn, SecondFpnConfig};
use cobev_ops::conv2d::bench::{
    dair_r50_shapes, format_table, median, min, time_passes, time_shape, ConvKind,
};
use cobev_ops::conv2d::{set_conv_backend, ConvBackend};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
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
    /// round: the passes take seconds to minutes).
    #[arg(long, value_parser = ["r50", "image"])]
    model: Option<String>,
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
    anyhow::ensure!(a.reps > 0, "--reps must be at least 1");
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
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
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

/// `--model`: the whole network with candle's convs and with the fast ones, interleaved.
fn run_model(which: &str, a: &Args) -> anyhow::Result<()> {
    let load_before = load_average();
    let net = Net::new(which)?;
    let img = (Tensor::rand(0f32, 1f32, (1, 3, 864, 1536), &Device::Cpu)? - 0.5)?;
    let camera = Tensor::rand(0f32, 1f32, (1, 27), &Device::Cpu)?;
    let backends = [ConvBackend::Candle, ConvBackend::Fast];
    let mut fwd = [Vec::new(), Vec::new()];
    let mut step = [Vec::new(), Vec::new()];
    // No warm-up round: each pass takes seconds to minutes, so one-time costs are noise.
    let pb = ProgressBar::new((2 * backends.len() * a.reps) as u64);
    for _ in 0..a.reps {
        for (i, &b) in backends.iter().enumerate() {
            set_conv_backend(b);
            pb.set_message(format!("{which} {b:?} forward"));
            let t = Instant::now();
            // Eval mode (BN on running statistics); the graph is dropped at once.
            let l = net.loss(&img, &camera, false)?.detach();
            drop(l);
            let tf = t.elapsed().as_secs_f64();
            pb.inc(1);
            pb.set_message(format!("{which} {b:?} forward+backward"));
            let t = Instant::now();
            let grads = net.loss(&img, &camera, true)?.backward()?;
            drop(grads);
            let ts = t.elapsed().as_secs_f64();
            pb.inc(1);
            fwd[i].push(tf);
            step[i].push(ts);
        }
    }
    pb.finish_and_clear();
    set_conv_backend(ConvBackend::Fast);
    let s = |v: &[f64]| format!("{:.2} ({:.2})", median(v), min(v));
    let report = format!(
        "`{which}` at 864×1536, batch 1, f32, {} rayon threads, {} reps; load average {} before, {} after.\n\
         s = median (min) seconds; speed-up = candle median / fast median.\n\n\
         | pass | candle s | fast s | speed-up |\n|---|---:|---:|---:|\n\
         | forward (eval) | {} | {} | {:.1}× |\n\
         | forward + backward (train) | {} | {} | {:.1}× |\n",
        rayon::current_num_threads(),
        a.reps,
        load_before,
        load_average(),
        s(&fwd[0]),
        s(&fwd[1]),
        median(&fwd[0]) / median(&fwd[1]),
        s(&step[0]),
        s(&step[1]),
        median(&step[0]) / median(&step[1]),
    );
    println!("{report}");
    if let Some(path) = &a.out {
        cobev_data::error::write_atomic(path, report.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
