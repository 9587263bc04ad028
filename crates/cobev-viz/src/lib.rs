//! Small, dependency-light drawing for the PNGs cobev writes: image overlays of projected 3D
//! boxes ([`box3d`]), bird's-eye-view plots ([`bev`]), line plots with a secondary bar axis
//! ([`plot`]), whole-frame overlay + BEV panels ([`overlay`]), and the raster primitives and bitmap text they are built from ([`draw`],
//! [`text`], [`color`]).
//!
//! Everything draws on an [`image::RgbImage`] and clips to it; no function panics on points far
//! outside the image or on NaN. PNGs are written atomically through
//! [`cobev_data::error::write_atomic`].

pub mod bev;
pub mod box3d;
pub mod color;
pub mod draw;
pub mod overlay;
pub mod plot;
pub mod text;

use std::path::Path;

pub use bev::{BevBox, BevCamera, BevPlot, BoxKind};
pub use box3d::{draw_box3d, draw_cam_box, draw_ego_box, draw_tag, BoxStyle};
pub use color::class_color;
pub use draw::Stroke;
pub use image::{Rgb, RgbImage};
pub use overlay::{draw_frame_boxes, frame_bev, inspect_panel, sample_boxes, FrameBox};
pub use plot::{LinePlot, Series};
pub use text::{draw_text, Anchor};

/// Encodes an image as PNG bytes.
pub fn encode_png(img: &RgbImage) -> image::ImageResult<Vec<u8>> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )?;
    Ok(bytes)
}

/// Writes an image as a PNG, atomically (temporary file then rename); parent folders are created.
pub fn save_png(img: &RgbImage, path: impl AsRef<Path>) -> cobev_data::Result<()> {
    let path = path.as_ref();
    let bytes = encode_png(img)
        .map_err(|e| cobev_data::DataError::invalid(path, format!("PNG encoding failed: {e}")))?;
    cobev_data::error::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut img = RgbImage::new(30, 20);
        img.put_pixel(3, 4, Rgb([1, 2, 3]));
        let p = dir.path().join("a/b.png");
        save_png(&img, &p).unwrap();
        assert_eq!(image::open(&p).unwrap().to_rgb8(), img);
        // No temporary file is left beside it.
        assert_eq!(std::fs::read_dir(p.parent().unwrap()).unwrap().count(), 1);
    }
}
