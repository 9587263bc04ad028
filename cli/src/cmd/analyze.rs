use std::path::PathBuf;

use anyhow::{bail, Context};
use cobev_eval::binned::{analyze, ApSelect, BinBy, BinSpec, DistanceMeasure};
use cobev_eval::{ApMetric, Metric};

use super::eval::{write_json, InputArgs};

/// AP by object distance or camera height, on prediction/GT folders (JSON table + PNG plot).
#[derive(clap::Args)]
pub struct Args {
    /// What to bin by: `range` (object distance) or `height` (camera height per frame).
    #[arg(long)]
    pub by: String,
    #[command(flatten)]
    pub input: InputArgs,
    /// Bin width in metres [default: 10 for range, 0.1 for height]; bins are centred on
    /// multiples of it (the value at 50 covers [45, 55)).
    #[arg(long)]
    pub width: Option<f64>,
    /// Distance measure for `--by range`: camera (√(x²+z²), default), ego-x or bev-radius
    /// (the last two need --calib or --denorm).
    #[arg(long, default_value = "camera")]
    pub measure: String,
    /// Lowest bin centre [default: from the data].
    #[arg(long)]
    pub min: Option<f64>,
    /// Highest bin centre [default: from the data].
    #[arg(long)]
    pub max: Option<f64>,
    /// Difficulty of the plotted AP.
    #[arg(long, default_value = "moderate")]
    pub difficulty: String,
    /// Overlap setting of the plotted AP [default: the protocol's headline, loose for
    /// DAIR-V2X-I (IoU 0.5/0.25) and Rope3D].
    #[arg(long)]
    pub setting: Option<String>,
    /// Metric of the plotted AP: bbox, bev or 3d [default: 3d].
    #[arg(long)]
    pub metric: Option<String>,
    /// R40 or R11 [default: R40].
    #[arg(long)]
    pub ap_metric: Option<String>,
    /// For `--by height`: a denorm folder (e.g. the training set) whose frames are counted
    /// per bin and drawn as the bars (the paper's frequency).
    #[arg(long)]
    pub frequency_denorm: Option<PathBuf>,
    /// Write the per-bin results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the plot as a PNG.
    #[arg(long)]
    pub png: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut cfg = a.input.config()?;
    // The binned analyses are AP only.
    cfg.rope3d = None;
    let by = match a.by.as_str() {
        "range" => BinBy::Range,
        "height" => BinBy::Height,
        other => bail!("--by {other}: expected range or height"),
    };
    let mut spec = match by {
        BinBy::Range => BinSpec::range(),
        BinBy::Height => BinSpec::height(),
    };
    spec.measure = DistanceMeasure::parse(&a.measure).with_context(|| {
        format!(
            "--measure {}: expected camera, ego-x or bev-radius",
            a.measure
        )
    })?;
    if let Some(w) = a.width {
        spec.width = w;
    }
    spec.min_centre = a.min;
    spec.max_centre = a.max;
    spec.validate()?;
    let mut sel = ApSelect::headline(&cfg);
    sel.difficulty = a.difficulty.clone();
    if let Some(s) = &a.setting {
        sel.setting = s.clone();
    }
    if let Some(m) = &a.metric {
        sel.metric =
            Metric::parse(m).with_context(|| format!("--metric {m}: expected bbox, bev or 3d"))?;
    }
    if let Some(m) = &a.ap_metric {
        sel.ap_metric =
            ApMetric::parse(m).with_context(|| format!("--ap-metric {m}: expected R40 or R11"))?;
    }
    if cfg.difficulty_index(&sel.difficulty).is_none() {
        bail!(
            "--difficulty {}: not a difficulty of the protocol",
            sel.difficulty
        );
    }
    if cfg.setting_index(&sel.setting).is_none() {
        bail!(
            "--setting {}: not an overlap setting of the protocol",
            sel.setting
        );
    }
    if !cfg.ap_metrics.contains(&sel.ap_metric) {
        cfg.ap_metrics.push(sel.ap_metric);
    }
    let (frames, warnings) = a.input.load(&cfg)?;
    let mut r = analyze(&frames, &cfg, &spec)?;
    r.warnings.splice(0..0, warnings);
    if let Some(dir) = &a.frequency_denorm {
        if by != BinBy::Height {
            bail!("--frequency-denorm is for --by height");
        }
        let mut heights = Vec::new();
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "txt"))
            .collect();
        entries.sort();
        for p in entries {
            heights.push(cobev_eval::labels::read_denorm(&p)?.camera_height());
        }
        r.set_frequency(&heights);
    }
    print!("{}", r.table(&sel));
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(p) = &a.json {
        write_json(p, &r.to_json(&sel))?;
        eprintln!("binned results written to {}", p.display());
    }
    if let Some(p) = &a.png {
        r.save_png(&sel, p)?;
        eprintln!("plot written to {}", p.display());
    }
    Ok(())
}
