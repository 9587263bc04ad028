//! The paper's robustness sweep (Tab. "robustness", protocol.md §4): evaluate a model on the
//! validation split under each combination of disturbed calibration factors. Every frame of a
//! disturbed condition is perturbed (focal scale ~ N(1, 0.2), roll and pitch ~ N(0°, 1.67°),
//! image warped with the exact homography so image and calibration stay consistent) with draws
//! keyed by (trial seed, frame), so the roll a frame gets is the same in "roll", "roll+pitch"
//! and "all", and a rerun with the same seed reproduces the table.

use std::fmt::Write as _;
use std::sync::Arc;

use cobev_data::augmentation::perturb::{PerturbConfig, PerturbFactors};
use cobev_data::dataset::Dataset;
use cobev_eval::EvalConfig;
use serde::Serialize;

use crate::error::{PipelineError, Result};
use crate::evaluation::inference::{run_inference, InferOptions, Predictor};
use crate::evaluation::protocol::{evaluate, headline_table};

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Condition {
    pub name: String,
    pub factors: PerturbFactors,
}

/// The conditions of a sweep. No factor selected: the paper's six rows (clean, focal, roll,
/// pitch, roll+pitch, all three). Otherwise clean plus every non-empty combination of the
/// selected factors (e.g. `--roll --pitch`: clean, roll, pitch, roll+pitch).
pub fn conditions(focal: bool, roll: bool, pitch: bool) -> Vec<Condition> {
    if !(focal || roll || pitch) {
        return PerturbFactors::ROBUSTNESS_CONDITIONS
            .iter()
            .map(|(n, f)| Condition {
                name: n.to_string(),
                factors: *f,
            })
            .collect();
    }
    let mut out = vec![Condition {
        name: "clean".into(),
        factors: PerturbFactors::CLEAN,
    }];
    let selected: Vec<(&str, usize)> = [("focal", focal), ("roll", roll), ("pitch", pitch)]
        .iter()
        .enumerate()
        .filter(|(_, (_, on))| *on)
        .map(|(i, (n, _))| (*n, i))
        .collect();
    // Subsets by size, then in factor order: singles, pairs, the triple.
    let mut subsets: Vec<Vec<(&str, usize)>> = (1u32..(1 << selected.len()))
        .map(|mask| {
            selected
                .iter()
                .enumerate()
                .filter(|(j, _)| mask & (1 << j) != 0)
                .map(|(_, s)| *s)
                .collect()
        })
        .collect();
    subsets.sort_by_key(|s| (s.len(), s.iter().map(|x| x.1).collect::<Vec<_>>()));
    for s in subsets {
        let mut f = PerturbFactors::CLEAN;
        for (n, _) in &s {
            match *n {
                "focal" => f.focal = true,
                "roll" => f.roll = true,
                _ => f.pitch = true,
            }
        }
        let name = if s.len() == 3 {
            "all".to_string()
        } else {
            s.iter().map(|x| x.0).collect::<Vec<_>>().join("+")
        };
        out.push(Condition { name, factors: f });
    }
    out
}

/// Options of [`sweep`].
#[derive(Debug, Clone)]
pub struct SweepOptions {
    pub conditions: Vec<Condition>,
    /// Independent draws per disturbed condition; the table reports their mean (and standard
    /// deviation). The clean row needs one run.
    pub trials: usize,
    /// Trial t draws with seed `seed + t`.
    pub seed: u64,
    /// σ values and warp; `prob` and `factors` are set per condition (every frame perturbed).
    pub noise: PerturbConfig,
    /// Base inference options (limit, progress, prefetch); perturbation and seed are set here.
    pub infer: InferOptions,
}

impl Default for SweepOptions {
    fn default() -> Self {
        SweepOptions {
            conditions: conditions(false, false, false),
            trials: 1,
            seed: 0,
            noise: PerturbConfig::default(),
            infer: InferOptions::default(),
        }
    }
}

/// The result of one condition: headline AP `[class][difficulty]` per trial, their mean and
/// standard deviation, and the drop from the clean row (clean − this, in AP points).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConditionResult {
    pub name: String,
    pub factors: PerturbFactors,
    pub trials: Vec<Vec<Vec<f64>>>,
    pub mean: Vec<Vec<f64>>,
    pub std: Vec<Vec<f64>>,
    pub drop: Vec<Vec<f64>>,
    /// Mean of `mean` over all cells, and of `drop`.
    pub mean_ap: f64,
    pub mean_drop: f64,
}

