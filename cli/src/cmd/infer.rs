use std::path::PathBuf;

use cobev_pipeline::deploy::export::{infer_images, load_bundle};

/// Run a deployment bundle on images: KITTI rows (<out>/<stem>.txt) and overlays
/// (<out>/<stem>.png).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// Bundle folder written by `cobev export`.
    #[arg(long)]
    pub bundle: PathBuf,
    /// Images of the bundle's fixed camera (or of --camera).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Camera of the images when the bundle has none: a KITTI calib file (P2 +
    /// Tr_velo_to_cam); the image size is the first image's.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Output folder: empty, or a previous output of `cobev infer` (only .txt and .png files).
    #[arg(long, default_value = "runs/infer")]
    pub out: PathBuf,
    /// Write into --out even if it holds other files (same-named .txt/.png are overwritten).
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    cobev_pipeline::outdir::INFER.check(&a.out, a.force)?;
    let bundle = load_bundle(&a.bundle)?;
    let calib = match &a.camera {
        Some(c) => {
            let size = cobev_data::formats::image_io::image_size(&a.images[0])?;
            Some(cobev_pipeline::deploy::export::camera_from_kitti(c, size)?)
        }
        None => None,
    };
    let out = infer_images(&bundle, &a.images, calib.as_ref(), &a.out)?;
    for o in &out {
        println!(
            "{}: {} detections → {} , {}",
            o.image.display(),
            o.rows.len(),
            o.labels.display(),
            o.overlay.display()
        );
    }
    Ok(())
}
