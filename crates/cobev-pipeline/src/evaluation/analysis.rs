//! The paper's range-wise and camera-height-wise analyses (Figs. depth-ap and height-ap) for
//! one or several models: each model's predictions are binned with
//! `cobev_eval::binned::analyze`, and the models are drawn on one figure (e.g. depth-only vs
//! height-only vs hybrid lifting), with the GT count per bin — or, for the height analysis,
//! the number of training frames per camera-height bin — as bars.

use std::path::{Path, PathBuf};

use cobev_data::dataset::{Dataset, Source};
use cobev_eval::binned::{analyze, ApSelect, BinBy, BinSpec, BinnedResult};
use cobev_eval::{EvalConfig, FrameLabels};
use cobev_viz::{LinePlot, Series};
use serde_json::json;

use crate::error::{PipelineError, Result};

/// One model's binned result, with the label it gets in the figure.
#[derive(Debug, Clone)]
pub struct AnalysisRun {
    pub label: String,
    pub result: BinnedResult,
}

/// The camera height (|d|/‖n‖ of the ground plane) of every frame of a split, from the
/// calibration files alone (no image is decoded).
pub fn camera_heights(ds: &Dataset) -> Result<Vec<f64>> {
    ds.ids()
        .iter()
        .map(|id| {
            let calib = match ds.source() {
                Source::Dair(d) => d.calib_with_image_size(id, (1, 1))?,
                Source::Rope3d(d) => d.calib_with_image_size(id, (1, 1))?,
                Source::Kitti(d) => d.calib_with_image_size(id, (1, 1))?,
            };
            Ok(calib.height())
        })
        .collect()
}

/// Bins one model's evaluated frames. For a height analysis, `reference_heights` (the camera
/// heights of the training frames) become the per-bin frequency, as in the paper's figure.
pub fn analyze_run(
    label: &str,
    frames: &[FrameLabels],
    cfg: &EvalConfig,
    spec: &BinSpec,
    reference_heights: Option<&[f64]>,
) -> Result<AnalysisRun> {
    let mut result = analyze(frames, cfg, spec)?;
    if let (BinBy::Height, Some(h)) = (spec.by, reference_heights) {
        result.set_frequency(h);
    }
    Ok(AnalysisRun {
        label: label.to_string(),
        result,
    })
}

/// The figure of several runs: one curve per (run, class), the bars of the first run.
pub fn comparison_plot(runs: &[AnalysisRun], classes: &[String], sel: &ApSelect) -> LinePlot {
    let Some(first) = runs.first() else {
        return LinePlot::new("no runs", "", "AP (%)");
    };
    let mut p = first.result.plot(sel);
    if runs.len() == 1 && classes.len() == first.result.classes.len() {
        return p;
    }
    p.series.clear();
    for r in runs {
        for c in classes {
            let label = if classes.len() == 1 {
                r.label.clone()
            } else {
                format!("{} {c}", r.label)
            };
            p.series.push(Series::new(label, r.result.series(c, sel)));
        }
    }
    if classes.len() == 1 {
        p.title = format!("{} — {}", p.title, classes[0]);
    }
    p
}

/// Writes `<stem>.json` (every run's `cobev_eval` binned JSON under its label), `<stem>.txt`
/// (the tables) and `<stem>.png` (the comparison figure) under `dir`.
pub fn write_analysis(
    runs: &[AnalysisRun],
    classes: &[String],
    sel: &ApSelect,
    dir: &Path,
    stem: &str,
) -> Result<(PathBuf, PathBuf)> {
    if runs.is_empty() {
        return Err(PipelineError::invalid("no analysis runs to write"));
    }
    let json_path = dir.join(format!("{stem}.json"));
    let png_path = dir.join(format!("{stem}.png"));
    let doc = json!({
        "runs": runs
            .iter()
            .map(|r| json!({"label": r.label, "analysis": r.result.to_json(sel)}))
            .collect::<Vec<_>>(),
    });
    let text = serde_json::to_string_pretty(&doc).expect("json serialises");
    cobev_data::error::write_atomic(&json_path, text.as_bytes())?;
    let mut tables = String::new();
    for r in runs {
        tables.push_str(&format!("== {} ==\n{}\n", r.label, r.result.table(sel)));
    }
    cobev_data::error::write_atomic(dir.join(format!("{stem}.txt")), tables.as_bytes())?;
    comparison_plot(runs, classes, sel).save_png(&png_path, 1200, 700)?;
    Ok((json_path, png_path))
}

