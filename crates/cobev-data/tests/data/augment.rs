//! ida / bda: parity of the matrices with the reference fixtures, agreement of the image and box
//! transforms with the matrices, seeded sampling and config validation.

use cobev_data::augmentation::augment::{
    AugmentConfig, BdaAugConfig, BdaParams, IdaAugConfig, IdaParams, IdaRandomConfig,
};
use cobev_data::augmentation::params::{aug_rng, RngStream};
use cobev_data::frames::{transform_point, wrap_angle, EgoBox, Mat4, Vec3};
use cobev_testkit::fixtures::fixture_path;
use image::{Rgb, RgbImage};
use nalgebra::Vector2;
use safetensors::{Dtype, SafeTensors};

// ------------------------------------------------------------------------------------------
// helpers
// ------------------------------------------------------------------------------------------

/// A float32 4×4 matrix stored as the last two dims of a fixture tensor.
fn fixture_mat4(case: &str, name: &str) -> Mat4 {
    let path = fixture_path(format!("reference/geometry/{case}/inputs.safetensors"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    assert_eq!(t.dtype(), Dtype::F32, "{case}/{name}");
    assert_eq!(t.data().len(), 64, "{case}/{name}: shape {:?}", t.shape());
    let v: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Mat4::from_fn(|r, c| v[r * 4 + c] as f64)
}

/// `|ours − reference|` per entry, the reference being float32: allowed is 1e-6 absolute or the
/// float32 rounding of the value (2⁻²⁴ relative, i.e. half an ulp) plus 1e-6 relative for the
/// reference's float32 arithmetic, whichever is larger. Returns the largest error seen.
fn assert_mat_close_f32(ours: &Mat4, reference: &Mat4, what: &str) -> f64 {
    let mut worst: f64 = 0.0;
    for r in 0..4 {
        for c in 0..4 {
            let (a, b) = (ours[(r, c)], reference[(r, c)]);
            let err = (a - b).abs();
            let tol = 1e-6f64.max(b.abs() * 1e-6);
            assert!(
                err <= tol,
                "{what}[{r},{c}]: ours {a} vs reference {b} (err {err:e}, tol {tol:e})"
            );
            worst = worst.max(err);
        }
    }
    worst
}

/// Gaussian dots (σ px, peak 250) on black; each channel gets a different scale so a channel
/// mix-up would show.
fn render_dots(w: u32, h: u32, dots: &[Vector2<f64>], sigma: f64) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    let rad = (4.0 * sigma).ceil() as i64;
    for d in dots {
        let (cx, cy) = (d.x.round() as i64, d.y.round() as i64);
        for y in (cy - rad).max(0)..=(cy + rad).min(h as i64 - 1) {
            for x in (cx - rad).max(0)..=(cx + rad).min(w as i64 - 1) {
                let r2 = (x as f64 - d.x).powi(2) + (y as f64 - d.y).powi(2);
                let v = 250.0 * (-r2 / (2.0 * sigma * sigma)).exp();
                let p = img.get_pixel_mut(x as u32, y as u32);
                let new = [v, 0.8 * v, 0.6 * v];
                for (dst, v) in p.0.iter_mut().zip(new) {
                    *dst = (*dst).max(v.round() as u8);
                }
            }
        }
    }
    img
}

/// Intensity centroid (pixel centres at integers) of channel 0 within `radius` of `guess`.
fn centroid(img: &RgbImage, guess: &Vector2<f64>, radius: f64) -> Vector2<f64> {
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    let r = radius.ceil() as i64;
    let (gx, gy) = (guess.x.round() as i64, guess.y.round() as i64);
    for y in (gy - r).max(0)..=(gy + r).min(img.height() as i64 - 1) {
        for x in (gx - r).max(0)..=(gx + r).min(img.width() as i64 - 1) {
            let v = img.get_pixel(x as u32, y as u32).0[0] as f64;
            s += v;
            sx += v * x as f64;
            sy += v * y as f64;
        }
    }
    assert!(s > 100.0, "no dot near {guess}");
    Vector2::new(sx / s, sy / s)
}

fn grid_dots(w: f64, h: f64, margin: f64, n: usize) -> Vec<Vector2<f64>> {
    let mut out = Vec::new();
    for j in 0..n {
        for i in 0..n {
            // Irrational-ish offsets put the dots at varied sub-pixel phases.
            let x = margin + (w - 2.0 * margin) * (i as f64 + 0.5) / n as f64 + 0.37 * j as f64;
            let y = margin + (h - 2.0 * margin) * (j as f64 + 0.5) / n as f64 + 0.61 * i as f64;
            out.push(Vector2::new(x, y));
        }
    }
    out
}

/// Warps dots with `ida`, returns the worst centroid error against `ida · p` (px).
fn ida_dot_error(ida: &IdaParams, src_wh: (u32, u32), dots: &[Vector2<f64>]) -> f64 {
    let img = render_dots(src_wh.0, src_wh.1, dots, 2.0);
    let out = ida.apply_image(&img).unwrap();
    assert_eq!(out.dimensions(), ida.crop_size());
    let mut worst: f64 = 0.0;
    for d in dots {
        let want = ida.apply_pixel(d);
        let got = centroid(&out, &want, 8.0 * ida.resize.max(1.0));
        worst = worst.max((got - want).norm());
    }
    worst
}

// ------------------------------------------------------------------------------------------
// ida
// ------------------------------------------------------------------------------------------

fn fixture_ida() -> IdaParams {
    // dair_like_aug / dair_like_aug_noflip meta.json `raw.ida_params`.
    IdaParams {
        resize: 0.8,
        resize_dims: [1536, 864],
        crop: [16, 10, 1552, 874],
        flip: false,
        rotate_deg: 3.0,
    }
}

/// The reference's `img_transform` arithmetic replayed in float32, op for op (torch computes the
/// post-homography in float32; only the rotation's cos/sin come from float64 numpy). This is the
/// oracle for the last bits of the fixture; our f64 matrix is compared with it separately.
fn reference_ida_f32(p: &IdaParams) -> [[f32; 3]; 2] {
    let r = p.resize as f32;
    let (crop_w, crop_h) = (
        (p.crop[2] - p.crop[0]) as f32,
        (p.crop[3] - p.crop[1]) as f32,
    );
    let mut a = [[r, 0.0f32], [0.0, r]];
    let mut t = [0.0f32 - p.crop[0] as f32, 0.0f32 - p.crop[1] as f32];
    let mv = |m: &[[f32; 2]; 2], v: [f32; 2]| {
        [
            m[0][0] * v[0] + m[0][1] * v[1],
            m[1][0] * v[0] + m[1][1] * v[1],
        ]
    };
    let mm = |x: &[[f32; 2]; 2], y: &[[f32; 2]; 2]| {
        let col = |j: usize| mv(x, [y[0][j], y[1][j]]);
        let (c0, c1) = (col(0), col(1));
        [[c0[0], c1[0]], [c0[1], c1[1]]]
    };
    if p.flip {
        let f = [[-1.0f32, 0.0], [0.0, 1.0]];
        a = mm(&f, &a);
        let ft = mv(&f, t);
        t = [ft[0] + crop_w, ft[1] + 0.0];
    }
    let h = p.rotate_deg / 180.0 * std::f64::consts::PI;
    let rot = [
        [h.cos() as f32, h.sin() as f32],
        [-(h.sin()) as f32, h.cos() as f32],
    ];
    let b = [crop_w / 2.0, crop_h / 2.0];
    let rb = mv(&rot, [-b[0], -b[1]]);
    let b = [rb[0] + b[0], rb[1] + b[1]];
    a = mm(&rot, &a);
    let rt = mv(&rot, t);
    t = [rt[0] + b[0], rt[1] + b[1]];
    [[a[0][0], a[0][1], t[0]], [a[1][0], a[1][1], t[1]]]
}

#[test]
fn ida_matches_reference_fixtures() {
    let params = fixture_ida();
    let ours = params.matrix();
    let replay = reference_ida_f32(&params);
    for case in ["dair_like_aug", "dair_like_aug_noflip"] {
        let reference = fixture_mat4(case, "ida_mats");
        // The linear part agrees to float32 rounding.
        for (r, c) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let err = (ours[(r, c)] - reference[(r, c)]).abs();
            assert!(err < 1e-6, "{case}[{r},{c}]: {err:e}");
        }
        // The translation of the float32 reference carries its own cancellation error
        // (R·(−c) + c with |c| = 768 px): the replay reproduces the fixture to 1e-6, and our
        // float64 value is within that float32 error of it.
        let mut worst_f64: f64 = 0.0;
        for r in 0..2 {
            for (c, cc) in [(0, 0), (1, 1), (3, 2)] {
                let err = (replay[r][cc] as f64 - reference[(r, c)]).abs();
                assert!(err <= 1e-6, "{case}[{r},{c}]: replay vs fixture {err:e}");
            }
            worst_f64 = worst_f64.max((ours[(r, 3)] - reference[(r, 3)]).abs());
        }
        assert!(
            worst_f64 < 1e-4,
            "{case}: f64 translation off by {worst_f64:e}"
        );
        for r in 2..4 {
            for c in 0..4 {
                assert_eq!(ours[(r, c)], reference[(r, c)], "{case}[{r},{c}]");
            }
        }
        assert_eq!((ours[(0, 2)], ours[(1, 2)]), (0.0, 0.0));
        eprintln!("{case}: ida float64 translation vs float32 fixture {worst_f64:e} px");
    }
    // No fixture holds a flipped ida: our f64 matrix agrees with the float32 replay to float32
    // error (the translation is ≈ 1500 px here, where one float32 ulp is 1.2e-4).
    let flipped = IdaParams {
        flip: true,
        ..params
    };
    let (ours, replay) = (flipped.matrix(), reference_ida_f32(&flipped));
    for r in 0..2 {
        for (c, cc) in [(0, 0), (1, 1), (3, 2)] {
            let (a, b) = (ours[(r, c)], replay[r][cc] as f64);
            assert!(
                (a - b).abs() < 1e-6 + 4e-7 * b.abs(),
                "flip [{r},{c}]: {a} vs {b}"
            );
        }
    }
    // The released test-time ida of `dair_like` is diag(0.8, 0.8, 1, 1).
    let released = IdaParams::released();
    assert_eq!(released.resize, 0.8);
    assert_eq!(released.resize_dims, [1536, 864]);
    assert_eq!(released.crop, [0, 0, 1536, 864]);
    assert!(!released.flip && released.rotate_deg == 0.0);
    let reference = fixture_mat4("dair_like", "ida_mats");
    assert_mat_close_f32(&released.matrix(), &reference, "dair_like");
    assert_eq!(
        released.matrix(),
        Mat4::from_diagonal(&nalgebra::Vector4::new(0.8, 0.8, 1.0, 1.0))
    );
    // And so is the test-time ida of the default config.
    assert_eq!(IdaAugConfig::default().test_params((1920, 1080)), released);
}