/// The whole table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepResult {
    pub protocol: String,
    pub headline: String,
    pub classes: Vec<String>,
    pub difficulties: Vec<String>,
    pub seed: u64,
    pub trials: usize,
    pub noise: PerturbConfig,
    pub num_frames: usize,
    pub rows: Vec<ConditionResult>,
}

fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = if xs.len() > 1 {
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, v.sqrt())
}

fn cell_mean(t: &[Vec<f64>]) -> f64 {
    let cells: Vec<f64> = t
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    if cells.is_empty() {
        f64::NAN
    } else {
        cells.iter().sum::<f64>() / cells.len() as f64
    }
}

/// Runs the sweep: one inference + evaluation per (condition, trial).
pub fn sweep<P: Predictor>(
    ds: &Arc<Dataset>,
    predictor: &P,
    eval: &EvalConfig,
    opts: &SweepOptions,
) -> Result<SweepResult> {
    if opts.trials == 0 || opts.trials > 1000 {
        return Err(PipelineError::invalid(format!(
            "`trials` = {}: expected 1 to 1000",
            opts.trials
        )));
    }
    if opts.conditions.is_empty() {
        return Err(PipelineError::invalid("no conditions to evaluate"));
    }
    opts.noise
        .validate()
        .map_err(|e| PipelineError::invalid(format!("perturbation noise: {e}")))?;
    let mut rows: Vec<ConditionResult> = Vec::new();
    let mut num_frames = 0;
    for c in &opts.conditions {
        let clean = c.factors == PerturbFactors::CLEAN;
        let n_trials = if clean { 1 } else { opts.trials };
        let mut trials = Vec::new();
        for t in 0..n_trials {
            let seed = opts.seed.wrapping_add(t as u64);
            let infer = InferOptions {
                perturbation: (!clean).then_some(PerturbConfig {
                    prob: 1.0,
                    factors: c.factors,
                    ..opts.noise
                }),
                seed,
                ..opts.infer.clone()
            };
            tracing::info!(
                "robustness: condition {} trial {}/{n_trials} (seed {seed})",
                c.name,
                t + 1
            );
            let out = run_inference(ds, predictor, &infer)?;
            num_frames = out.frames.len();
            let r = evaluate(&out.frames, eval)?;
            trials.push(headline_table(&r));
        }
        let (nc, nd) = (trials[0].len(), trials[0].first().map_or(0, Vec::len));
        let mut mean = vec![vec![0.0; nd]; nc];
        let mut std = vec![vec![0.0; nd]; nc];
        for ci in 0..nc {
            for di in 0..nd {
                let xs: Vec<f64> = trials.iter().map(|t| t[ci][di]).collect();
                (mean[ci][di], std[ci][di]) = mean_std(&xs);
            }
        }
        rows.push(ConditionResult {
            name: c.name.clone(),
            factors: c.factors,
            mean_ap: cell_mean(&mean),
            trials,
            mean,
            std,
            drop: Vec::new(),
            mean_drop: f64::NAN,
        });
    }
    // Drops relative to the clean row (if the sweep has one).
    if let Some(clean) = rows
        .iter()
        .find(|r| r.factors == PerturbFactors::CLEAN)
        .map(|r| r.mean.clone())
    {
        for r in &mut rows {
            r.drop = clean
                .iter()
                .zip(&r.mean)
                .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x - y).collect())
                .collect();
            r.mean_drop = cell_mean(&r.drop);
        }
    }
    let h = &eval.headline;
    Ok(SweepResult {
        protocol: eval.protocol.name().to_string(),
        headline: format!(
            "{} {} AP|{}",
            h.setting,
            h.metric.name(),
            h.ap_metric.name()
        ),
        classes: eval.classes.clone(),
        difficulties: eval.difficulties.iter().map(|d| d.name.clone()).collect(),
        seed: opts.seed,
        trials: opts.trials,
        noise: opts.noise,
        num_frames,
        rows,
    })
}

