//! The run's metrics log (`metrics.jsonl`: one JSON object per line, appended and flushed as
//! training goes) and the loss-curve PNG drawn from it.
//!
//! Lines are `{"kind": "train", "epoch", "step", "loss", "losses": {...}, "lr", "grad_norm",
//! "samples_per_s", "elapsed_s"}` per optimizer step and `{"kind": "val", "epoch", "step",
//! "metrics": {...}}` per validation. On resume the log is cut back to the checkpoint's step, so
//! it always describes exactly one trajectory.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use cobev_data::DataError;
use cobev_viz::{LinePlot, Series};
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// One optimizer step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRecord {
    pub epoch: usize,
    /// 1-based: the number of optimizer steps taken including this one.
    pub step: u64,
    pub loss: f64,
    #[serde(default)]
    pub losses: BTreeMap<String, f64>,
    pub lr: f64,
    /// The schedule's run progress at this step (`schedule` module docs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress: Option<f64>,
    pub grad_norm: f64,
    pub samples_per_s: f64,
    pub elapsed_s: f64,
}

/// One validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValRecord {
    pub epoch: usize,
    pub step: u64,
    pub metrics: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record {
    Train(TrainRecord),
    Val(ValRecord),
}

impl Record {
    pub fn step(&self) -> u64 {
        match self {
            Record::Train(r) => r.step,
            Record::Val(r) => r.step,
        }
    }
}

/// Parses a metrics log; a malformed line is an error naming the file and line.
pub fn read_log(path: &Path) -> Result<Vec<Record>> {
    let text = cobev_data::error::read_text(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let r: Record =
            serde_json::from_str(line).map_err(|e| DataError::parse(path, i + 1, e.to_string()))?;
        out.push(r);
    }
    Ok(out)
}

/// The appending writer of `metrics.jsonl`.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens the log. `keep_up_to = None` starts a new log (an existing one is replaced);
    /// `Some(step)` keeps the records of steps ≤ `step` (resume) and appends after them.
    pub fn open(path: &Path, keep_up_to: Option<u64>) -> Result<Self> {
        let kept = match keep_up_to {
            Some(step) if path.is_file() => read_log(path)?
                .into_iter()
                .filter(|r| r.step() <= step)
                .collect(),
            _ => Vec::new(),
        };
        let mut text = String::new();
        for r in &kept {
            text.push_str(&serde_json::to_string(r).expect("records serialise"));
            text.push('\n');
        }
        cobev_data::error::write_atomic(path, text.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| DataError::io(path, e))?;
        Ok(MetricsLog {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn append(&mut self, r: &Record) -> Result<()> {
        let mut line = serde_json::to_string(r).expect("records serialise");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| DataError::io(&self.path, e).into())
    }
}

/// Exponential moving average (bias-corrected, as TensorBoard's smoothing) of a series.
pub fn ema(values: &[(f64, f64)], alpha: f64) -> Vec<(f64, f64)> {
    let mut acc = 0.0;
    let mut weight = 0.0;
    values
        .iter()
        .map(|&(x, y)| {
            acc = alpha * acc + (1.0 - alpha) * y;
            weight = alpha * weight + (1.0 - alpha);
            (x, acc / weight)
        })
        .collect()
}

/// Draws the loss curve of `records` (total loss per step, its moving average, and each loss
/// component's moving average) as a PNG.
pub fn plot_loss_curve(records: &[Record], title: &str, png: &Path) -> Result<()> {
    let train: Vec<&TrainRecord> = records
        .iter()
        .filter_map(|r| match r {
            Record::Train(t) => Some(t),
            _ => None,
        })
        .collect();
    let total: Vec<(f64, f64)> = train.iter().map(|t| (t.step as f64, t.loss)).collect();
    let alpha = if total.len() > 50 { 0.9 } else { 0.6 };
    let mut plot = LinePlot::new(title, "step", "loss")
        .with_series(Series::new("loss", total.clone()))
        .with_series(Series::new("loss (smoothed)", ema(&total, alpha)));
    plot.markers = total.len() <= 60;
    let mut names: Vec<&String> = train.iter().flat_map(|t| t.losses.keys()).collect();
    names.sort();
    names.dedup();
    if names.len() > 1 {
        for n in names {
            let pts: Vec<(f64, f64)> = train
                .iter()
                .filter_map(|t| t.losses.get(n).map(|v| (t.step as f64, *v)))
                .collect();
            plot = plot.with_series(Series::new(format!("{n} (smoothed)"), ema(&pts, alpha)));
        }
    }
    plot.save_png(png, 900, 520)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(step: u64, loss: f64) -> Record {
        let mut losses = BTreeMap::new();
        losses.insert("heatmap".to_string(), loss * 0.7);
        losses.insert("bbox".to_string(), loss * 0.3);
        Record::Train(TrainRecord {
            epoch: 0,
            step,
            loss,
            losses,
            lr: 1e-3,
            progress: None,
            grad_norm: 1.0,
            samples_per_s: 2.0,
            elapsed_s: step as f64,
        })
    }

    #[test]
    fn log_round_trips_and_resume_cuts_back() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let mut log = MetricsLog::open(&p, None).unwrap();
        for s in 1..=5 {
            log.append(&rec(s, 1.0 / s as f64)).unwrap();
        }
        log.append(&Record::Val(ValRecord {
            epoch: 0,
            step: 5,
            metrics: serde_json::json!({"ap": 12.5}),
        }))
        .unwrap();
        drop(log);
        let all = read_log(&p).unwrap();
        assert_eq!(all.len(), 6);
        assert_eq!(all[2], rec(3, 1.0 / 3.0));
        let mut log = MetricsLog::open(&p, Some(3)).unwrap();
        log.append(&rec(4, 9.0)).unwrap();
        drop(log);
        let cut = read_log(&p).unwrap();
        assert_eq!(cut.len(), 4);
        assert_eq!(cut[3], rec(4, 9.0));
        // A fresh start replaces the log.
        drop(MetricsLog::open(&p, None).unwrap());
        assert!(read_log(&p).unwrap().is_empty());
    }

    #[test]
    fn malformed_line_names_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.jsonl");
        std::fs::write(
            &p,
            format!(
                "{}\nnot json\n",
                serde_json::to_string(&rec(1, 1.0)).unwrap()
            ),
        )
        .unwrap();
        let e = read_log(&p).unwrap_err().to_string();
        assert!(e.contains("m.jsonl:2"), "{e}");
    }

    #[test]
    fn ema_is_bias_corrected() {
        let s = ema(&[(0.0, 4.0), (1.0, 4.0), (2.0, 4.0)], 0.9);
        assert!(s.iter().all(|p| (p.1 - 4.0).abs() < 1e-12));
        let s = ema(&[(0.0, 0.0), (1.0, 10.0)], 0.5);
        assert!((s[1].1 - 10.0 * 0.5 / 0.75).abs() < 1e-12);
    }

    #[test]
    fn loss_curve_png_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("loss.png");
        let recs: Vec<Record> = (1..=30).map(|s| rec(s, 2.0 / s as f64)).collect();
        plot_loss_curve(&recs, "test", &p).unwrap();
        let img = image_dims(&p);
        assert_eq!(img, (900, 520));
    }

    fn image_dims(p: &Path) -> (u32, u32) {
        let bytes = std::fs::read(p).unwrap();
        // PNG IHDR: width and height big-endian at bytes 16..24.
        assert_eq!(&bytes[1..4], b"PNG");
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        (w, h)
    }
}