#[test]
fn test_time_ida_follows_the_reference_formula() {
    // 1080×1920 → 864×1536 with a bottom crop of 10 %: newH = 864, crop_h = int(0.9·864) − 864.
    let p = IdaParams::test_time((1920, 1080), [864, 1536], [0.1, 0.1]);
    assert_eq!(p.crop, [0, -87, 1536, 777]);
    // A wider image is resized by the height ratio and cropped in the middle.
    let p = IdaParams::test_time((2000, 1000), [500, 800], [0.0, 0.0]);
    assert_eq!(p.resize, 0.5);
    assert_eq!(p.resize_dims, [1000, 500]);
    assert_eq!(p.crop, [100, 0, 900, 500]);
}

#[test]
fn ida_flip_and_rotation_follow_the_geometry_notes() {
    // Flip alone: u ↦ crop_w − r·(u − …) exactly as A ← F·A, b ← F·b + (crop_w, 0).
    let p = IdaParams {
        flip: true,
        rotate_deg: 0.0,
        ..fixture_ida()
    };
    let q = p.apply_pixel(&Vector2::new(100.0, 50.0));
    assert!((q - Vector2::new(1536.0 - (80.0 - 16.0), 40.0 - 10.0)).norm() < 1e-12);
    // Rotation alone fixes the crop centre and turns content counter-clockwise on screen.
    let p = IdaParams {
        resize: 1.0,
        resize_dims: [100, 80],
        crop: [0, 0, 100, 80],
        flip: false,
        rotate_deg: 90.0,
    };
    let c = p.apply_pixel(&Vector2::new(50.0, 40.0));
    assert!((c - Vector2::new(50.0, 40.0)).norm() < 1e-12);
    // A point right of the centre goes above it (y down).
    let q = p.apply_pixel(&Vector2::new(60.0, 40.0));
    assert!((q - Vector2::new(50.0, 30.0)).norm() < 1e-12, "{q}");
}

