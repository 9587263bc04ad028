use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use cobev_data::error::write_atomic;
use cobev_eval::config::IdsFrom;
use cobev_eval::{evaluate, load_for_config, EvalConfig, FolderSpec, FrameLabels, Protocol};

/// Inputs shared by `cobev eval` and `cobev analyze`.
#[derive(clap::Args)]
pub struct InputArgs {
    /// Prediction folder: one KITTI label file per frame (16 columns, score last).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth folder (label_2), same file names.
    #[arg(long)]
    pub gt: PathBuf,
    /// Benchmark protocol: dair-v2x-i, rope3d or kitti.
    #[arg(long, default_value = "dair-v2x-i")]
    pub protocol: String,
    /// A JSON evaluation config (see data-specs/eval-json.md); replaces the protocol preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Rope3D denorm folder (`<id>.txt` = `a b c d`): needed by the similarity metrics and
    /// the camera-height analysis.
    #[arg(long)]
    pub denorm: Option<PathBuf>,
    /// Calib folder (`<id>.txt`): cam→ego from Tr_velo_to_cam (ego distances, camera height)
    /// and the ROI-mask key.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Which folder lists the frames: `gt` (a missing prediction file = no detections,
    /// warned) or `pred` (the reference evaluator's rule).
    #[arg(long)]
    pub ids_from: Option<String>,
    /// Class map (preset or JSON file) applied to GT and prediction types before the AP,
    /// e.g. rope3d-kitti for raw Rope3D labels.
    #[arg(long)]
    pub class_map: Option<String>,
}

impl InputArgs {
    /// The protocol preset or the config file, with the flags applied, validated.
    pub fn config(&self) -> anyhow::Result<EvalConfig> {
        let mut cfg = match &self.config {
            Some(p) => EvalConfig::from_json_file(p)?,
            None => {
                let p = Protocol::parse(&self.protocol).with_context(|| {
                    format!(
                        "--protocol {}: expected dair-v2x-i, rope3d or kitti",
                        self.protocol
                    )
                })?;
                EvalConfig::preset(p)
            }
        };
        if let Some(ids) = &self.ids_from {
            cfg.ids_from = match ids.as_str() {
                "gt" => IdsFrom::Gt,
                "pred" => IdsFrom::Pred,
                other => bail!("--ids-from {other}: expected gt or pred"),
            };
        }
        if let Some(m) = &self.class_map {
            cfg.class_map = Some(m.clone());
        }
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn spec(&self, cfg: &EvalConfig) -> FolderSpec {
        FolderSpec {
            gt: self.gt.clone(),
            pred: self.pred.clone(),
            denorm: self.denorm.clone(),
            calib: self.calib.clone(),
            ids_from: cfg.ids_from,
        }
    }

    /// Loads the folders with a progress bar; loader warnings are logged and returned.
    pub fn load(&self, cfg: &EvalConfig) -> anyhow::Result<(Vec<FrameLabels>, Vec<String>)> {
        let list_dir = match cfg.ids_from {
            IdsFrom::Gt => &self.gt,
            IdsFrom::Pred => &self.pred,
        };
        let n = count_txt(list_dir);
        let pb = indicatif::ProgressBar::new(n as u64);
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "loading {bar:40} {pos}/{len} frames {elapsed}",
            )
            .unwrap(),
        );
        let r = load_for_config(&self.spec(cfg), cfg, &|| pb.inc(1));
        pb.finish_and_clear();
        let (frames, warnings) = r?;
        for w in &warnings {
            tracing::warn!("{w}");
        }
        Ok((frames, warnings))
    }
}

fn count_txt(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter(|e| e.file_name().to_string_lossy().ends_with(".txt"))
                .count()
        })
        .unwrap_or(0)
}

/// Writes pretty JSON atomically.
pub fn write_json(path: &Path, v: &serde_json::Value) -> anyhow::Result<()> {
    let mut bytes = serde_json::to_vec_pretty(v)?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)?;
    Ok(())
}

/// Evaluate prediction folders with a benchmark's protocol (KITTI AP; Rope3D similarity).
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub input: InputArgs,
    /// Write the results as JSON (schema: data-specs/eval-json.md).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Rope3D: write every matched pair's similarity terms as JSON.
    #[arg(long)]
    pub matches: Option<PathBuf>,
    /// Rope3D: apply the official ROI mask (one mask image, or the tool's mask folder, which
    /// needs --calib). Off by default, like the CoBEV pipeline.
    #[arg(long)]
    pub roi_mask: Option<PathBuf>,
    /// Rope3D: skip the similarity metrics (and the Rope score); no --denorm needed then.
    #[arg(long)]
    pub no_similarity: bool,
    /// Print the effective configuration as JSON and exit (a starting point for --config).
    #[arg(long)]
    pub print_config: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut cfg = a.input.config()?;
    if a.no_similarity {
        cfg.rope3d = None;
    }
    if let Some(m) = &a.roi_mask {
        match cfg.rope3d.as_mut() {
            Some(r) => r.roi_mask = Some(m.clone()),
            None => bail!("--roi-mask is part of the Rope3D protocol (use --protocol rope3d)"),
        }
    }
    if a.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    if cfg.rope3d.is_some() && a.input.denorm.is_none() {
        bail!(
            "the Rope3D similarity metrics need the ground planes: pass --denorm DIR (or \
             --no-similarity for AP only)"
        );
    }
    let (frames, mut warnings) = a.input.load(&cfg)?;
    let t = std::time::Instant::now();
    let mut r = evaluate(&frames, &cfg)?;
    tracing::info!(
        "evaluated {} frames in {:.2} s",
        frames.len(),
        t.elapsed().as_secs_f64()
    );
    warnings.append(&mut r.warnings);
    r.warnings = warnings;
    print!("{}", r.table());
    if let Some(p) = &a.json {
        write_json(p, &r.to_json()).with_context(|| format!("writing {}", p.display()))?;
        eprintln!("results written to {}", p.display());
    }
    if let Some(p) = &a.matches {
        write_json(p, &r.matches_json())?;
        eprintln!("matches written to {}", p.display());
    }
    Ok(())
}
