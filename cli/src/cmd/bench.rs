//! `cobev bench`: stock candle against the project's convolutions, side by side in one run, on
//! the conv shapes of the DAIR-V2X-I R50 configuration at 864×1536 (forward, and forward +
//! backward of input and weight). Prints a markdown table (docs/performance.md keeps the
//! figures); timings are medians over interleaved repetitions, so compare ratios, not runs.

use anyhow::Context;
use cobev_ops::conv2d::bench::{dair_r50_shapes, format_table, time_passes, time_shape, ConvKind};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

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
