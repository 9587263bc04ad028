//! Properties of the exact rotated IoU on random boxes.

use std::f64::consts::PI;

use cobev_data::footprint::{bev_iou, intersection_area, BevBox};
use proptest::prelude::*;

fn bev_box() -> impl Strategy<Value = BevBox> {
    (
        -50.0..50.0f64,
        0.0..120.0f64,
        0.2..12.0f64,
        0.2..4.0f64,
        -7.0..7.0f64,
    )
        .prop_map(|(x, z, l, w, ry)| BevBox { x, z, l, w, ry })
}

proptest! {
    #[test]
    fn bounded_symmetric_pi_invariant(a in bev_box(), d in (-3.0..3.0f64, -3.0..3.0f64, -1.0..1.0f64), b0 in bev_box()) {
        // b near a, so that most pairs overlap.
        let b = BevBox { x: a.x + d.0, z: a.z + d.1, ry: a.ry + d.2, ..b0 };
        let (fa, fb) = (a.footprint(), b.footprint());
        let ab = bev_iou(&fa, &fb);
        prop_assert!((0.0..=1.0).contains(&ab));
        prop_assert!((ab - bev_iou(&fb, &fa)).abs() < 1e-9);
        let inter = intersection_area(&fa, &fb);
        prop_assert!(inter <= fa.area.min(fb.area) + 1e-12);
        let flipped = BevBox { ry: a.ry + PI, ..a }.footprint();
        prop_assert!((bev_iou(&flipped, &fb) - ab).abs() < 1e-9);
        prop_assert!((bev_iou(&fa, &fa) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn translation_invariant(a in bev_box(), b in bev_box(), t in (-200.0..200.0f64, -200.0..200.0f64)) {
        let shift = |v: BevBox| BevBox { x: v.x + t.0, z: v.z + t.1, ..v };
        let base = bev_iou(&a.footprint(), &b.footprint());
        let moved = bev_iou(&shift(a).footprint(), &shift(b).footprint());
        prop_assert!((base - moved).abs() < 1e-9);
    }
}
