//! Labels computed from the render, in DAIR-V2X-I's terms.
//!
//! * **Occlusion**: `f = 1 − visible / projected`, with `projected` the pixels whose centre ray
//!   hits the object ignoring all others and `visible` those it wins in the depth test.
//!   `occluded_state` = 0 if f ≤ [`OCCLUSION_NONE_MAX`], 1 if f ≤ [`OCCLUSION_PARTIAL_MAX`],
//!   else 2 (DAIR: 0 none, 1 up to 50 %, 2 50–100 %).
//! * **Truncation**: from [`cobev_data::frames::image_extent`] of the label box: the fraction of
//!   its projected extent outside the image. `truncated_state` = 0 if that is 0; otherwise 1
//!   ("lateral") when the extent is cut more by the left/right borders than by the top/bottom
//!   ones, else 2 ("longitudinal"), following DAIR's 横向/纵向 wording.
//! * **2D box**: the label box's projected extent clipped to the image (`ImageExtent::clipped`).
//! * **alpha**: [`cobev_data::frames::CamBox::alpha`] of the box in the camera's ground-aligned
//!   frame.
//! * Objects with fewer than `min_visible_pixels` visible pixels (in particular fully hidden
//!   or off-image ones) are not labelled.
//!
//! Each label also carries the exact values in extra keys of the label JSON (`synth_object_id`,
//! `synth_occlusion`, `synth_truncation`, `synth_projected_pixels`, `synth_visible_pixels`); DAIR
//! readers keep unknown keys, so the files stay in the native layout.

use cobev_data::formats::dair::DairObject;
use cobev_data::frames::{image_extent, CameraCalib, ImageExtent};
use serde_json::Value;

use crate::render::Rendered;
use crate::scene::Scene;

/// Occluded fractions up to this count as not occluded (`occluded_state` 0): a few pixels of
/// overlap at a silhouette edge are not what an annotator would call occlusion.
pub const OCCLUSION_NONE_MAX: f64 = 0.05;
/// Occluded fractions up to this are `occluded_state` 1; above, 2.
pub const OCCLUSION_PARTIAL_MAX: f64 = 0.5;

pub fn occluded_state(fraction: f64) -> i32 {
    if fraction <= OCCLUSION_NONE_MAX {
        0
    } else if fraction <= OCCLUSION_PARTIAL_MAX {
        1
    } else {
        2
    }
}

pub fn truncated_state(e: &ImageExtent) -> i32 {
    if e.truncation <= 0.0 {
        return 0;
    }
    let (f, c) = (e.full, e.clipped);
    let cut = |full: f64, clipped: f64| {
        if full > 0.0 {
            1.0 - clipped / full
        } else {
            1.0
        }
    };
    let lateral = cut(f[2] - f[0], c[2] - c[0]);
    let longitudinal = cut(f[3] - f[1], c[3] - c[1]);
    if lateral >= longitudinal {
        1
    } else {
        2
    }
}

/// A label with the exact numbers behind its states.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthLabel {
    /// Index of the object in the frame's scene.
    pub object: usize,
    pub dair: DairObject,
    pub occlusion: f64,
    pub truncation: f64,
    pub projected_pixels: u32,
    pub visible_pixels: u32,
}

/// Labels of every sufficiently visible object of a rendered frame.
pub fn label_frame(
    scene: &Scene,
    calib: &CameraCalib,
    rendered: &Rendered,
    min_visible_pixels: u32,
) -> Vec<SynthLabel> {
    let e2c = calib.ego2cam();
    let mut out = Vec::new();
    for (i, obj) in scene.objects.iter().enumerate() {
        let visible = rendered.visible_pixels[i];
        if visible < min_visible_pixels.max(1) {
            continue;
        }
        let corners = obj
            .ebox
            .corners()
            .map(|c| cobev_data::frames::transform_point(&e2c, &c));
        let Some(ext) = image_extent(&calib.k, &corners, calib.image_size) else {
            continue;
        };
        let occlusion = rendered.occlusion(i);
        let cam = obj.ebox.to_cam(calib);
        let mut d =
            DairObject::from_ego_box(obj.class.dair_name(), &obj.ebox, ext.clipped, cam.alpha());
        d.occluded_state = occluded_state(occlusion);
        d.truncated_state = truncated_state(&ext);
        let extra = [
            ("synth_object_id", Value::from(i as u64)),
            ("synth_occlusion", Value::from(occlusion)),
            ("synth_truncation", Value::from(ext.truncation)),
            (
                "synth_projected_pixels",
                Value::from(rendered.projected_pixels[i]),
            ),
            ("synth_visible_pixels", Value::from(visible)),
        ];
        for (k, v) in extra {
            d.extra.insert(k.to_string(), v);
        }
        out.push(SynthLabel {
            object: i,
            dair: d,
            occlusion,
            truncation: ext.truncation,
            projected_pixels: rendered.projected_pixels[i],
            visible_pixels: visible,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_thresholds() {
        assert_eq!(occluded_state(0.0), 0);
        assert_eq!(occluded_state(0.05), 0);
        assert_eq!(occluded_state(0.3), 1);
        assert_eq!(occluded_state(0.5), 1);
        assert_eq!(occluded_state(0.51), 2);
        let e = |full: [f64; 4], clipped: [f64; 4], truncation: f64| ImageExtent {
            full,
            clipped,
            truncation,
            near_clipped: false,
        };
        assert_eq!(
            truncated_state(&e([0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0], 0.0)),
            0
        );
        assert_eq!(
            truncated_state(&e([-5.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 10.0], 0.33)),
            1
        );
        assert_eq!(
            truncated_state(&e([0.0, 2.0, 10.0, 30.0], [0.0, 2.0, 10.0, 20.0], 0.35)),
            2
        );
    }
}
