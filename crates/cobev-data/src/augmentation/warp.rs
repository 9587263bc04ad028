//! Image resampling under a projective map, shared by the image-space augmentation (ida) and the
//! camera perturbation.
//!
//! **Pixel convention**: the centre of pixel (column i, row j) has coordinates (i, j), the
//! convention of the intrinsics K and of the frustum (`linspace(0, W−1, fW)`). A map
//! `out_from_src` sends a source coordinate to the output coordinate where that content lands; the
//! warp uses inverse mapping (each output pixel samples the source at `out_from_src⁻¹ · (i, j, 1)`),
//! bilinear interpolation, and black outside the source.
//!
//! **Antialiasing**: when the map shrinks the image around the output centre (local scale
//! s < 0.999, taken from the Jacobian determinant), the source is first downscaled by s with a
//! triangle filter and the map is composed with that resize, so the output stays exactly
//! consistent with `out_from_src` while high frequencies are filtered as PIL's antialiased resize
//! does.

use crate::augmentation::params::ParamError;
use image::{imageops::FilterType, RgbImage};
use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;

/// Largest output side accepted by [`warp_projective`] (a guard against absurd crop boxes).
pub const MAX_OUTPUT_SIDE: u32 = 16384;

/// Below this local scale the source is prefiltered before sampling.
const ANTIALIAS_BELOW: f64 = 0.999;

/// Applies a 3×3 projective map to a pixel coordinate; `None` if the point maps to or beyond the
/// line at infinity.
pub fn apply_homography(m: &Matrix3<f64>, p: &Vector2<f64>) -> Option<Vector2<f64>> {
    let q = m * Vector3::new(p.x, p.y, 1.0);
    if q.z.abs() < 1e-12 {
        return None;
    }
    Some(Vector2::new(q.x / q.z, q.y / q.z))
}

/// Local isotropic scale (output pixels per source pixel) of `out_from_src` at the source point
/// that lands on output `p_out`: `1 / sqrt(|det J|)` of the inverse map there.
fn local_scale(src_from_out: &Matrix3<f64>, p_out: Vector2<f64>) -> Option<f64> {
    let m = src_from_out;
    let q = m * Vector3::new(p_out.x, p_out.y, 1.0);
    if q.z <= 1e-12 {
        return None;
    }
    let (u, v) = (q.x / q.z, q.y / q.z);
    let j00 = (m[(0, 0)] - u * m[(2, 0)]) / q.z;
    let j01 = (m[(0, 1)] - u * m[(2, 1)]) / q.z;
    let j10 = (m[(1, 0)] - v * m[(2, 0)]) / q.z;
    let j11 = (m[(1, 1)] - v * m[(2, 1)]) / q.z;
    let det = (j00 * j11 - j01 * j10).abs();
    (det > 0.0 && det.is_finite()).then(|| 1.0 / det.sqrt())
}

/// Resamples `src` into an image of `out_size` = (width, height) so that content at source
/// coordinate p lands at `out_from_src · p` (homogeneous, pixel convention of this module).
/// Bilinear, black fill; `antialias` enables the downscale prefilter described above.
pub fn warp_projective(
    src: &RgbImage,
    out_from_src: &Matrix3<f64>,
    out_size: (u32, u32),
    antialias: bool,
) -> Result<RgbImage, ParamError> {
    let (ow, oh) = out_size;
    if ow == 0 || oh == 0 || ow > MAX_OUTPUT_SIDE || oh > MAX_OUTPUT_SIDE {
        return Err(ParamError::new(
            "warp.out_size",
            format!("{ow}x{oh}"),
            format!("each side in [1, {MAX_OUTPUT_SIDE}]"),
        ));
    }
    if out_from_src.iter().any(|v| !v.is_finite()) {
        return Err(ParamError::new(
            "warp.matrix",
            format!("{out_from_src:?}"),
            "finite entries",
        ));
    }
    let src_from_out = out_from_src
        .try_inverse()
        .filter(|m| m.iter().all(|v| v.is_finite()))
        .ok_or_else(|| {
            ParamError::new(
                "warp.matrix",
                format!("{out_from_src:?}"),
                "an invertible map",
            )
        })?;
    let mut out = RgbImage::new(ow, oh);
    if src.width() == 0 || src.height() == 0 {
        return Ok(out);
    }
    let centre = Vector2::new((ow as f64 - 1.0) / 2.0, (oh as f64 - 1.0) / 2.0);
    let scale = if antialias {
        local_scale(&src_from_out, centre).unwrap_or(1.0)
    } else {
        1.0
    };
    let prefiltered;
    let (sample_src, sample_from_out) = if scale < ANTIALIAS_BELOW {
        let pw = ((src.width() as f64 * scale).round() as u32).max(1);
        let ph = ((src.height() as f64 * scale).round() as u32).max(1);
        prefiltered = image::imageops::resize(src, pw, ph, FilterType::Triangle);
        // The image crate's resize maps source pixel x to (x + 0.5)·s − 0.5 (pixel centres at
        // half-integers in its continuous frame), so compose that exactly.
        let sx = pw as f64 / src.width() as f64;
        let sy = ph as f64 / src.height() as f64;
        let resize = Matrix3::new(
            sx,
            0.0,
            0.5 * sx - 0.5,
            0.0,
            sy,
            0.5 * sy - 0.5,
            0.0,
            0.0,
            1.0,
        );
        (&prefiltered, resize * src_from_out)
    } else {
        (src, src_from_out)
    };
    sample_bilinear(sample_src, &sample_from_out, &mut out);
    Ok(out)
}

