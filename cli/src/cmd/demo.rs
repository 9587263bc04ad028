use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use cobev_data::dataset::Source;
use cobev_data::formats::dair::DairDataset;
use cobev_eval::binned::{ApSelect, BinSpec};
use cobev_pipeline::commands::run::{eval_checkpoint, train_config};
use cobev_pipeline::config::TrainConfig;
use cobev_pipeline::evaluation::analysis::{analyze_run, camera_heights, write_analysis};
use cobev_pipeline::setup::{deadline_in, TrainRun};
use cobev_pipeline::split_evaluation::EvalRun;
use cobev_synth::{generate, SynthConfig, SynthSummary};

use super::inspect;

/// The CPU detector and its training recipe on the synthetic set (the files of `configs/`,
/// embedded so the demo runs from any folder).
const DEMO_MODEL: &str = include_str!("../../../configs/cpu_r18_w32.json");
const DEMO_TRAIN: &str = include_str!("../../../configs/train/cpu_r18_synth_30min.json");

/// Where the demo's starting checkpoint lives in the repository (see its README.md for the
/// command that made it).
fn bundled_checkpoint() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/demo-checkpoint")
}

/// The main job on the embedded synthetic dataset: generate the set, inspect a few frames,
/// evaluate the shipped checkpoint of the CPU config (trained on another synthetic set, so
/// every camera here is new to it; fine-tuned first for `--train-minutes` if asked) on the val
/// split, draw the detections and the range/height analyses, and print where everything went.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub device: super::DeviceArg,
    /// Run folder: data/, inspect/, train/, eval/, overlays/, analysis/ (train/ is recreated).
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Seed of the synthetic set.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Training (fine-tuning) budget in minutes (wall clock) [default: 0 with a starting
    /// checkpoint, 4 without].
    #[arg(long)]
    pub train_minutes: Option<f64>,
    /// Start from this checkpoint of the CPU config [default: the repository's
    /// assets/demo-checkpoint when present, else from scratch].
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Train from the seeded initialisation even if a bundled checkpoint exists.
    #[arg(long)]
    pub from_scratch: bool,
    /// Only generate and inspect (no training).
    #[arg(long)]
    pub no_train: bool,
    /// Detections scoring below this are left out of the overlays (they are all evaluated).
    #[arg(long, default_value_t = 0.3, value_parser = super::unit_interval)]
    pub display_threshold: f64,
}

