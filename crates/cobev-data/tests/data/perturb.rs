//! Camera perturbation: the perturbed calibration and the warped image agree (coordinates and
//! actual pixels), the reference's PIL-style warp does what it documents, sampling is seeded and
//! has the paper's statistics, configs are validated.

use cobev_data::augmentation::params::{aug_rng, RngStream};
use cobev_data::augmentation::perturb::{
    CameraPerturbation, PerturbConfig, PerturbFactors, WarpMethod,
};
use cobev_data::augmentation::warp::apply_homography;
use cobev_data::frames::{rigid, transform_point, CameraCalib, Vec3};
use image::RgbImage;
use nalgebra::Vector2;

/// The synthetic DAIR-like camera of the geometry fixtures (6.5 m high, pitched 12.5° down,
/// yaw 2°, roll 0.8°; `fixtures/geometry/dair_like/meta.json`), optionally at a reduced
/// resolution (K scaled about the pixel-centre origin).
fn dair_like(scale: f64) -> CameraCalib {
    let mut c = CameraCalib::dair_like();
    for j in 0..3 {
        c.k[(0, j)] *= scale;
        c.k[(1, j)] *= scale;
    }
    c.image_size = ((1920.0 * scale) as u32, (1080.0 * scale) as u32);
    c
}

/// Ego points on and above the ground over the field of view.
fn scene_points() -> Vec<Vec3> {
    let mut out = Vec::new();
    for (i, x) in [14.0, 22.0, 35.0, 55.0, 90.0].iter().enumerate() {
        for j in -4..=4 {
            let y = j as f64 * 0.09 * x + 0.3 * i as f64;
            for z in [0.0, 1.7] {
                out.push(Vec3::new(*x, y, z));
            }
        }
    }
    out
}

/// Points whose projection lies `margin` px inside the image.
fn projected_in_view(calib: &CameraCalib, pts: &[Vec3], margin: f64) -> Vec<(Vec3, Vector2<f64>)> {
    let (w, h) = (calib.image_size.0 as f64, calib.image_size.1 as f64);
    pts.iter()
        .filter_map(|p| calib.project_ego(p).map(|q| (*p, q)))
        .filter(|(_, q)| q.x > margin && q.x < w - margin && q.y > margin && q.y < h - margin)
        .collect()
}

fn render_dots(w: u32, h: u32, dots: &[Vector2<f64>], sigma: f64) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    let rad = (4.0 * sigma).ceil() as i64;
    for d in dots {
        let (cx, cy) = (d.x.round() as i64, d.y.round() as i64);
        for y in (cy - rad).max(0)..=(cy + rad).min(h as i64 - 1) {
            for x in (cx - rad).max(0)..=(cx + rad).min(w as i64 - 1) {
                let r2 = (x as f64 - d.x).powi(2) + (y as f64 - d.y).powi(2);
                let v = (250.0 * (-r2 / (2.0 * sigma * sigma)).exp()).round() as u8;
                let p = img.get_pixel_mut(x as u32, y as u32);
                for c in p.0.iter_mut() {
                    *c = (*c).max(v);
                }
            }
        }
    }
    img
}

fn centroid(img: &RgbImage, guess: &Vector2<f64>, radius: f64) -> Vector2<f64> {
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    let r = radius.ceil() as i64;
    let (gx, gy) = (guess.x.round() as i64, guess.y.round() as i64);
    for y in (gy - r).max(0)..=(gy + r).min(img.height() as i64 - 1) {
        for x in (gx - r).max(0)..=(gx + r).min(img.width() as i64 - 1) {
            let v = img.get_pixel(x as u32, y as u32).0[1] as f64;
            s += v;
            sx += v * x as f64;
            sy += v * y as f64;
        }
    }
    assert!(s > 100.0, "no dot near {guess}");
    Vector2::new(sx / s, sy / s)
}

