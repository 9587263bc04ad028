//! `cobev plot`: a line plot PNG from a JSON spec (scripts/paper_claims.sh draws its robustness
//! curves with it).

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The plot: `{"title", "x_label", "y_label", "markers", "series": [{"label", "points":
    /// [[x, y], …]}]}`.
    #[arg(long)]
    spec: PathBuf,
    /// The PNG to write.
    #[arg(long)]
    png: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    cobev_pipeline::commands::plot::plot_file(&a.spec, &a.png)?;
    println!("written: {}", a.png.display());
    Ok(())
}
