//! `cobev`: the command-line front end. It parses arguments and calls the library crates; no
//! logic of its own lives here. Each subcommand's argument struct and handler live in
//! `src/cmd/<name>.rs`.

use clap::{Parser, Subcommand};

mod cmd;

#[derive(Parser)]
#[command(
    name = "cobev",
    version,
    about = "CoBEV roadside monocular 3D detection toolkit"
)]
struct Cli {
    /// Colour in the log lines on stderr: `auto` colours only a terminal, and not when the
    /// NO_COLOR environment variable is set (https://no-color.org).
    #[arg(long, global = true, value_enum, default_value_t = Color::Auto)]
    color: Color,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Color {
    Auto,
    Always,
    Never,
}

impl Color {
    fn ansi(self) -> bool {
        use std::io::IsTerminal;
        match self {
            Color::Always => true,
            Color::Never => false,
            Color::Auto => {
                std::io::stderr().is_terminal()
                    && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
            }
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// AP by object distance or camera height on prediction/GT folders (JSON + PNG).
    Analyze(cmd::analyze::Args),
    /// Time stock candle's convolutions against the project's, side by side (R50 shapes).
    Bench(cmd::bench::Args),
    /// The geometric ceiling of a detector config: ground truth snapped to its frustum and bins.
    Ceiling(cmd::ceiling::Args),
    /// Print the class mappings of the DAIR-V2X-I and Rope3D benchmarks.
    Classes(cmd::classes::Args),
    /// The main job: synthetic set, evaluation of the shipped checkpoint (seconds;
    /// `--train-minutes` fine-tunes it first), overlays, analyses.
    Demo(cmd::demo::Args),
    /// Check a compute device (--device cuda) against the CPU kernels: every op, a training
    /// step of each config, timings.
    DeviceCheck(cmd::device_check::Args),
    /// Write a deployment bundle (folded BatchNorm, f32/f16 weights, fixed-camera tables).
    Export(cmd::export::Args),
    /// Evaluate with a benchmark's protocol: KITTI-format prediction folders, or a checkpoint
    /// on a split of its config (--checkpoint, --split homologous|heterologous).
    Eval(cmd::eval::Args),
    /// Read official PyTorch weights (Lightning .ckpt, torchvision .pth) into a checkpoint.
    Import(cmd::import::Args),
    /// Run a deployment bundle on images (KITTI rows and overlay PNGs).
    Infer(cmd::infer::Args),
    /// Print a frame's calibration and objects; write its boxes on the image and in BEV (PNG).
    Inspect(cmd::inspect::Args),
    /// Evaluate every checkpoint of a training run: AP against the step (JSON + PNG).
    LearningCurve(cmd::learning_curve::Args),
    /// Parameter counts of a detector config, per module (no weights are allocated).
    ModelInfo(cmd::model_info::Args),
    /// Robustness sweep of a checkpoint under seeded calibration noise (focal, roll, pitch).
    Perturb(cmd::perturb::Args),
    /// A line plot PNG from a JSON spec of series (curves across several runs).
    Plot(cmd::plot::Args),
    /// Generate the synthetic roadside dataset in the DAIR-V2X-I native layout.
    Synth(cmd::synth::Args),
    /// Train the detector of a config (checkpoints, metrics log, loss curve; --resume).
    Train(cmd::train::Args),
}

fn main() -> anyhow::Result<()> {
    cobev_pipeline::setup::configure_allocator();
    cobev_pipeline::setup::configure_candle_threads();
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(cli.color.ansi())
        .init();
    match cli.command {
        Command::Analyze(a) => cmd::analyze::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Ceiling(a) => cmd::ceiling::run(a),
        Command::Classes(a) => cmd::classes::run(a),
        Command::Demo(a) => cmd::demo::run(a),
        Command::DeviceCheck(a) => cmd::device_check::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Export(a) => cmd::export::run(a),
        Command::Import(a) => cmd::import::run(a),
        Command::Infer(a) => cmd::infer::run(a),
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::LearningCurve(a) => cmd::learning_curve::run(a),
        Command::ModelInfo(a) => cmd::model_info::run(a),
        Command::Perturb(a) => cmd::perturb::run(a),
        Command::Plot(a) => cmd::plot::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Train(a) => cmd::train::run(a),
    }
}
