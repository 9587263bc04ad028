//! DAIR-V2X-I labels to KITTI rows, exactly as the BEVHeight/CoBEV converter
//! (`scripts/data_converter`) writes them: how DAIR ground truth is evaluated.

use nalgebra::Matrix3;

use crate::classes::ClassMap;
use crate::formats::kitti::KittiObject;
use crate::frames::{rigid_inverse, transform_point, CameraCalib, EgoBox, Mat4};

use super::*;

// ---------------------------------------------------------------------------------------------
// KITTI conversion (BEVHeight/CoBEV `scripts/data_converter`)

/// How `rotation_y` (and with it alpha) is produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RyConvention {
    /// The reference converter: ry = −π/2 − rotation ([`crate::frames::ry_bevheight_dair`]);
    /// alpha from the camera-frame heading (corner 3 → 0), remapped into [−π/2, 3π/2). The two
    /// are mutually inconsistent, exactly as in the reference files.
    #[default]
    BevHeight,
    /// ry from [`EgoBox::to_cam`] (heading in the camera's ground-aligned frame), alpha =
    /// [`crate::frames::CamBox::alpha`]: a consistent pair.
    Geometric,
    /// The label converter's pair applied to a physical heading: what `BevHeight` writes here,
    /// and what detections of the physical box convention are exported with
    /// (`cobev_model::head::decode::to_kitti`), so that their headings read like the benchmark's
    /// labels. (The converter's ry ignores the camera's yaw about the ego z axis: a label's ry
    /// differs from the geometric one by that yaw, up to 6° on the synthetic cameras, and
    /// detections must share the quirk to overlap their labels.)
    LabelConverter,
}

/// Options of [`objects_to_kitti`].
#[derive(Debug, Clone, PartialEq)]
pub struct KittiConversion {
    /// Class merge; default preset `dair-kitti`.
    pub class_map: ClassMap,
    pub ry: RyConvention,
    /// Keep types the map does not cover, written `title()`-cased as the reference does
    /// (`TrafficCone` → `Trafficcone`). KITTI evaluators ignore such classes.
    pub keep_unmapped: bool,
}

impl Default for KittiConversion {
    fn default() -> Self {
        KittiConversion {
            class_map: ClassMap::preset("dair-kitti").expect("built-in preset"),
            ry: RyConvention::BevHeight,
            keep_unmapped: true,
        }
    }
}

/// Python's `str.title()` for ASCII: upper-case the first letter of each run of letters,
/// lower-case the rest.
pub fn title_case(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut prev_alpha = false;
    for c in s.chars() {
        if c.is_alphabetic() {
            if prev_alpha {
                out.extend(c.to_lowercase());
            } else {
                out.extend(c.to_uppercase());
            }
            prev_alpha = true;
        } else {
            out.push(c);
            prev_alpha = false;
        }
    }
    out
}

/// The reference's `normalize_angle`: `arctan(tan a)`, plus π where cos a < 0, i.e. a mapped into
/// [−π/2, 3π/2).
pub fn normalize_angle_bevheight(a: f64) -> f64 {
    let t = a.tan().atan();
    if a.cos() < 0.0 {
        t + std::f64::consts::PI
    } else {
        t
    }
}

/// The reference converter's alpha: camera yaw of the heading vector (corner 3 → corner 0 of
/// the box mapped to the camera) minus the viewing angle of the bottom centre, wrapped to
/// (−π, π], then [`normalize_angle_bevheight`].
pub fn alpha_bevheight(b: &EgoBox, ego2cam: &Mat4) -> f64 {
    use std::f64::consts::PI;
    let c = b.corners();
    let (c0, c3) = (
        transform_point(ego2cam, &c[0]),
        transform_point(ego2cam, &c[3]),
    );
    let (dx, dz) = (c0.x - c3.x, c0.z - c3.z);
    let yaw = (-dz).atan2(dx);
    let bc = transform_point(ego2cam, &b.bottom_center());
    let mut alpha = yaw - bc.x.atan2(bc.z);
    if alpha > PI {
        alpha -= 2.0 * PI;
    }
    if alpha <= -PI {
        alpha += 2.0 * PI;
    }
    normalize_angle_bevheight(alpha)
}

/// Converts DAIR objects to KITTI label rows as BEVHeight/CoBEV's converter does: class merge,
/// bottom centre in camera coordinates, dims h w l, truncated = the integer state, occluded =
/// the occluded state, the 2D box unchanged, ry and alpha per [`RyConvention`]; rows with
/// w ≤ 0 are dropped (the reference keeps a line only if its field 9 is > 0).
pub fn objects_to_kitti(
    objs: &[DairObject],
    ego2cam: &Mat4,
    conv: &KittiConversion,
) -> Vec<KittiObject> {
    // `EgoBox::to_cam` reads only cam→ego; K and the image size play no part.
    let calib = CameraCalib {
        k: Matrix3::identity(),
        cam2ego: rigid_inverse(ego2cam),
        image_size: (0, 0),
    };
    let mut out = Vec::with_capacity(objs.len());
    for o in objs {
        let kind = match conv.class_map.get(&o.kind) {
            Some(k) => k.to_string(),
            None if conv.keep_unmapped => title_case(&o.kind),
            None => continue,
        };
        if o.w <= 0.0 {
            continue;
        }
        let b = o.ego_box();
        let bottom = transform_point(ego2cam, &b.bottom_center());
        let (alpha, ry) = match conv.ry {
            RyConvention::BevHeight | RyConvention::LabelConverter => (
                alpha_bevheight(&b, ego2cam),
                crate::frames::ry_bevheight_dair(o.rotation),
            ),
            RyConvention::Geometric => {
                let cb = b.to_cam(&calib);
                (cb.alpha(), cb.ry)
            }
        };
        out.push(KittiObject {
            kind,
            truncated: o.truncated_state as f64,
            occluded: o.occluded_state,
            alpha,
            bbox: o.bbox,
            h: o.h,
            w: o.w,
            l: o.l,
            location: [bottom.x, bottom.y, bottom.z],
            rotation_y: ry,
            score: None,
        });
    }
    out
}