fn test_perturbations() -> Vec<CameraPerturbation> {
    let p = |focal_scale, roll_deg, pitch_deg| CameraPerturbation {
        focal_scale,
        roll_deg,
        pitch_deg,
    };
    vec![
        p(1.25, 0.0, 0.0),
        p(0.7, 0.0, 0.0),
        p(1.0, 3.5, 0.0),
        p(1.0, 0.0, -2.5),
        p(1.0, -2.0, 1.67),
        p(0.85, 2.2, -1.4),
        p(1.3, -4.0, 3.0),
    ]
}

#[test]
fn homography_maps_original_projections_onto_perturbed_ones() {
    let calib = dair_like(1.0);
    let pts = scene_points();
    for pert in test_perturbations() {
        let h = pert.homography(&calib).unwrap();
        let new = pert.apply_calib(&calib);
        let mut n = 0;
        for (p, q) in projected_in_view(&calib, &pts, 0.0) {
            let want = new.project_ego(&p).unwrap();
            let got = apply_homography(&h, &q).unwrap();
            assert!((got - want).norm() < 1e-8, "{pert:?} {p}: {got} vs {want}");
            n += 1;
        }
        assert!(n >= 40, "only {n} points in view");
    }
}

#[test]
fn perturbed_calibration_keeps_the_camera_and_rederives_the_ground() {
    let calib = dair_like(1.0);
    let g0 = calib.ground();
    for pert in test_perturbations() {
        let new = pert.apply_calib(&calib);
        // The camera centre is where it was; so is its height above the (unchanged) ground.
        assert!(
            (new.cam2ego.fixed_view::<3, 1>(0, 3) - calib.cam2ego.fixed_view::<3, 1>(0, 3)).norm()
                < 1e-12
        );
        assert!((new.height() - 6.5).abs() < 1e-9);
        // The principal point is kept, the focal lengths are scaled.
        assert_eq!((new.cx(), new.cy()), (calib.cx(), calib.cy()));
        assert!((new.fx() - pert.focal_scale * calib.fx()).abs() < 1e-9);
        assert!((new.fy() - pert.focal_scale * calib.fy()).abs() < 1e-9);
        // The rotation is about the camera: ego→cam′ = Rx(pitch)·Rz(roll)·ego→cam.
        let want = rigid(&pert.rotation(), &Vec3::zeros()) * calib.ego2cam();
        assert!((new.ego2cam() - want).norm() < 1e-12);
        // The ground plane seen by the new camera is the old one rotated with it.
        let g = new.ground();
        assert!((g.normal - pert.rotation() * g0.normal).norm() < 1e-12);
    }
    // A pure pitch adds to the camera's downward tilt (its roll is small: 0.8°).
    let pitched = CameraPerturbation {
        focal_scale: 1.0,
        roll_deg: 0.0,
        pitch_deg: 1.5,
    }
    .apply_calib(&calib);
    let d = pitched.ground().pitch_down_deg() - g0.pitch_down_deg();
    assert!((d - 1.5).abs() < 2e-3, "pitch changed the tilt by {d}°");
}

/// Renders dots at the original projections, warps, and returns the worst distance between the
/// dot centroids and `target(p)`.
fn warped_dot_error(
    calib: &CameraCalib,
    pert: &CameraPerturbation,
    method: WarpMethod,
    target: impl Fn(&Vec3, &Vector2<f64>) -> Vector2<f64>,
) -> f64 {
    let sigma = 2.0;
    let (w, h) = calib.image_size;
    let pts = projected_in_view(calib, &scene_points(), 60.0);
    let dots: Vec<_> = pts.iter().map(|(_, q)| *q).collect();
    let img = render_dots(w, h, &dots, sigma);
    let out = pert.warp_image(calib, &img, method).unwrap();
    assert_eq!(out.dimensions(), (w, h));
    let mut worst: f64 = 0.0;
    let mut n = 0;
    for (p, q) in &pts {
        let want = target(p, q);
        let m = 8.0 * sigma * pert.focal_scale.max(1.0);
        if want.x < m || want.y < m || want.x > w as f64 - m || want.y > h as f64 - m {
            continue;
        }
        let got = centroid(&out, &want, m);
        worst = worst.max((got - want).norm());
        n += 1;
    }
    assert!(n >= 20, "only {n} dots checked");
    worst
}

