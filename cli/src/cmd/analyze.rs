use std::path::PathBuf;

use anyhow::{bail, Context};
use cobev_eval::binned::{analyze, ApSelect, BinBy, BinSpec, DistanceMeasure};
use cobev_eval::error_analysis::ErrorSpec;
use cobev_eval::{ApMetric, Metric};

use super::eval::{write_json, InputArgs};

/// AP by object distance or camera height, on prediction/GT folders (JSON table + PNG plot);
/// with --errors, the AP each kind of error costs, by range.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// What to bin by: `range` (object distance) or `height` (camera height per frame).
    #[arg(long, required_unless_present = "errors")]
    pub by: Option<String>,
    /// Error analysis instead of plain binning: predictions are matched to the GT, then the
    /// matched ones get the GT's range, direction, centre, size or heading in turn (or the
    /// unmatched ones are removed), and the AP each substitution gains is the AP that error
    /// costs, overall and per range bin (docs/evaluation.md). Writes errors.json, errors.txt
    /// and errors-<class>.png under --out.
    #[arg(long)]
    pub errors: bool,
    /// --errors: a prediction matches a GT of its class within max(M + half the GT's larger
    /// footprint side, F × the GT's range) metres, M set here.
    #[arg(long, default_value_t = 1.0, value_parser = match_radius)]
    pub match_radius: f64,
    /// --errors: F of --match-radius.
    #[arg(long, default_value_t = 0.15, value_parser = super::unit_interval)]
    pub match_fraction: f64,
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
    /// Checkpoint mode: analyse trained models (repeat for several models on one figure, e.g.
    /// depth-only vs height-only vs hybrid). Needs their training configs: --config (one for
    /// all) or --train-config per checkpoint.
    #[arg(long)]
    pub checkpoint: Vec<PathBuf>,
    /// Training config of each --checkpoint, in order.
    #[arg(long)]
    pub train_config: Vec<PathBuf>,
    /// Figure label of each --checkpoint [default: the checkpoint's run folder name].
    #[arg(long)]
    pub label: Vec<String>,
    /// Split to run the models on (checkpoint mode).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Only the first N frames of the split (checkpoint mode).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Output folder of checkpoint mode (<by>.json, <by>.txt, <by>.png) and of --errors.
    #[arg(long, default_value = "runs/analyze")]
    pub out: PathBuf,
}

fn bin_by(a: &Args) -> anyhow::Result<BinBy> {
    Ok(match a.by.as_deref() {
        Some("range") => BinBy::Range,
        Some("height") if a.errors => bail!("--errors bins by range: leave out --by height"),
        Some("height") => BinBy::Height,
        None if a.errors => BinBy::Range,
        Some(other) => bail!("--by {other}: expected range or height"),
        None => bail!("--by: expected range or height"),
    })
}

fn error_spec(a: &Args) -> anyhow::Result<ErrorSpec> {
    let spec = ErrorSpec {
        bins: bin_spec(a, BinBy::Range)?,
        min_radius: a.match_radius,
        radius_fraction: a.match_fraction,
    };
    spec.validate()?;
    Ok(spec)
}

/// `--match-radius`: the range `ErrorSpec::validate` allows, checked where the flag is read.
fn match_radius(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=100.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?}: expected 0 to 100 (metres)")),
    }
}