/// Fills `out` by sampling `src` at `src_from_out · (i, j, 1)` for every output pixel.
fn sample_bilinear(src: &RgbImage, src_from_out: &Matrix3<f64>, out: &mut RgbImage) {
    let (sw, sh) = (src.width() as i64, src.height() as i64);
    let data = src.as_raw();
    let ow = out.width() as usize;
    let m = *src_from_out;
    out.as_mut()
        .par_chunks_mut(ow * 3)
        .enumerate()
        .for_each(|(j, row)| {
            let y = j as f64;
            for (i, px) in row.chunks_exact_mut(3).enumerate() {
                let x = i as f64;
                let qz = m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)];
                if qz <= 1e-12 {
                    px.fill(0);
                    continue;
                }
                let sx = (m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)]) / qz;
                let sy = (m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)]) / qz;
                if !(sx > -1.0 && sx < sw as f64 && sy > -1.0 && sy < sh as f64) {
                    px.fill(0);
                    continue;
                }
                let (x0, y0) = (sx.floor(), sy.floor());
                let (fx, fy) = (sx - x0, sy - y0);
                let (x0, y0) = (x0 as i64, y0 as i64);
                let mut acc = [0.0f64; 3];
                for (dy, wy) in [(0i64, 1.0 - fy), (1, fy)] {
                    let yy = y0 + dy;
                    if yy < 0 || yy >= sh || wy == 0.0 {
                        continue;
                    }
                    for (dx, wx) in [(0i64, 1.0 - fx), (1, fx)] {
                        let xx = x0 + dx;
                        if xx < 0 || xx >= sw || wx == 0.0 {
                            continue;
                        }
                        let w = wx * wy;
                        let o = ((yy * sw + xx) * 3) as usize;
                        for c in 0..3 {
                            acc[c] += w * data[o + c] as f64;
                        }
                    }
                }
                for c in 0..3 {
                    px[c] = (acc[c] + 0.5).clamp(0.0, 255.0) as u8;
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_warp_is_a_copy() {
        let mut img = RgbImage::new(7, 5);
        for (i, p) in img.pixels_mut().enumerate() {
            *p = image::Rgb([i as u8, (3 * i) as u8, 255 - i as u8]);
        }
        let out = warp_projective(&img, &Matrix3::identity(), (7, 5), true).unwrap();
        assert_eq!(out, img);
    }

    #[test]
    fn integer_shift_moves_pixels_and_fills_black() {
        let mut img = RgbImage::new(6, 4);
        img.put_pixel(2, 1, image::Rgb([200, 100, 50]));
        let shift = Matrix3::new(1.0, 0.0, 3.0, 0.0, 1.0, 2.0, 0.0, 0.0, 1.0);
        let out = warp_projective(&img, &shift, (6, 4), false).unwrap();
        assert_eq!(out.get_pixel(5, 3).0, [200, 100, 50]);
        assert_eq!(out.pixels().filter(|p| p.0 != [0, 0, 0]).count(), 1);
    }

    #[test]
    fn singular_map_and_bad_size_are_errors() {
        let img = RgbImage::new(4, 4);
        let e = warp_projective(&img, &Matrix3::zeros(), (4, 4), false).unwrap_err();
        assert_eq!(e.field, "warp.matrix");
        let e = warp_projective(&img, &Matrix3::identity(), (0, 4), false).unwrap_err();
        assert_eq!(e.field, "warp.out_size");
    }
}