#[test]
fn ida_image_content_lands_where_the_matrix_says() {
    // The fixture ida plus a flip, on a full-size image (downscale path with antialiasing).
    let dots = grid_dots(1920.0, 1080.0, 80.0, 7);
    for flip in [false, true] {
        let ida = IdaParams {
            flip,
            ..fixture_ida()
        };
        let err = ida_dot_error(&ida, (1920, 1080), &dots);
        eprintln!("ida r=0.8 flip={flip} rot=3°: worst dot-centroid error {err:.4} px");
        assert!(err < 0.1, "flip={flip}: {err} px");
    }
    // Upscale with a crop reaching outside the resized image (zero padding), flip and −7°.
    let ida = IdaParams {
        resize: 1.3,
        resize_dims: [832, 520],
        crop: [-40, -30, 760, 530],
        flip: true,
        rotate_deg: -7.0,
    };
    let dots = grid_dots(640.0, 400.0, 40.0, 6);
    let err = ida_dot_error(&ida, (640, 400), &dots);
    eprintln!("ida r=1.3 flip rot=-7° padded crop: worst dot-centroid error {err:.4} px");
    assert!(err < 0.1, "{err} px");
}

#[test]
fn ida_crop_outside_the_image_is_black() {
    let img = RgbImage::from_pixel(40, 30, Rgb([200, 150, 100]));
    let ida = IdaParams {
        resize: 1.0,
        resize_dims: [40, 30],
        crop: [-10, -10, 50, 40],
        flip: false,
        rotate_deg: 0.0,
    };
    let out = ida.apply_image(&img).unwrap();
    assert_eq!(out.dimensions(), (60, 50));
    assert_eq!(out.get_pixel(0, 0).0, [0, 0, 0]);
    assert_eq!(out.get_pixel(59, 49).0, [0, 0, 0]);
    assert_eq!(out.get_pixel(30, 25).0, [200, 150, 100]);
    // Resampling an exact copy region keeps colours exactly.
    assert_eq!(out.get_pixel(10, 10).0, [200, 150, 100]);
    assert_eq!(out.get_pixel(49, 39).0, [200, 150, 100]);
}

