//! `cobev plot`: a line plot PNG from a JSON spec, for curves that span several commands' runs
//! (the paper-claims report's AP against noise magnitude, one curve per lifting mode):
//!
//! ```json
//! {"title": "…", "x_label": "…", "y_label": "…", "markers": true,
//!  "series": [{"label": "hybrid", "points": [[0.0, 24.1], [0.1, 23.0]]}]}
//! ```
//!
//! Unknown keys, an empty `series` and a point that is not an `[x, y]` pair are errors naming
//! the file (JSON has no NaN or infinity, so every point that parses is finite).

use std::path::Path;

use cobev_data::error::{parse_json_object, read_text, DataError};
use cobev_viz::plot::{LinePlot, Series};
use serde::Deserialize;

use crate::error::Result;

/// The plot file's contents.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    pub title: String,
    #[serde(default)]
    pub x_label: String,
    #[serde(default)]
    pub y_label: String,
    #[serde(default = "yes")]
    pub markers: bool,
    pub series: Vec<SeriesSpec>,
}

fn yes() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeriesSpec {
    pub label: String,
    pub points: Vec<[f64; 2]>,
}

impl PlotSpec {
    /// Reads and checks a spec file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let spec: PlotSpec = parse_json_object(&read_text(path)?, path)?;
        if spec.series.is_empty() {
            return Err(DataError::invalid(path, "`series` is empty: nothing to draw").into());
        }
        Ok(spec)
    }

    pub fn to_plot(&self) -> LinePlot {
        let mut plot = LinePlot::new(&self.title, &self.x_label, &self.y_label);
        plot.markers = self.markers;
        for s in &self.series {
            plot = plot.with_series(Series::new(
                &s.label,
                s.points.iter().map(|p| (p[0], p[1])).collect(),
            ));
        }
        plot
    }
}

/// Draws the spec at `spec` into `png` (written atomically).
pub fn plot_file(spec: &Path, png: &Path) -> Result<()> {
    PlotSpec::from_file(spec)?
        .to_plot()
        .save_png(png, 900, 560)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spec_draws_and_bad_specs_name_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let spec = dir.path().join("s.json");
        let png = dir.path().join("s.png");
        std::fs::write(
            &spec,
            r#"{"title": "t", "x_label": "sigma", "y_label": "AP",
                "series": [{"label": "hybrid", "points": [[0, 20], [0.2, 18]]},
                           {"label": "depth_only", "points": [[0, 10], [0.2, 6]]}]}"#,
        )
        .unwrap();
        plot_file(&spec, &png).unwrap();
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (900, 560));

        for (text, needle) in [
            (r#"{"title": "t", "series": []}"#, "empty"),
            (
                r#"{"title": "t", "series": [{"label": "a", "points": [[0]]}]}"#,
                "line",
            ),
            (r#"{"title": "t", "colour": 1, "series": []}"#, "colour"),
        ] {
            std::fs::write(&spec, text).unwrap();
            let err = plot_file(&spec, &png).unwrap_err().to_string();
            assert!(err.contains(needle) && err.contains("s.json"), "{err}");
        }
    }
}