/// Writes an error analysis under `dir`: `errors.json`, `errors.txt` and `errors-<class>.png`
/// (AP per range bin, one curve per oracle); returns the paths written.
pub fn write_error_analysis(
    report: &cobev_eval::error_analysis::ErrorReport,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| cobev_data::DataError::io(dir, e))?;
    let json_path = dir.join("errors.json");
    let text = serde_json::to_string_pretty(&report.to_json()).expect("json serialises");
    cobev_data::error::write_atomic(&json_path, text.as_bytes())?;
    let txt = dir.join("errors.txt");
    cobev_data::error::write_atomic(&txt, report.table().as_bytes())?;
    let mut out = vec![json_path, txt];
    for (c, name) in report.classes.iter().enumerate() {
        let png = dir.join(format!("errors-{}.png", name.to_lowercase()));
        report.plot(c).save_png(&png, 1200, 700)?;
        out.push(png);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::inference::{run_inference, InferOptions};
    use crate::testutil::{open, write_dair, Oracle};
    use cobev_data::augmentation::perturb::{PerturbConfig, PerturbFactors};

    #[test]
    fn two_models_on_one_range_figure() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 16).unwrap();
        let ds = open(dir.path(), "val");
        let cfg = EvalConfig::dair_v2x_i();
        let frames = |blind: bool| {
            let opts = InferOptions {
                progress: false,
                // A calibration-blind model under perturbation stands in for a weaker model.
                perturbation: blind.then_some(PerturbConfig::robustness(PerturbFactors::FOCAL)),
                ..Default::default()
            };
            run_inference(&ds, &Oracle::new(dir.path(), blind), &opts)
                .unwrap()
                .frames
        };
        let spec = BinSpec {
            width: 5.0,
            ..BinSpec::range()
        };
        let runs = vec![
            analyze_run("exact", &frames(false), &cfg, &spec, None).unwrap(),
            analyze_run("blind", &frames(true), &cfg, &spec, None).unwrap(),
        ];
        let sel = ApSelect::headline(&cfg);
        let exact = runs[0].result.series("Car", &sel);
        assert!(exact.len() >= 2, "{exact:?}");
        // Per-bin AP|R40 of a perfect detector is capped by the bin's GT count (one curve
        // point per GT, 40 needed for 100); the blind model is never better and somewhere worse.
        let blind = runs[1].result.series("Car", &sel);
        assert_eq!(exact.len(), blind.len());
        assert!(exact
            .iter()
            .zip(&blind)
            .all(|(e, b)| e.0 == b.0 && e.1 >= b.1));
        assert!(
            exact.iter().zip(&blind).any(|(e, b)| e.1 > b.1),
            "{exact:?} {blind:?}"
        );
        let total: f64 = runs[0].result.bins.iter().map(|b| b.num_gt[0] as f64).sum();
        assert_eq!(total, 48.0);
        let classes = vec!["Car".to_string()];
        let p = comparison_plot(&runs, &classes, &sel);
        assert_eq!(
            p.series
                .iter()
                .map(|s| s.label.as_str())
                .collect::<Vec<_>>(),
            ["exact", "blind"]
        );
        let (j, png) = write_analysis(&runs, &classes, &sel, dir.path(), "range").unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(j).unwrap()).unwrap();
        assert_eq!(v["runs"][1]["label"], "blind");
        assert_eq!(v["runs"][0]["analysis"]["analysis"], "range");
        assert!(png.is_file());
    }

    #[test]
    fn height_analysis_counts_training_frames() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 8).unwrap();
        let train = open(dir.path(), "train");
        let heights = camera_heights(&train).unwrap();
        assert_eq!(heights.len(), 4);
        assert!(
            heights.iter().all(|h| (h - 6.0).abs() < 1e-9),
            "{heights:?}"
        );
        let ds = open(dir.path(), "val");
        let opts = InferOptions {
            progress: false,
            ..Default::default()
        };
        let frames = run_inference(&ds, &Oracle::new(dir.path(), false), &opts)
            .unwrap()
            .frames;
        let cfg = EvalConfig::dair_v2x_i();
        let r = analyze_run("m", &frames, &cfg, &BinSpec::height(), Some(&heights)).unwrap();
        assert_eq!(r.result.bins.len(), 1);
        assert_eq!(r.result.bins[0].frequency, Some(4));
        assert!((r.result.bins[0].centre - 6.0).abs() < 1e-9);
    }
}