#[test]
fn exact_warp_puts_pixels_where_the_perturbed_calibration_projects() {
    let calib = dair_like(1.0);
    for pert in test_perturbations() {
        let new = pert.apply_calib(&calib);
        let err = warped_dot_error(&calib, &pert, WarpMethod::Exact, |p, _| {
            new.project_ego(p).unwrap()
        });
        eprintln!("exact warp {pert:?}: worst dot-centroid error {err:.4} px");
        assert!(err < 0.1, "{pert:?}: {err} px");
    }
}

#[test]
fn reference_warp_does_what_the_pil_pipeline_does() {
    let calib = dair_like(1.0);
    for pert in test_perturbations() {
        let m = pert.reference_affine(&calib).unwrap();
        // Its pixels follow its own (documented) map.
        let err = warped_dot_error(&calib, &pert, WarpMethod::ReferencePil, |_, q| {
            apply_homography(&m, q).unwrap()
        });
        eprintln!("reference warp {pert:?}: worst dot-centroid error vs its map {err:.4} px");
        assert!(err < 0.1, "{pert:?}: {err} px");
    }
}

#[test]
fn reference_warp_matches_its_formulas_and_approximates_the_exact_one() {
    let calib = dair_like(1.0);
    let (cx, cy) = (calib.cx(), calib.cy());
    // Focal only, s < 1: resize to (int(1920 s), int(1080 s)), paste at (int(cx(1−s)), int(cy(1−s))),
    // in PIL's half-pixel frame.
    let s = 0.7;
    let pert = CameraPerturbation {
        focal_scale: s,
        roll_deg: 0.0,
        pitch_deg: 0.0,
    };
    let m = pert.reference_affine(&calib).unwrap();
    let (rw, rh) = ((1920.0 * s).trunc(), (1080.0 * s).trunc());
    let (ox, oy) = ((cx * (1.0 - s)).trunc(), (cy * (1.0 - s)).trunc());
    let p = Vector2::new(300.0, 200.0);
    let want = Vector2::new(
        (p.x + 0.5) * rw / 1920.0 + ox - 0.5,
        (p.y + 0.5) * rh / 1080.0 + oy - 0.5,
    );
    assert!((apply_homography(&m, &p).unwrap() - want).norm() < 1e-9);
    // Pitch only: a pure vertical shift by s_y = trunc(−fy·sin(pitch) + cy·(cos(pitch) − 1)).
    let pitch = 1.67f64;
    let pert = CameraPerturbation {
        focal_scale: 1.0,
        roll_deg: 0.0,
        pitch_deg: pitch,
    };
    let sy = pert.reference_shift_y(&calib).unwrap();
    let t = pitch.to_radians();
    assert_eq!(sy, (-calib.fy() * t.sin() + cy * (t.cos() - 1.0)).trunc());
    assert!((sy + 63.0).abs() < 1.0, "s_y = {sy}");
    let m = pert.reference_affine(&calib).unwrap();
    let q = apply_homography(&m, &p).unwrap();
    assert!((q - (p + Vector2::new(0.0, sy))).norm() < 1e-9);
    // How far the approximation is from the exact warp over the image, at the paper's σ.
    let corners = [
        Vector2::new(0.0, 0.0),
        Vector2::new(1919.0, 0.0),
        Vector2::new(0.0, 1079.0),
        Vector2::new(1919.0, 1079.0),
        Vector2::new(cx, cy),
    ];
    for pert in [
        CameraPerturbation {
            focal_scale: 1.2,
            roll_deg: 0.0,
            pitch_deg: 0.0,
        },
        CameraPerturbation {
            focal_scale: 1.0,
            roll_deg: 1.67,
            pitch_deg: 0.0,
        },
        CameraPerturbation {
            focal_scale: 1.0,
            roll_deg: 0.0,
            pitch_deg: 1.67,
        },
        CameraPerturbation {
            focal_scale: 0.8,
            roll_deg: -1.67,
            pitch_deg: 1.67,
        },
    ] {
        let exact = pert.homography(&calib).unwrap();
        let approx = pert.reference_affine(&calib).unwrap();
        let errs: Vec<f64> = corners
            .iter()
            .map(|c| {
                (apply_homography(&exact, c).unwrap() - apply_homography(&approx, c).unwrap())
                    .norm()
            })
            .collect();
        eprintln!(
            "reference vs exact {pert:?}: corners {:.2} {:.2} {:.2} {:.2} px, principal point {:.2} px",
            errs[0], errs[1], errs[2], errs[3], errs[4]
        );
        // Whole-pixel rounding of the offsets and centres bounds the error at the principal
        // point; the keystone of the pitch dominates at the corners.
        assert!(errs[4] < 2.0, "{pert:?}: {errs:?}");
        assert!(errs.iter().all(|e| *e < 40.0), "{pert:?}: {errs:?}");
    }
}