/// Step 1: the default synthetic set.
fn step_data(out: &Path, seed: u64) -> anyhow::Result<SynthSummary> {
    let cfg = SynthConfig {
        seed,
        // The dense depth/height supervision's targets, for fine-tuning or training.
        depth: true,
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

/// The demo's training config: the CPU recipe pointed at the demo's data.
fn demo_config(out: &Path, data: &SynthSummary) -> anyhow::Result<TrainConfig> {
    let mut cfg: serde_json::Value = serde_json::from_str(DEMO_TRAIN)?;
    let model: serde_json::Value = serde_json::from_str(DEMO_MODEL)?;
    let root = std::path::absolute(&data.root)?;
    let split = root.join(cobev_synth::SPLIT_FILE);
    cfg["model"] = model;
    for s in ["train", "val"] {
        cfg["data"][s]["root"] = serde_json::json!(root);
        cfg["data"][s]["split_file"] = serde_json::json!(split);
    }
    let path = out.join("train.json");
    cobev_data::error::write_atomic(&path, serde_json::to_string_pretty(&cfg)?.as_bytes())?;
    Ok(TrainConfig::from_file(&path)?)
}

/// Pictures of the first val frames: the detections scoring at least `min_score` over the
/// ground truth (`cobev_pipeline::evaluation::overlay`).
fn step_overlays(
    out: &Path,
    cfg: &TrainConfig,
    frames: &[cobev_eval::FrameLabels],
    min_score: f64,
) -> anyhow::Result<Vec<PathBuf>> {
    let ds = cfg.split_spec("val")?.open()?;
    let mut written = Vec::new();
    for (i, f) in frames.iter().enumerate().take(4) {
        let s = ds.load(i)?;
        let panel = cobev_pipeline::evaluation::overlay::detection_panel(
            &s,
            &f.pred,
            &cfg.model.grid,
            min_score,
        );
        let p = out.join("overlays").join(format!("{}.png", s.id));
        cobev_viz::save_png(&panel, &p)?;
        written.push(p);
    }
    Ok(written)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    a.device.select()?;
    let t0 = Instant::now();
    let data = step_data(&a.out, a.seed)?;
    step_inspect(&a.out, &data)?;
    if a.no_train {
        println!("demo run folder: {}", a.out.display());
        return Ok(());
    }
    let cfg = demo_config(&a.out, &data)?;
    let init = match (&a.init_from, a.from_scratch) {
        (Some(p), _) => Some(p.clone()),
        (None, false) if bundled_checkpoint().join("state.json").is_file() => {
            Some(bundled_checkpoint())
        }
        _ => None,
    };
    let minutes = a
        .train_minutes
        .unwrap_or(if init.is_some() { 0.0 } else { 4.0 });
    let train_dir = a.out.join("train");
    let mut trained = None;
    // 0 evaluates the starting checkpoint as it is.
    let deadline = (minutes != 0.0)
        .then(|| deadline_in(minutes, "--train-minutes"))
        .transpose()?;
    let ckpt = if let Some(deadline) = deadline {
        match &init {
            Some(p) => println!("fine-tuning {} for {minutes} min", p.display()),
            None => println!("training from scratch for {minutes} min (no bundled checkpoint)"),
        }
        if train_dir.exists() {
            std::fs::remove_dir_all(&train_dir)
                .with_context(|| format!("clearing {}", train_dir.display()))?;
        }
        let summary = train_config(
            &cfg,
            &TrainRun {
                out_dir: train_dir.clone(),
                resume: false,
                progress: true,
                max_steps: None,
                init_from: init,
                deadline: Some(deadline),
                allow_config_change: false,
            },
        )?;
        println!(
            "trained {} steps in {:.0} s ({:.2} samples/s)",
            summary.losses.len(),
            summary.wall_s,
            summary.samples_per_s
        );
        let c = summary
            .last_checkpoint
            .clone()
            .context("training wrote no checkpoint")?;
        trained = Some(summary);
        c
    } else {
        let c =
            init.context("no starting checkpoint and --train-minutes 0: nothing to evaluate")?;
        println!(
            "evaluating {} (trained on another synthetic set: every camera here is new to it)",
            c.display()
        );
        c
    };

    let eval = eval_checkpoint(
        &cfg,
        &ckpt,
        &EvalRun {
            split: "val".into(),
            out_dir: a.out.join("eval"),
            progress: true,
            ..Default::default()
        },
    )?;
    let h = cobev_pipeline::split_evaluation::headline_json(&eval.result);
    println!("val {} {}: {}", h["protocol"], h["headline"], h["ap"]);

    let overlays = step_overlays(&a.out, &cfg, &eval.frames, a.display_threshold)?;

    let eval_cfg = cobev_pipeline::setup::eval_config(&cfg)?;
    let sel = ApSelect::headline(&eval_cfg);
    let heights = camera_heights(&cfg.data.train.open()?)?;
    let adir = a.out.join("analysis");
    let mut analysis = Vec::new();
    for (stem, spec) in [("range", BinSpec::range()), ("height", BinSpec::height())] {
        let r = analyze_run(
            "cpu_r18_w32",
            &eval.frames,
            &eval_cfg,
            &spec,
            Some(&heights),
        )?;
        let (_, png) = write_analysis(&[r], &eval_cfg.classes, &sel, &adir, stem)?;
        analysis.push(png);
    }

    println!(
        "\ndemo finished in {:.0} s; run folder {}:",
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    println!("  dataset        {}", data.root.display());
    println!("  inspections    {}", a.out.join("inspect").display());
    println!("  checkpoint     {}", ckpt.display());
    if let Some(summary) = &trained {
        println!("  metrics log    {}", summary.metrics_log.display());
        println!("  loss curve     {}", summary.loss_curve.display());
    }
    println!("  predictions    {}", eval.pred_dir.display());
    println!(
        "  evaluation     {} / {}",
        eval.report_txt.display(),
        eval.report_json.display()
    );
    for p in overlays.iter().chain(&analysis) {
        println!("  picture        {}", p.display());
    }
    Ok(())
}
