//! Detection pictures a person can read: the predictions above a display threshold drawn
//! over the ground truth, and the ground truth the detector cannot see (outside its BEV grid)
//! marked as out of range rather than left looking like a miss.

use cobev_data::formats::kitti::KittiObject;
use cobev_data::sample::Sample;
use cobev_model::config::GridConfig;
use cobev_viz::{BoxKind, FrameBox};

/// Whether an ego-frame point lies inside the grid's x and y bounds (where the detector
/// lifts and detects).
pub fn in_grid(grid: &GridConfig, x: f64, y: f64) -> bool {
    x >= grid.x_bound[0] && x < grid.x_bound[1] && y >= grid.y_bound[0] && y < grid.y_bound[1]
}

/// The boxes of one frame's picture: the sample's ground truth (out of range where its centre
/// is outside `grid`) and the predictions scoring at least `min_score`, with their scores.
pub fn detection_boxes(
    s: &Sample,
    preds: &[KittiObject],
    grid: &GridConfig,
    min_score: f64,
) -> Vec<FrameBox> {
    let mut boxes = cobev_viz::sample_boxes(s);
    for b in &mut boxes {
        if let Some(e) = b.ebox {
            if !in_grid(grid, e.center.x, e.center.y) {
                b.kind = BoxKind::OutOfRange;
            }
        }
    }
    for o in preds {
        if o.score.is_some_and(|v| v >= min_score) {
            if let Some(cb) = o.cam_box() {
                boxes.push(FrameBox {
                    ebox: Some(cb.to_ego(&s.calib)),
                    bbox: Some(o.bbox),
                    class: o.kind.clone(),
                    kind: BoxKind::Prediction,
                    score: o.score,
                });
            }
        }
    }
    boxes
}

/// The overlay + BEV panel of one frame (`detection_boxes` drawn by `cobev_viz::inspect_panel`).
pub fn detection_panel(
    s: &Sample,
    preds: &[KittiObject],
    grid: &GridConfig,
    min_score: f64,
) -> cobev_viz::RgbImage {
    let boxes = detection_boxes(s, preds, grid, min_score);
    let shown = boxes
        .iter()
        .filter(|b| b.kind == BoxKind::Prediction)
        .count();
    let title = format!(
        "{}: GT (pale; grey = outside the detector's grid) and {shown} detections scoring ≥ {min_score:.2}",
        s.id
    );
    cobev_viz::inspect_panel(&s.image, &s.calib, &boxes, &[], &title)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{open, write_dair};

    #[test]
    fn threshold_and_out_of_range_marking() {
        let dir = tempfile::tempdir().unwrap();
        write_dair(dir.path(), 4).unwrap();
        let ds = open(dir.path(), "val");
        let s = ds.load(0).unwrap();
        assert!(!s.objects.is_empty());
        // A grid that ends before the fixture's cars (11–17.5 m ahead) sees none of them.
        let short = GridConfig {
            x_bound: [0.0, 5.0, 1.0],
            ..Default::default()
        };
        let all = GridConfig::default();
        let kinds = |g: &GridConfig| -> Vec<BoxKind> {
            detection_boxes(&s, &[], g, 0.3)
                .iter()
                .filter(|b| b.ebox.is_some())
                .map(|b| b.kind)
                .collect()
        };
        assert!(kinds(&short).iter().all(|k| *k == BoxKind::OutOfRange));
        assert!(kinds(&all).iter().all(|k| *k == BoxKind::GroundTruth));
        // Predictions: two GT boxes with scores 0.2 and 0.5; only the second is drawn at 0.3.
        let mut preds: Vec<KittiObject> = s
            .objects
            .iter()
            .filter_map(|o| o.ego_box)
            .take(2)
            .map(|e| {
                let cb = e.to_cam(&s.calib);
                KittiObject {
                    kind: "Car".into(),
                    truncated: 0.0,
                    occluded: 0,
                    alpha: 0.0,
                    bbox: [0.0, 0.0, 10.0, 10.0],
                    h: cb.h,
                    w: cb.w,
                    l: cb.l,
                    location: [cb.bottom.x, cb.bottom.y, cb.bottom.z],
                    rotation_y: cb.ry,
                    score: None,
                }
            })
            .collect();
        preds[0].score = Some(0.2);
        preds[1].score = Some(0.5);
        let b = detection_boxes(&s, &preds, &all, 0.3);
        let shown: Vec<Option<f64>> = b
            .iter()
            .filter(|x| x.kind == BoxKind::Prediction)
            .map(|x| x.score)
            .collect();
        assert_eq!(shown, [Some(0.5)]);
        let png = detection_panel(&s, &preds, &all, 0.3);
        assert!(png.width() > s.image.width());
    }
}
