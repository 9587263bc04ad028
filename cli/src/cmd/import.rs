use std::path::{Path, PathBuf};

use anyhow::Context;
use cobev_model::config::{DetectorConfig, FusionMethod, LiftingMode};
use cobev_pipeline::commands::import::{import, ImportOptions, Source, OUTPUT};

/// Read official PyTorch weights without Python — a CoBEV / BEVHeight Lightning `.ckpt` or a
/// torchvision ResNet `.pth` — check every name and shape against the model, and write a
/// weights-only checkpoint folder for `cobev train --init-from` and `--checkpoint` options.
#[derive(clap::Args)]
pub struct Args {
    /// The PyTorch file (`torch.save` zip format).
    pub input: PathBuf,
    /// Checkpoint folder to write (atomically). An existing folder is replaced only when it
    /// is a previous checkpoint output (nothing but its files in it).
    #[arg(long)]
    pub out: PathBuf,
    /// The model to import into: a detector config, or a training config (its `model`).
    /// Without it the model config is derived from the checkpoint (a Lightning checkpoint's
    /// shapes, geometry buffers and hyper-parameters); a torchvision `.pth` needs it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Also write the model config of the checkpoint to this JSON file (for the `model` of a
    /// training config).
    #[arg(long)]
    pub write_config: Option<PathBuf>,
    /// Seed of the weights the file does not hold (a `.pth` gives only the image backbone).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace --out even if it holds other files (they are deleted with the folder).
    #[arg(long)]
    pub force: bool,
}

/// A detector config file, or the `model` of a training config file.
fn model_config(path: &Path) -> anyhow::Result<DetectorConfig> {
    let text = cobev_data::error::read_text(path)?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| cobev_data::DataError::parse(path, e.line(), e.to_string()))?;
    if v.get("model").is_some() {
        Ok(cobev_pipeline::config::TrainConfig::from_file(path)?.model)
    } else {
        Ok(DetectorConfig::from_json_file(path)?)
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    OUTPUT.check(&a.out, a.force)?;
    let config = a.config.as_deref().map(model_config).transpose()?;
    let r = import(
        &a.input,
        &ImportOptions {
            config,
            seed: a.seed,
        },
        &a.out,
    )?;
    if let Some(p) = &a.write_config {
        let mut text = r.config.to_json();
        text.push('\n');
        cobev_data::error::write_atomic(p, text.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    println!(
        "{}: {} → checkpoint {}",
        a.input.display(),
        r.source.describe(),
        r.checkpoint.display()
    );
    println!(
        "  {} weights imported{}, {} keys not carried over (BatchNorm counters, geometry \
         buffers, classifier)",
        r.imported,
        if r.source == Source::TorchvisionResNet {
            format!(", {} initialised from seed {}", r.initialised, a.seed)
        } else {
            String::new()
        },
        r.skipped.len()
    );
    let c = &r.config;
    let lifting = match c.lifting.mode {
        LiftingMode::Hybrid => format!(
            "hybrid lifting ({} depth / {} height bins), fusion {:?}{}",
            c.frustum.depth.count(),
            c.frustum.height.count,
            c.fusion.method,
            if c.fusion.method == FusionMethod::Cfs {
                format!(" ({:?} variant)", c.fusion.cfs_variant)
            } else {
                String::new()
            }
        ),
        LiftingMode::HeightOnly => format!("height-only lifting ({} bins)", c.frustum.height.count),
        LiftingMode::DepthOnly => format!("depth-only lifting ({} bins)", c.frustum.depth.count()),
    };
    println!(
        "  model config {}: ResNet-{}, {lifting}, convention {:?}, boxes {:?}, grid {:?}",
        if r.derived {
            "derived from the checkpoint"
        } else {
            "given"
        },
        c.backbone.depth,
        c.convention,
        c.box_convention,
        c.grid.size()
    );
    for w in &r.warnings {
        println!("  note: {w}");
    }
    if let Some(p) = &a.write_config {
        println!("  model config written to {}", p.display());
    }
    Ok(())
}