#[test]
fn warp_rejects_an_image_of_the_wrong_size_and_bad_draws() {
    let calib = dair_like(0.25);
    let pert = CameraPerturbation {
        focal_scale: 1.1,
        roll_deg: 0.5,
        pitch_deg: 0.2,
    };
    let e = pert
        .warp_image(&calib, &RgbImage::new(100, 100), WarpMethod::Exact)
        .unwrap_err();
    assert_eq!(e.field, "image");
    assert!(e.to_string().contains("480x270"), "{e}");
    let bad = CameraPerturbation {
        focal_scale: -0.5,
        ..pert
    };
    let img = RgbImage::new(480, 270);
    assert_eq!(
        bad.warp_image(&calib, &img, WarpMethod::Exact)
            .unwrap_err()
            .field,
        "focal_scale"
    );
    // The identity leaves the image untouched.
    let mut img = RgbImage::new(480, 270);
    img.put_pixel(3, 4, image::Rgb([9, 8, 7]));
    let (c2, out) = CameraPerturbation::IDENTITY
        .apply(&calib, &img, WarpMethod::Exact)
        .unwrap();
    assert_eq!(out, img);
    assert_eq!(c2, calib);
}

// ------------------------------------------------------------------------------------------
// sampling
// ------------------------------------------------------------------------------------------

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

#[test]
fn paper_draws_have_the_paper_statistics() {
    let cfg = PerturbConfig::robustness(PerturbFactors::ALL);
    let n = 100_000;
    let draws: Vec<_> = (0..n).map(|i| cfg.sample_for(2024, i)).collect();
    let focal: Vec<f64> = draws.iter().map(|d| d.focal_scale).collect();
    let roll: Vec<f64> = draws.iter().map(|d| d.roll_deg).collect();
    let pitch: Vec<f64> = draws.iter().map(|d| d.pitch_deg).collect();
    let (fm, fs) = mean_std(&focal);
    let (rm, rs) = mean_std(&roll);
    let (pm, ps) = mean_std(&pitch);
    eprintln!("focal {fm:.4} ± {fs:.4}, roll {rm:.4} ± {rs:.4}°, pitch {pm:.4} ± {ps:.4}°");
    // Standard errors: mean 0.2/√n = 6e-4 (focal), 5e-3° (angles); std about 0.22 % relative.
    // Bounds are ≥ 8 standard errors.
    assert!(
        (fm - 1.0).abs() < 0.005 && (fs - 0.2).abs() < 0.004,
        "{fm} {fs}"
    );
    assert!(rm.abs() < 0.04 && (rs - 1.67).abs() < 0.03, "{rm} {rs}");
    assert!(pm.abs() < 0.04 && (ps - 1.67).abs() < 0.03, "{pm} {ps}");
    // The guard: no scale outside (0.2, 1.8).
    assert!(focal.iter().all(|s| *s > 0.2 && *s < 1.8));
    // A fraction of the draws outside ±1σ close to the normal's 31.7 %.
    let out1 = roll.iter().filter(|r| r.abs() > 1.67).count() as f64 / n as f64;
    assert!((out1 - 0.3173).abs() < 0.01, "{out1}");
}