#[test]
fn invalid_ida_params_are_errors() {
    let img = RgbImage::new(8, 8);
    let bad = IdaParams {
        crop: [10, 0, 10, 8],
        ..IdaParams::released()
    };
    let e = bad.apply_image(&img).unwrap_err();
    assert_eq!(e.field, "ida.crop");
    let bad = IdaParams {
        resize: f64::NAN,
        ..IdaParams::released()
    };
    assert_eq!(bad.apply_image(&img).unwrap_err().field, "ida.resize");
}

// ------------------------------------------------------------------------------------------
// bda
// ------------------------------------------------------------------------------------------

#[test]
fn bda_matches_reference_fixtures() {
    for (case, flip_dx) in [("dair_like_aug", true), ("dair_like_aug_noflip", false)] {
        let ours = BdaParams {
            rotate_deg: 10.0,
            scale: 1.05,
            flip_dx,
            flip_dy: false,
        }
        .matrix();
        let reference = fixture_mat4(case, "bda_mat");
        let worst = assert_mat_close_f32(&ours, &reference, case);
        eprintln!("{case}: bda max |Δ| = {worst:e}");
    }
    assert_mat_close_f32(
        &BdaParams::IDENTITY.matrix(),
        &fixture_mat4("dair_like", "bda_mat"),
        "dair_like",
    );
}

/// Every corner of `a` has a corner of `b` within `tol`, and vice versa.
fn same_corner_sets(a: &[Vec3; 8], b: &[Vec3; 8], tol: f64) -> bool {
    let covers =
        |x: &[Vec3; 8], y: &[Vec3; 8]| x.iter().all(|p| y.iter().any(|q| (p - q).norm() < tol));
    covers(a, b) && covers(b, a)
}

