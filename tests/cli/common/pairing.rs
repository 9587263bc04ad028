//! One-to-one pairing of two lists of KITTI detections by geometry, for tests that compare the
//! same detector run along two code paths (a bundle against its checkpoint, say).
//!
//! Sorting both lists and zipping them pairs by whatever field sorts first: two detections with
//! the same 4-decimal score are then ordered by h, w, l, and a 1e-4 difference between the two
//! paths (another SIMD width, FMA or not) swaps them, so two different objects get compared.
//! Pairing by centre distance does not depend on any field that rounding can reorder.

use cobev_data::formats::kitti::KittiObject;

/// The fields compared after pairing, in the order of `fields`.
pub const FIELDS: [&str; 8] = ["score", "h", "w", "l", "rotation_y", "x", "y", "z"];

fn fields(o: &KittiObject) -> [f64; 8] {
    let [x, y, z] = o.location;
    [
        o.score.unwrap_or(f64::NAN),
        o.h,
        o.w,
        o.l,
        o.rotation_y,
        x,
        y,
        z,
    ]
}

fn field_diff(i: usize, a: f64, b: f64) -> f64 {
    if FIELDS[i] == "rotation_y" {
        // ±π is one heading.
        cobev_data::frames::wrap_angle(a - b).abs()
    } else {
        (a - b).abs()
    }
}

fn centre_distance(a: &KittiObject, b: &KittiObject) -> f64 {
    let d: f64 = (0..3)
        .map(|k| (a.location[k] - b.location[k]).powi(2))
        .sum();
    d.sqrt()
}

/// Pairs `a` with `b` one to one: every pair (i, j) of the same class whose centres lie within
/// `tol` on each axis is a candidate; candidates are taken greedily by increasing centre
/// distance (ties broken by the sum of all field differences), each detection at most once.
/// Then the counts must be equal, every detection paired, and every field of every pair within
/// `tol` (the yaw modulo 2π). The error names the first detection or field that fails.
pub fn pair_detections(
    a: &[KittiObject],
    b: &[KittiObject],
    tol: f64,
) -> Result<Vec<(usize, usize)>, String> {
    if a.len() != b.len() {
        return Err(format!("{} detections against {}", a.len(), b.len()));
    }
    let mut cand: Vec<(f64, f64, usize, usize)> = Vec::new();
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            let near = (0..3).all(|k| (x.location[k] - y.location[k]).abs() <= tol);
            if x.kind == y.kind && near {
                let (fx, fy) = (fields(x), fields(y));
                let all: f64 = (0..8).map(|k| field_diff(k, fx[k], fy[k])).sum();
                cand.push((centre_distance(x, y), all, i, j));
            }
        }
    }
    cand.sort_by(|p, q| p.0.total_cmp(&q.0).then(p.1.total_cmp(&q.1)));
    let (mut used_a, mut used_b) = (vec![false; a.len()], vec![false; b.len()]);
    let mut pairs = Vec::with_capacity(a.len());
    for (_, _, i, j) in cand {
        if !used_a[i] && !used_b[j] {
            used_a[i] = true;
            used_b[j] = true;
            pairs.push((i, j));
        }
    }
    if let Some(i) = used_a.iter().position(|u| !u) {
        return Err(format!(
            "detection {i} ({} at {:?}, {:?}) has no partner within {tol} m",
            a[i].kind,
            a[i].location,
            fields(&a[i])
        ));
    }
    pairs.sort();
    for &(i, j) in &pairs {
        let (fx, fy) = (fields(&a[i]), fields(&b[j]));
        for k in 0..8 {
            // NaN (a missing score) never passes.
            let d = field_diff(k, fx[k], fy[k]);
            if d.is_nan() || d > tol {
                return Err(format!(
                    "{}: {fx:?} vs {fy:?} (detections {i} and {j})",
                    FIELDS[k]
                ));
            }
        }
    }
    Ok(pairs)
}
