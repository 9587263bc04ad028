use std::path::PathBuf;

use cobev_synth::{generate, SynthConfig, SynthSummary};

/// Generate the synthetic roadside dataset (DAIR-V2X-I native layout).
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (created; files of the same names are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of everything generated [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Number of intersections (fixed cameras) [default: 6].
    #[arg(long)]
    pub intersections: Option<usize>,
    /// Frames per intersection [default: 15].
    #[arg(long)]
    pub frames_per_intersection: Option<usize>,
    /// Also ray-cast a virtual-LiDAR point cloud per frame (velodyne/{id}.pcd).
    #[arg(long)]
    pub lidar: bool,
    /// Also write each frame's exact depth map (depth/{id}.png, 16-bit PNG, depth · 256): the
    /// dense depth/height supervision's source.
    #[arg(long)]
    pub depth: bool,
    /// Scale of image sizes (and focal lengths), 0.1–4 [default: 1].
    #[arg(long, alias = "scale")]
    pub image_scale: Option<f64>,
    /// Hold out every k-th intersection as `heterologous` (0 = none) [default: 3].
    #[arg(long)]
    pub heterologous_every: Option<usize>,
    /// Every k-th frame of the other intersections goes to `val` (0 = none) [default: 4].
    #[arg(long)]
    pub val_every: Option<usize>,
    /// Objects with fewer visible pixels are not labelled [default: 1].
    #[arg(long)]
    pub min_visible_pixels: Option<u32>,
}

impl Args {
    /// The generator config: the library defaults, overridden by the given flags.
    pub fn config(&self) -> SynthConfig {
        let d = SynthConfig::default();
        SynthConfig {
            seed: self.seed.unwrap_or(d.seed),
            intersections: self.intersections.unwrap_or(d.intersections),
            frames_per_intersection: self
                .frames_per_intersection
                .unwrap_or(d.frames_per_intersection),
            image_scale: self.image_scale.unwrap_or(d.image_scale),
            lidar: self.lidar,
            depth: self.depth,
            heterologous_every: self.heterologous_every.unwrap_or(d.heterologous_every),
            val_every: self.val_every.unwrap_or(d.val_every),
            min_visible_pixels: self.min_visible_pixels.unwrap_or(d.min_visible_pixels),
            ..d
        }
    }
}

/// Prints what a generation run wrote.
pub fn print_summary(s: &SynthSummary) {
    println!("synthetic DAIR-V2X-I set written to {}", s.root.display());
    println!(
        "  {} frames ({} train, {} val, {} heterologous) in {:.1} s",
        s.frames, s.train, s.val, s.heterologous, s.seconds
    );
    let classes: Vec<String> = s
        .per_class
        .iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect();
    println!(
        "  {} labelled objects: {}",
        s.labelled_objects,
        classes.join(", ")
    );
    if s.lidar_points > 0 {
        println!("  {} LiDAR points", s.lidar_points);
    }
    println!(
        "  split file: {}",
        s.root.join(cobev_synth::SPLIT_FILE).display()
    );
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let cfg = a.config();
    let summary = generate(&cfg, &a.out)?;
    print_summary(&summary);
    Ok(())
}