#[test]
fn reference_preset_and_gate() {
    let cfg = PerturbConfig::reference_training();
    assert_eq!(cfg.warp, WarpMethod::ReferencePil);
    let n = 40_000;
    let draws: Vec<_> = (0..n).map(|i| cfg.sample_for(5, i)).collect();
    let applied: Vec<_> = draws.iter().filter(|d| !d.is_identity()).collect();
    let frac = applied.len() as f64 / n as f64;
    // Binomial(40000, 0.5): σ = 0.0025.
    assert!((frac - 0.5).abs() < 0.02, "{frac}");
    let roll: Vec<f64> = applied.iter().map(|d| d.roll_deg).collect();
    let pitch: Vec<f64> = applied.iter().map(|d| d.pitch_deg).collect();
    let (_, rs) = mean_std(&roll);
    let (_, ps) = mean_std(&pitch);
    assert!(
        (rs - 2.0).abs() < 0.05 && (ps - 0.67).abs() < 0.02,
        "{rs} {ps}"
    );
}

#[test]
fn draws_are_reproducible_and_shared_across_conditions() {
    let all = PerturbConfig::robustness(PerturbFactors::ALL);
    assert_eq!(all.sample_for(3, 17), all.sample_for(3, 17));
    assert_ne!(all.sample_for(3, 17), all.sample_for(3, 18));
    assert_ne!(all.sample_for(3, 17), all.sample_for(4, 17));
    // Same as drawing from the documented stream by hand.
    let mut rng = aug_rng(3, 17, RngStream::Perturbation);
    assert_eq!(all.sample(&mut rng), all.sample_for(3, 17));
    for i in 0..200 {
        let a = all.sample_for(9, i);
        for (name, factors) in PerturbFactors::ROBUSTNESS_CONDITIONS {
            let d = PerturbConfig::robustness(factors).sample_for(9, i);
            let expect = CameraPerturbation {
                focal_scale: if factors.focal { a.focal_scale } else { 1.0 },
                roll_deg: if factors.roll { a.roll_deg } else { 0.0 },
                pitch_deg: if factors.pitch { a.pitch_deg } else { 0.0 },
            };
            assert_eq!(d, expect, "{name} sample {i}");
        }
    }
    assert!(PerturbConfig::disabled().sample_for(1, 1).is_identity());
}

#[test]
fn focal_guard_redraws_then_clamps() {
    // A band far narrower than σ: most tries fail, and the result is still inside the band.
    let cfg = PerturbConfig {
        focal_std: 1.0,
        max_focal_deviation: 0.01,
        ..PerturbConfig::robustness(PerturbFactors::FOCAL)
    };
    for i in 0..2000 {
        let s = cfg.sample_for(1, i).focal_scale;
        assert!((s - 1.0).abs() < 0.01, "{s}");
    }
}

#[test]
fn perturbation_config_validation_names_the_field() {
    let bad = PerturbConfig {
        focal_std: -0.1,
        ..PerturbConfig::default()
    };
    let e = bad.validate().unwrap_err();
    assert_eq!(e.field, "focal_std");
    assert!(e.to_string().contains("[0, 1]"), "{e}");
    let bad = PerturbConfig {
        max_focal_deviation: 1.0,
        ..PerturbConfig::default()
    };
    let e = bad.validate().unwrap_err();
    assert_eq!(e.field, "max_focal_deviation");
    assert!(e.to_string().contains("(0, 1)"), "{e}");
    let bad = PerturbConfig {
        prob: f64::NAN,
        ..PerturbConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "prob");
    PerturbConfig::default().validate().unwrap();
    PerturbConfig::reference_training().validate().unwrap();
}

#[test]
fn perturbed_camera_coordinates_are_the_rotated_old_ones() {
    // ego→cam′ applied to a point equals Rx(pitch)·Rz(roll) applied to its old camera coordinates.
    let calib = dair_like(1.0);
    let pert = CameraPerturbation {
        focal_scale: 1.0,
        roll_deg: 2.0,
        pitch_deg: -1.0,
    };
    let p = Vec3::new(30.0, 2.0, 0.5);
    let cam = transform_point(&calib.ego2cam(), &p);
    let cam2 = transform_point(&pert.apply_calib(&calib).ego2cam(), &p);
    assert!((cam2 - pert.rotation() * cam).norm() < 1e-12);
}