fn run_errors(a: &Args) -> anyhow::Result<()> {
    let spec = error_spec(a)?;
    let (report, written) = if !a.checkpoint.is_empty() {
        use cobev_pipeline::commands::run::{analyze_errors_checkpoint, AnalysisInput};
        use cobev_pipeline::config::TrainConfig;
        if a.checkpoint.len() != 1 {
            bail!("--errors analyses one --checkpoint at a time");
        }
        let cp = a
            .train_config
            .first()
            .or(a.input.config.as_ref())
            .context("--checkpoint needs its training config (--config)")?;
        let inp = AnalysisInput {
            label: String::new(),
            checkpoint: a.checkpoint[0].clone(),
            config: TrainConfig::from_file(cp)?,
        };
        let mut eval_cfg = cobev_pipeline::setup::eval_config(&inp.config)?;
        let sel = selection(a, &mut eval_cfg)?;
        analyze_errors_checkpoint(&inp, &a.split, &spec, Some(&sel), a.limit, &a.out, true)?
    } else {
        let mut cfg = a.input.config()?;
        let sel = selection(a, &mut cfg)?;
        let (frames, warnings) = a.input.load(&cfg)?;
        for w in &warnings {
            eprintln!("warning: {w}");
        }
        let report = cobev_eval::error_analysis::error_analysis(&frames, &cfg, &spec, &sel)?;
        let written = cobev_pipeline::evaluation::analysis::write_error_analysis(&report, &a.out)?;
        (report, written)
    };
    print!("{}", report.table());
    let list: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    eprintln!("written: {}", list.join(", "));
    Ok(())
}

/// The binning of the flags.
fn bin_spec(a: &Args, by: BinBy) -> anyhow::Result<BinSpec> {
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
    Ok(spec)
}

/// The plotted AP of the flags, checked against the evaluation config.
fn selection(a: &Args, cfg: &mut cobev_eval::EvalConfig) -> anyhow::Result<ApSelect> {
    let mut sel = ApSelect::headline(cfg);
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
    Ok(sel)
}

fn run_checkpoints(a: &Args, by: BinBy) -> anyhow::Result<()> {
    use cobev_pipeline::commands::run::{analyze_checkpoints, AnalysisInput};
    use cobev_pipeline::config::TrainConfig;
    let configs: Vec<PathBuf> = match (a.train_config.len(), &a.input.config) {
        (0, Some(c)) => vec![c.clone(); a.checkpoint.len()],
        (1, _) => vec![a.train_config[0].clone(); a.checkpoint.len()],
        (n, _) if n == a.checkpoint.len() => a.train_config.clone(),
        _ => bail!(
            "give one training config (--config or --train-config) for all checkpoints, or one              --train-config per --checkpoint ({} checkpoints, {} configs)",
            a.checkpoint.len(),
            a.train_config.len()
        ),
    };
    if !a.label.is_empty() && a.label.len() != a.checkpoint.len() {
        bail!(
            "{} --label values for {} checkpoints",
            a.label.len(),
            a.checkpoint.len()
        );
    }
    let mut inputs = Vec::new();
    for (i, (ck, cp)) in a.checkpoint.iter().zip(&configs).enumerate() {
        let label = a.label.get(i).cloned().unwrap_or_else(|| {
            // runs/<name>/checkpoints/step-…: the run folder's name.
            ck.ancestors()
                .nth(2)
                .and_then(|p| p.file_name())
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_else(|| ck.display().to_string())
        });
        inputs.push(AnalysisInput {
            label,
            checkpoint: ck.clone(),
            config: TrainConfig::from_file(cp)?,
        });
    }
    let spec = bin_spec(a, by)?;
    let mut eval_cfg = cobev_pipeline::setup::eval_config(&inputs[0].config)?;
    let sel = selection(a, &mut eval_cfg)?;
    let stem = match by {
        BinBy::Range => "range",
        BinBy::Height => "height",
    };
    let run = cobev_pipeline::commands::run::AnalyzeRun {
        split: a.split.clone(),
        spec,
        sel: Some(sel.clone()),
        limit: a.limit,
        out_dir: a.out.clone(),
        stem: stem.to_string(),
        progress: true,
    };
    let (runs, json, png) = analyze_checkpoints(&inputs, &run)?;
    for r in &runs {
        println!("== {} ==", r.label);
        print!("{}", r.result.table(&sel));
    }
    eprintln!("written: {} and {}", json.display(), png.display());
    Ok(())
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    let by = bin_by(&a)?;
    if a.errors {
        return run_errors(&a);
    }
    if !a.checkpoint.is_empty() {
        return run_checkpoints(&a, by);
    }
    let mut cfg = a.input.config()?;
    // The binned analyses are AP only.
    cfg.rope3d = None;
    let spec = bin_spec(&a, by)?;
    let sel = selection(&a, &mut cfg)?;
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
