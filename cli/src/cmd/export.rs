use std::path::PathBuf;

use anyhow::{bail, Context};
use cobev_pipeline::config::TrainConfig;
use cobev_pipeline::deploy::export::{camera_from_kitti, camera_of_frame, export, ExportOptions};

/// Write a deployment bundle: BatchNorm folded into the convolutions, weights as safetensors
/// (f32 or f16), the model config and, for a fixed roadside camera, its lifting/pooling index
/// tables.
#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The training config of the checkpoint.
    #[arg(long)]
    pub config: PathBuf,
    /// The fixed camera: a KITTI calib file (P2 + Tr_velo_to_cam; give --image-size), or a
    /// frame id of the config's dataset (its calibration and image size).
    #[arg(long)]
    pub camera: Option<String>,
    /// Image size WxH of a --camera calib file.
    #[arg(long)]
    pub image_size: Option<String>,
    /// Store the weights as f16 (half the size; outputs then differ from the checkpoint's by
    /// f16 rounding).
    #[arg(long)]
    pub f16: bool,
    /// Instead of a bundle, write a weights-only checkpoint folder (unfolded; f16 with --f16)
    /// for `cobev train --init-from` or any `--checkpoint` option.
    #[arg(long)]
    pub weights_only: bool,
    /// Bundle folder (written atomically). An existing folder is replaced only when it is a
    /// previous output of `cobev export` (nothing but its files in it).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace --out even if it holds other files (they are deleted with the folder).
    #[arg(long)]
    pub force: bool,
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--image-size {s}: expected WxH, e.g. 1920x1080"))?;
    let (w, h): (u32, u32) = (
        w.parse()
            .with_context(|| format!("--image-size {s}: bad width"))?,
        h.parse()
            .with_context(|| format!("--image-size {s}: bad height"))?,
    );
    if w == 0 || h == 0 {
        bail!("--image-size {s}: width and height must be positive");
    }
    Ok((w, h))
}

/// The camera of a `--camera` argument.
pub fn camera(
    arg: &str,
    image_size: Option<&str>,
    cfg: Option<&TrainConfig>,
) -> anyhow::Result<cobev_data::frames::CameraCalib> {
    let p = std::path::Path::new(arg);
    if p.is_file() {
        let size = image_size
            .context("--camera with a calib file needs --image-size WxH")
            .and_then(parse_size)?;
        return Ok(camera_from_kitti(p, size)?);
    }
    let cfg = cfg.with_context(|| format!("--camera {arg}: no such calib file"))?;
    for split in ["val", "train"] {
        if let Ok(ds) = cobev_pipeline::setup::open_split(cfg, split) {
            if ds.ids().iter().any(|i| i == arg) {
                return Ok(camera_of_frame(&ds, arg)?);
            }
        }
    }
    bail!("--camera {arg}: neither a calib file nor a frame id of the config's dataset")
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let cfg = TrainConfig::from_file(&a.config)?;
    // The folder is replaced as a whole: never one holding anything but a previous output.
    let owned = if a.weights_only {
        cobev_pipeline::outdir::EXPORT_WEIGHTS
    } else {
        cobev_pipeline::outdir::EXPORT_BUNDLE
    };
    owned.check(&a.out, a.force)?;
    if a.weights_only {
        // Check the checkpoint against the config first, as for a bundle.
        cobev_pipeline::model::from_checkpoint(&a.checkpoint, &cfg.model)?;
        cobev_pipeline::deploy::export::export_weights_checkpoint(&a.checkpoint, a.f16, &a.out)?;
        println!(
            "weights-only checkpoint {} ({})",
            a.out.display(),
            if a.f16 { "f16" } else { "f32" }
        );
        return Ok(());
    }
    let camera = match &a.camera {
        Some(c) => Some(camera(c, a.image_size.as_deref(), Some(&cfg))?),
        None => None,
    };
    let protocol = cobev_pipeline::setup::eval_config(&cfg)?.protocol;
    let info = export(
        &a.checkpoint,
        &cfg.model,
        &ExportOptions {
            camera,
            f16: a.f16,
            protocol,
        },
        &a.out,
    )?;
    println!(
        "bundle {}: {} weights, {} BatchNorms folded, {} kept ({}){}",
        a.out.display(),
        info.dtype,
        info.folded.len(),
        info.unfolded_batchnorms.len(),
        info.unfolded_batchnorms.join(", "),
        if info.camera.is_some() {
            ", with the fixed camera's index tables"
        } else {
            ""
        }
    );
    Ok(())
}