#[test]
fn bda_on_boxes_agrees_with_the_matrix_on_corners() {
    let boxes = [
        EgoBox {
            center: Vec3::new(30.0, -4.0, 0.8),
            l: 4.5,
            w: 1.9,
            h: 1.6,
            yaw: 0.7,
        },
        EgoBox {
            center: Vec3::new(12.0, 7.5, 1.1),
            l: 10.0,
            w: 2.6,
            h: 3.2,
            yaw: -2.9,
        },
        EgoBox {
            center: Vec3::new(55.0, 0.3, 0.9),
            l: 0.6,
            w: 0.6,
            h: 1.7,
            yaw: std::f64::consts::PI,
        },
    ];
    for flip_dx in [false, true] {
        for flip_dy in [false, true] {
            for rotate_deg in [-22.5, 0.0, 13.0] {
                let bda = BdaParams {
                    rotate_deg,
                    scale: 1.04,
                    flip_dx,
                    flip_dy,
                };
                let m = bda.matrix();
                for b in &boxes {
                    let t = bda.apply_box(b);
                    let mapped = b.corners().map(|c| transform_point(&m, &c));
                    assert!(
                        same_corner_sets(&t.corners(), &mapped, 1e-9),
                        "{bda:?} {b:?}"
                    );
                    // The heading is the mapped heading (a flip mirrors it; a box has no
                    // front/back symmetry in this check).
                    let h = bda.linear() * b.heading();
                    let h = h / h.norm();
                    assert!((t.heading() - h).norm() < 1e-12, "{bda:?}: {t:?}");
                    assert!(t.yaw > -std::f64::consts::PI && t.yaw <= std::f64::consts::PI);
                    assert!((t.l - b.l * 1.04).abs() < 1e-12 && (t.h - b.h * 1.04).abs() < 1e-12);
                }
            }
        }
    }
}

#[test]
fn bda_yaw_rules_match_the_reference() {
    let b = EgoBox {
        center: Vec3::new(10.0, 2.0, 1.0),
        l: 4.0,
        w: 2.0,
        h: 1.5,
        yaw: 0.3,
    };
    let t = BdaParams {
        rotate_deg: 10.0,
        scale: 1.0,
        flip_dx: true,
        flip_dy: false,
    }
    .apply_box(&b);
    assert!((t.yaw - wrap_angle(std::f64::consts::PI - (0.3 + 10f64.to_radians()))).abs() < 1e-12);
    let t = BdaParams {
        rotate_deg: 10.0,
        scale: 1.0,
        flip_dx: false,
        flip_dy: true,
    }
    .apply_box(&b);
    assert!((t.yaw + (0.3 + 10f64.to_radians())).abs() < 1e-12);
}

#[test]
fn bda_on_points_matches_the_matrix() {
    let bda = BdaParams {
        rotate_deg: -17.0,
        scale: 0.97,
        flip_dx: false,
        flip_dy: true,
    };
    let m = bda.matrix();
    let pts = vec![
        Vec3::new(1.0, 2.0, 3.0),
        Vec3::new(-40.0, 3.5, -1.0),
        Vec3::new(80.0, -20.0, 0.5),
    ];
    let mut moved = pts.clone();
    bda.apply_points(&mut moved);
    let mut flat: Vec<f32> = pts
        .iter()
        .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32, 0.25])
        .collect();
    bda.apply_points_strided(&mut flat, 4);
    for (i, (p, q)) in pts.iter().zip(&moved).enumerate() {
        let want = transform_point(&m, p);
        assert!((q - want).norm() < 1e-12);
        assert!((bda.apply_point(p) - want).norm() < 1e-12);
        let f = Vec3::new(
            flat[4 * i] as f64,
            flat[4 * i + 1] as f64,
            flat[4 * i + 2] as f64,
        );
        assert!((f - want).norm() < 1e-4);
        assert_eq!(flat[4 * i + 3], 0.25);
    }
}

// ------------------------------------------------------------------------------------------
// sampling and configs
// ------------------------------------------------------------------------------------------

fn random_ida_config() -> IdaAugConfig {
    IdaAugConfig {
        final_dim: [864, 1536],
        bot_pct_lim: [0.0, 0.1],
        random: Some(IdaRandomConfig {
            resize_lim: [0.7, 0.9],
            rot_lim_deg: [-5.4, 5.4],
            flip_prob: 0.5,
            relative: false,
        }),
    }
}