impl SweepResult {
    /// The table as the paper lays it out: one row per condition, `E/M/H` per class, then the
    /// mean over cells and the mean drop from the clean row.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "robustness · {} · {} · {} frames · {} trial(s) per disturbed row, seed {} · \
             focal σ {}, roll σ {}°, pitch σ {}°",
            self.protocol,
            self.headline,
            self.num_frames,
            self.trials,
            self.seed,
            self.noise.focal_std,
            self.noise.roll_std_deg,
            self.noise.pitch_std_deg
        );
        let diffs: Vec<String> = self
            .difficulties
            .iter()
            .map(|d| {
                d.chars()
                    .next()
                    .unwrap_or('?')
                    .to_ascii_uppercase()
                    .to_string()
            })
            .collect();
        let cell_w = 6 * self.difficulties.len() + self.difficulties.len().saturating_sub(1);
        let _ = write!(s, "{:<12}", "condition");
        for c in &self.classes {
            let head = format!("{c} {}", diffs.join("/"));
            let _ = write!(s, " | {head:<cell_w$}");
        }
        let _ = writeln!(s, " | {:>6} | {:>6}", "mean", "drop");
        for r in &self.rows {
            let _ = write!(s, "{:<12}", r.name);
            for row in &r.mean {
                let cells: Vec<String> = row.iter().map(|v| format!("{v:6.2}")).collect();
                let _ = write!(s, " | {:<cell_w$}", cells.join("/"));
            }
            let drop = if r.mean_drop.is_finite() {
                format!("{:+6.2}", -r.mean_drop)
            } else {
                "     -".into()
            };
            let _ = writeln!(s, " | {:6.2} | {drop}", r.mean_ap);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{open, write_dair, Oracle};

    fn names(c: &[Condition]) -> Vec<&str> {
        c.iter().map(|c| c.name.as_str()).collect()
    }

    #[test]
    fn conditions_follow_the_flags() {
        assert_eq!(
            names(&conditions(false, false, false)),
            ["clean", "focal", "roll", "pitch", "roll+pitch", "all"]
        );
        assert_eq!(
            names(&conditions(false, true, true)),
            ["clean", "roll", "pitch", "roll+pitch"]
        );
        assert_eq!(names(&conditions(true, false, false)), ["clean", "focal"]);
        let all = conditions(true, true, true);
        assert_eq!(
            names(&all),
            [
                "clean",
                "focal",
                "roll",
                "pitch",
                "focal+roll",
                "focal+pitch",
                "roll+pitch",
                "all"
            ]
        );
        assert_eq!(all[7].factors, PerturbFactors::ALL);
        assert_eq!(
            all[5].factors,
            PerturbFactors {
                focal: true,
                roll: false,
                pitch: true
            }
        );
    }

    fn run(root: &std::path::Path, blind: bool, seed: u64, trials: usize) -> SweepResult {
        let ds = open(root, "val");
        let opts = SweepOptions {
            conditions: conditions(false, false, false),
            trials,
            seed,
            infer: InferOptions {
                progress: false,
                ..Default::default()
            },
            ..Default::default()
        };
        sweep(
            &ds,
            &Oracle::new(root, blind),
            &EvalConfig::dair_v2x_i(),
            &opts,
        )
        .unwrap()
    }

    #[test]
    fn a_calibration_aware_oracle_loses_nothing() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 16).unwrap();
        let r = run(dir.path(), false, 0, 1);
        assert_eq!(r.rows.len(), 6);
        for row in &r.rows {
            assert_eq!(row.mean[0], vec![100.0; 3], "{}", row.name);
            assert!(row.mean_drop == 0.0, "{}: {}", row.name, row.mean_drop);
        }
    }

    #[test]
    fn a_calibration_blind_oracle_drops_in_every_disturbed_row_reproducibly() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 16).unwrap();
        let r = run(dir.path(), true, 7, 2);
        assert_eq!(r.rows[0].name, "clean");
        assert_eq!(r.rows[0].mean[0], vec![100.0; 3]);
        assert_eq!(r.rows[0].trials.len(), 1);
        for row in &r.rows[1..] {
            assert_eq!(row.trials.len(), 2, "{}", row.name);
            // Car never gains (Pedestrian and Cyclist have no GT: 0 AP in every row). A roll
            // of σ 1.67° moves these near boxes by a few decimetres, not enough to break the
            // loose overlaps; focal and pitch errors move them in depth and height.
            assert!(
                row.drop[0].iter().all(|&d| d >= 0.0),
                "{}: {:?}",
                row.name,
                row.drop
            );
            if row.factors.focal || row.factors.pitch {
                assert!(
                    row.drop[0].iter().all(|&d| d > 0.0),
                    "{}: {:?}",
                    row.name,
                    row.drop
                );
            }
        }
        let text = r.table();
        assert!(
            text.contains("roll+pitch") && text.contains("Car E/M/H"),
            "{text}"
        );
        assert_eq!(run(dir.path(), true, 7, 2), r);
        assert_ne!(run(dir.path(), true, 8, 2).rows[1].mean, r.rows[1].mean);
    }
}
