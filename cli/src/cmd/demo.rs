use std::path::{Path, PathBuf};

use cobev_data::dair::DairDataset;
use cobev_data::sample::Source;
use cobev_synth::{generate, SynthConfig, SynthSummary};

use super::inspect;

/// The main job on the embedded synthetic dataset. First version: generate the default
/// synthetic set and inspect a few frames; training and evaluation steps are appended here.
#[derive(clap::Args)]
pub struct Args {
    /// Run folder: the dataset goes to <out>/data, pictures to <out>/inspect.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Seed of the synthetic set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Step 1: the default synthetic set.
fn step_data(out: &Path, seed: u64) -> anyhow::Result<SynthSummary> {
    let cfg = SynthConfig {
        seed,
        ..SynthConfig::default()
    };
    let s = generate(&cfg, &out.join("data"))?;
    super::synth::print_summary(&s);
    Ok(s)
}

/// Step 2: overlay + BEV pictures of the first frame of every intersection.
fn step_inspect(out: &Path, data: &SynthSummary) -> anyhow::Result<Vec<PathBuf>> {
    let ds = DairDataset::open(&data.root)?;
    let per = SynthConfig::default().frames_per_intersection;
    let ids: Vec<String> = ds.ids().step_by(per).map(String::from).collect();
    let src = Source::Dair(ds);
    let mut written = Vec::new();
    for id in ids {
        let s = inspect::load_sample(&src, &id)?;
        let p = out.join("inspect").join(format!("{id}.png"));
        inspect::write_panel(&s, &p)?;
        written.push(p);
    }
    println!("inspected {} frames:", written.len());
    for p in &written {
        println!("  {}", p.display());
    }
    Ok(written)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let data = step_data(&a.out, a.seed)?;
    step_inspect(&a.out, &data)?;
    println!("demo run folder: {}", a.out.display());
    Ok(())
}