/// A relative `resize_lim` scales each image's own test-time resize, so images of different
/// sizes get the same zoom range.
#[test]
fn relative_resize_multiplies_the_test_time_resize() {
    let cfg = IdaAugConfig {
        final_dim: [160, 288],
        bot_pct_lim: [0.0, 0.0],
        random: Some(IdaRandomConfig {
            resize_lim: [0.9, 1.1],
            rot_lim_deg: [0.0, 0.0],
            flip_prob: 0.0,
            relative: true,
        }),
    };
    for wh in [(480u32, 270u32), (800, 450)] {
        let base = cfg.test_params(wh).resize;
        for i in 0..20 {
            let p = cfg.sample(wh, true, &mut aug_rng(3, i, RngStream::Ida));
            let f = p.resize / base;
            assert!((0.9..=1.1).contains(&f), "{wh:?}: factor {f}");
        }
    }
}

#[test]
fn sampling_is_reproducible_and_within_ranges() {
    let ida_cfg = random_ida_config();
    let bda_cfg = BdaAugConfig::reference_dead_code();
    let draw = |seed, idx| {
        let ida = ida_cfg.sample((1920, 1080), true, &mut aug_rng(seed, idx, RngStream::Ida));
        let bda = bda_cfg.sample(true, &mut aug_rng(seed, idx, RngStream::Bda));
        (ida, bda)
    };
    assert_eq!(draw(7, 3), draw(7, 3));
    assert_ne!(draw(7, 3), draw(7, 4));
    assert_ne!(draw(7, 3), draw(8, 3));
    let (mut flips, mut dx, mut dy) = (0, 0, 0);
    let n = 4000;
    for i in 0..n {
        let (ida, bda) = draw(11, i);
        assert!((0.7..0.9).contains(&ida.resize));
        assert!((-5.4..5.4).contains(&ida.rotate_deg));
        assert_eq!(ida.crop_size(), (1536, 864));
        assert_eq!(
            ida.resize_dims,
            [(1920.0 * ida.resize) as u32, (1080.0 * ida.resize) as u32]
        );
        // The crop's bottom lies between 90 % and 100 % of the resized height.
        let bottom = ida.crop[3] as f64;
        let new_h = ida.resize_dims[1] as f64;
        assert!(bottom <= new_h && bottom >= 0.9 * new_h - 1.0, "{ida:?}");
        assert!((-22.5..22.5).contains(&bda.rotate_deg));
        assert!((0.95..1.05).contains(&bda.scale));
        flips += ida.flip as usize;
        dx += bda.flip_dx as usize;
        dy += bda.flip_dy as usize;
    }
    // Binomial(4000, 0.5): σ ≈ 32, so ±250 is about 8σ.
    for (name, k) in [("ida flip", flips), ("flip_dx", dx), ("flip_dy", dy)] {
        assert!((1750..2250).contains(&k), "{name}: {k} of {n}");
    }
    // Outside training (or with the default config) the test-time ida and identity bda.
    let mut rng = aug_rng(1, 1, RngStream::Ida);
    assert_eq!(
        ida_cfg.sample((1920, 1080), false, &mut rng),
        ida_cfg.test_params((1920, 1080))
    );
    assert_eq!(
        IdaAugConfig::default().sample((1920, 1080), true, &mut rng),
        IdaParams::released()
    );
    assert_eq!(bda_cfg.sample(false, &mut rng), BdaParams::IDENTITY);
    assert_eq!(
        BdaAugConfig::default().sample(true, &mut rng).matrix(),
        Mat4::identity()
    );
}

