//! `cobev model-info`: parameter counts of a detector config, per module, computed without
//! allocating the weights, and the activation estimate its validation bounds.

use std::path::PathBuf;

use anyhow::Context;

use cobev_model::config::memory::gib;
use cobev_model::config::DetectorConfig;
use cobev_model::detector::module_report;

#[derive(clap::Args)]
pub struct Args {
    /// Detector config (JSON, e.g. configs/dair_r50_128x128.json).
    #[arg(long)]
    config: PathBuf,
    /// Also list each module's direct sub-modules.
    #[arg(long)]
    detail: bool,
    /// Also write every tensor's name and shape (parameters and BatchNorm buffers) to this JSON
    /// file: `{"name": [dims…], …}`, the names a PyTorch `state_dict` of the same network has
    /// (scripts/bench/torch_train_step.py checks its peer against it).
    #[arg(long)]
    shapes: Option<PathBuf>,
}

fn millions(n: usize) -> String {
    format!("{:.3} M", n as f64 / 1e6)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let cfg = DetectorConfig::from_json_file(&a.config)?;
    let (rows, total) = module_report(&cfg)?;
    if let Some(path) = &a.shapes {
        let (_, shapes) = cobev_model::param_count::shape_only(|vb| {
            cobev_model::detector::Detector::new(cfg.clone(), vb)
        })?;
        let text = serde_json::to_string_pretty(&shapes)?;
        cobev_data::error::write_atomic(path, text.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{} ({})", a.config.display(), cfg.name);
    println!("{:<46} {:>12} {:>11}  what", "module", "parameters", "");
    for r in &rows {
        if r.params == 0 && r.children.is_empty() {
            continue;
        }
        println!(
            "{:<46} {:>12} {:>11}  {}",
            r.path,
            r.params,
            millions(r.params),
            r.what
        );
        if a.detail {
            for (c, n) in &r.children {
                println!("  {:<44} {:>12} {:>11}", c, n, millions(*n));
            }
        }
    }
    println!("{:<46} {:>12} {:>11}", "total", total, millions(total));
    let mem = cobev_model::config::memory::MemoryEstimate::of(&cfg);
    println!("\nactivation estimate per sample (f32, forward):");
    for (stage, bytes) in &mem.stages {
        println!("  {:<44} {:>12}", stage, gib(*bytes));
    }
    println!("  {:<44} {:>12}", "total", gib(mem.per_sample()));
    println!(
        "  training step, batch 4 (3 × forward + 4 f32 per weight): {}",
        gib(mem.training(4, total))
    );
    Ok(())
}
