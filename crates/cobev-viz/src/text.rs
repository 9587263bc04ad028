//! Bitmap text from the public-domain 8×8 font of `font8x8`, scaled by an integer factor.
//! Characters the font lacks are drawn as `?`.

use font8x8::{UnicodeFonts, BASIC_FONTS, LATIN_FONTS};
use image::{Rgb, RgbImage};

use crate::draw::blend_pixel;

/// Width and height in pixels of one glyph cell at scale 1.
pub const GLYPH: u32 = 8;

fn glyph(c: char) -> [u8; 8] {
    BASIC_FONTS
        .get(c)
        .or_else(|| LATIN_FONTS.get(c))
        .or_else(|| BASIC_FONTS.get('?'))
        .unwrap_or([0; 8])
}

/// Size `(width, height)` in pixels of `text` drawn at `scale` (single line).
pub fn text_size(text: &str, scale: u32) -> (u32, u32) {
    let s = scale.max(1);
    (text.chars().count() as u32 * GLYPH * s, GLYPH * s)
}

/// Where a text anchor sits relative to the string.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Anchor {
    TopLeft,
    TopCenter,
    TopRight,
    CenterLeft,
    Center,
    CenterRight,
    BottomLeft,
}

fn offset(anchor: Anchor, w: f64, h: f64) -> (f64, f64) {
    match anchor {
        Anchor::TopLeft => (0.0, 0.0),
        Anchor::TopCenter => (-w / 2.0, 0.0),
        Anchor::TopRight => (-w, 0.0),
        Anchor::CenterLeft => (0.0, -h / 2.0),
        Anchor::Center => (-w / 2.0, -h / 2.0),
        Anchor::CenterRight => (-w, -h / 2.0),
        Anchor::BottomLeft => (0.0, -h),
    }
}

/// Draws `text` with its `anchor` at `(x, y)`. Clipped to the image.
pub fn draw_text(
    img: &mut RgbImage,
    x: f64,
    y: f64,
    text: &str,
    color: Rgb<u8>,
    scale: u32,
    anchor: Anchor,
) {
    if !(x.is_finite() && y.is_finite()) {
        return;
    }
    let s = scale.max(1) as i64;
    let (w, h) = text_size(text, scale);
    let (dx, dy) = offset(anchor, w as f64, h as f64);
    let (x0, y0) = ((x + dx).round() as i64, (y + dy).round() as i64);
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        let cx = x0 + i as i64 * GLYPH as i64 * s;
        for (row, bits) in g.iter().enumerate() {
            for col in 0..8 {
                // Bit 0 is the leftmost pixel of the row.
                if bits >> col & 1 == 1 {
                    for yy in 0..s {
                        for xx in 0..s {
                            blend_pixel(
                                img,
                                cx + col as i64 * s + xx,
                                y0 + row as i64 * s + yy,
                                color,
                                1.0,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Draws `text` rotated 90° counter-clockwise (reading bottom to top), centred on `(x, y)`:
/// the usual y-axis label.
pub fn draw_text_vertical(
    img: &mut RgbImage,
    x: f64,
    y: f64,
    text: &str,
    color: Rgb<u8>,
    scale: u32,
) {
    let (w, h) = text_size(text, scale);
    if w == 0 {
        return;
    }
    let mut tmp = RgbImage::new(w, h);
    draw_text(
        &mut tmp,
        0.0,
        0.0,
        text,
        Rgb([255, 255, 255]),
        scale,
        Anchor::TopLeft,
    );
    let rot = image::imageops::rotate270(&tmp);
    let (x0, y0) = (
        (x - h as f64 / 2.0).round() as i64,
        (y - w as f64 / 2.0).round() as i64,
    );
    for (px, py, p) in rot.enumerate_pixels() {
        if p.0[0] > 0 {
            blend_pixel(img, x0 + px as i64, y0 + py as i64, color, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_renders_inside_its_cell() {
        let mut img = RgbImage::new(100, 40);
        draw_text(
            &mut img,
            10.0,
            10.0,
            "Car 12",
            Rgb([255, 255, 0]),
            2,
            Anchor::TopLeft,
        );
        let (w, h) = text_size("Car 12", 2);
        assert_eq!((w, h), (96, 16));
        let mut inside = 0;
        for (x, y, p) in img.enumerate_pixels() {
            if p.0[0] > 0 {
                assert!((10..10 + w).contains(&x) && (10..10 + h).contains(&y));
                inside += 1;
            }
        }
        assert!(inside > 100, "{inside}");
    }

    #[test]
    fn vertical_text_is_taller_than_wide() {
        let mut img = RgbImage::new(40, 100);
        draw_text_vertical(&mut img, 20.0, 50.0, "AP", Rgb([255, 255, 255]), 2);
        let lit: Vec<(u32, u32)> = img
            .enumerate_pixels()
            .filter(|(_, _, p)| p.0[0] > 0)
            .map(|(x, y, _)| (x, y))
            .collect();
        let (xmin, xmax) = (lit.iter().map(|p| p.0).min(), lit.iter().map(|p| p.0).max());
        let (ymin, ymax) = (lit.iter().map(|p| p.1).min(), lit.iter().map(|p| p.1).max());
        assert!(ymax.unwrap() - ymin.unwrap() > xmax.unwrap() - xmin.unwrap());
    }

    #[test]
    fn unknown_characters_and_odd_positions_do_not_panic() {
        let mut img = RgbImage::new(10, 10);
        draw_text(
            &mut img,
            -50.0,
            5.0,
            "√漢°",
            Rgb([1, 2, 3]),
            0,
            Anchor::Center,
        );
        draw_text(
            &mut img,
            f64::NAN,
            5.0,
            "x",
            Rgb([1, 2, 3]),
            1,
            Anchor::Center,
        );
    }
}