#[test]
fn bad_ranges_name_the_field_and_the_allowed_range() {
    let mut cfg = AugmentConfig::default();
    cfg.bda.scale_lim = [-0.5, 1.0];
    let e = cfg.validate().unwrap_err();
    assert_eq!(e.field, "bda.scale_lim");
    let msg = e.to_string();
    assert!(
        msg.contains("bda.scale_lim") && msg.contains("(0, 10]"),
        "{msg}"
    );

    let mut cfg = AugmentConfig::default();
    cfg.ida.random = Some(IdaRandomConfig {
        resize_lim: [0.9, 0.7],
        rot_lim_deg: [0.0, 0.0],
        flip_prob: 0.0,
        relative: false,
    });
    let e = cfg.validate().unwrap_err();
    assert_eq!(e.field, "ida.random.resize_lim");
    assert!(e.to_string().contains("min ≤ max"), "{e}");

    let mut cfg = AugmentConfig::default();
    cfg.bda.flip_dx_prob = 1.5;
    assert_eq!(cfg.validate().unwrap_err().field, "bda.flip_dx_prob");
    let mut cfg = AugmentConfig::default();
    cfg.ida.bot_pct_lim = [0.0, 1.0];
    assert_eq!(cfg.validate().unwrap_err().field, "ida.bot_pct_lim");
    let mut cfg = AugmentConfig::default();
    cfg.perturbation.roll_std_deg = -1.0;
    let e = cfg.validate().unwrap_err();
    assert_eq!(e.field, "perturbation.roll_std_deg");
    assert!(e.to_string().contains("[0, 10]"), "{e}");
    AugmentConfig::default().validate().unwrap();
}

#[test]
fn json_config_is_parsed_and_validated_on_load() {
    let text = r#"{
        "ida": {"final_dim": [864, 1536], "random": {"resize_lim": [0.7, 0.9], "rot_lim_deg": [-5, 5], "flip_prob": 0.5}},
        "bda": {"rot_lim_deg": [-22.5, 22.5], "scale_lim": [0.95, 1.05]},
        "perturbation": {"prob": 1.0, "factors": {"focal": true, "roll": false, "pitch": false}, "warp": "reference_pil"}
    }"#;
    let cfg = AugmentConfig::from_json(text, "train.json").unwrap();
    assert_eq!(cfg.ida.random.unwrap().resize_lim, [0.7, 0.9]);
    assert_eq!(cfg.bda.flip_dx_prob, 0.0);
    assert_eq!(cfg.perturbation.roll_std_deg, 1.67);
    let bad = r#"{"bda": {"scale_lim": [1.1, 0.9]}}"#;
    let e = AugmentConfig::from_json(bad, "train.json").unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("train.json") && msg.contains("bda.scale_lim"),
        "{msg}"
    );
    let unknown = "{\n\"bda\": {\"scale\": 1.0}}";
    let e = AugmentConfig::from_json(unknown, "train.json").unwrap_err();
    assert!(e.to_string().starts_with("train.json:2:"), "{e}");
}

/// The observation angle of a box seen from `cam` (ego x, y): heading minus the azimuth of the
/// box from the camera, wrapped.
fn observation_angle(b: &EgoBox, cam: &Vec3) -> f64 {
    wrap_angle(b.yaw - (b.center.y - cam.y).atan2(b.center.x - cam.x))
}

#[test]
fn mirror_negates_every_observation_angle_as_the_flipped_image_does() {
    // A flipped image shows every object at observation angle −α: the mirrored bda must turn
    // the targets' α into −α as seen from the equally moved camera, the plain bda keep it.
    let cam = Vec3::new(0.3, -0.4, 7.0);
    for (rot, scale) in [(0.0, 1.0), (7.5, 1.03), (-9.0, 0.96)] {
        let plain = BdaParams {
            rotate_deg: rot,
            scale,
            ..BdaParams::IDENTITY
        };
        let mirror = plain.mirrored();
        assert!(mirror.flip_dy && !plain.flip_dy);
        for (x, y, yaw) in [(20.0, 5.0, 1.5), (45.0, -8.0, 0.2), (60.0, 12.0, -2.8)] {
            let b = EgoBox {
                center: Vec3::new(x, y, 0.8),
                l: 4.5,
                w: 1.8,
                h: 1.5,
                yaw,
            };
            let alpha = observation_angle(&b, &cam);
            let seen = |p: &BdaParams| observation_angle(&p.apply_box(&b), &(p.linear() * cam));
            assert!(wrap_angle(seen(&plain) - alpha).abs() < 1e-9);
            assert!(
                wrap_angle(seen(&mirror) + alpha).abs() < 1e-9,
                "{rot} {x} {y}"
            );
        }
    }
    // The mirror replaces the independent BEV flips.
    let mut cfg = AugmentConfig {
        mirror: true,
        ..Default::default()
    };
    cfg.validate().unwrap();
    cfg.bda.flip_dy_prob = 0.5;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("bda.flip_dy_prob") && e.contains("mirror"),
        "{e}"
    );
}
