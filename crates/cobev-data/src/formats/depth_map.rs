//! Dense depth maps (`depth/{id}.png`): camera depth per pixel, the KITTI depth benchmark's
//! encoding — a 16-bit greyscale PNG whose value is `round(depth · 256)`, 0 where the pixel
//! has no depth (sky, or beyond 255.99 m). Depth is along the optical axis (camera z), for the
//! ray through the pixel's centre `(x + 0.5, y + 0.5)` in the intrinsics' pixel coordinates.
//! Spec: `data-specs/synthetic.md` (depth maps) and `data-specs/README.md`.
//!
//! The lifting supervision reads a depth map as 3D points in the ego frame
//! ([`DepthMap::ego_points`]), the form LiDAR points already have, so both sources go through
//! the same projection, augmentation and perturbation code.

use std::io::Cursor;
use std::path::Path;

use image::{ImageBuffer, ImageFormat, Luma};

use crate::error::{write_atomic, DataError, Result};
use crate::frames::{transform_point, CameraCalib, Vec3};

/// Metres per unit of the stored value's reciprocal: value = round(depth · 256).
pub const DEPTH_SCALE: f64 = 256.0;

/// A decoded depth map: `depth[y · width + x]` in metres, `NaN` where there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub depth: Vec<f32>,
}

impl DepthMap {
    /// The depth of pixel (x, y), if any.
    pub fn at(&self, x: u32, y: u32) -> Option<f32> {
        let d = *self.depth.get((y * self.width + x) as usize)?;
        d.is_finite().then_some(d)
    }

    /// Pixels with a depth.
    pub fn valid(&self) -> usize {
        self.depth.iter().filter(|d| d.is_finite()).count()
    }

    /// The 3D points the map describes, in the ego frame of `calib` (one per pixel with a
    /// depth, taking every `stride`-th pixel on both axes). `calib` must be the map's camera at
    /// the map's resolution (its size must be the map's); `path` names the map in errors.
    pub fn ego_points(
        &self,
        calib: &CameraCalib,
        stride: u32,
        path: &Path,
    ) -> Result<Vec<[f32; 3]>> {
        let (fx, fy, cx, cy) = (calib.fx(), calib.fy(), calib.cx(), calib.cy());
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(DataError::invalid(
                path,
                format!("depth map: intrinsics fx = {fx}, fy = {fy} cannot unproject"),
            ));
        }
        if calib.image_size != (self.width, self.height) {
            return Err(DataError::invalid(
                path,
                format!(
                    "depth map of {}×{} pixels for a {}×{} image",
                    self.width, self.height, calib.image_size.0, calib.image_size.1
                ),
            ));
        }
        let stride = stride.max(1);
        let c2e = calib.cam2ego;
        let mut out = Vec::with_capacity(self.valid() / (stride * stride) as usize + 1);
        for y in (0..self.height).step_by(stride as usize) {
            for x in (0..self.width).step_by(stride as usize) {
                let Some(d) = self.at(x, y) else { continue };
                let d = d as f64;
                let pc = Vec3::new(
                    (x as f64 + 0.5 - cx) / fx * d,
                    (y as f64 + 0.5 - cy) / fy * d,
                    d,
                );
                let p = transform_point(&c2e, &pc);
                out.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
        Ok(out)
    }
}

/// The stored value of a depth (0 = none).
pub fn encode_depth(d: f32) -> u16 {
    if !(d.is_finite() && d > 0.0) {
        return 0;
    }
    let v = (d as f64 * DEPTH_SCALE).round();
    if v >= 1.0 && v <= u16::MAX as f64 {
        v as u16
    } else {
        0
    }
}

/// Writes a depth map (`depth` in metres, row-major, non-finite or ≤ 0 = none) atomically.
pub fn write_depth_png(
    path: impl AsRef<Path>,
    width: u32,
    height: u32,
    depth: &[f32],
) -> Result<()> {
    let path = path.as_ref();
    if depth.len() != (width as usize) * (height as usize) {
        return Err(DataError::invalid(
            path,
            format!(
                "depth map of {} values for {width}×{height} pixels",
                depth.len()
            ),
        ));
    }
    let data: Vec<u16> = depth.iter().map(|&d| encode_depth(d)).collect();
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(width, height, data)
        .ok_or_else(|| DataError::invalid(path, "depth map buffer size"))?;
    let mut buf = Cursor::new(Vec::new());
    img.write_to(&mut buf, ImageFormat::Png)
        .map_err(|e| DataError::invalid(path, format!("cannot encode depth map: {e}")))?;
    write_atomic(path, &buf.into_inner())
}

/// Reads a depth map written by [`write_depth_png`] (or any 16-bit greyscale PNG in the KITTI
/// depth encoding). An 8-bit or colour PNG is an error: it cannot hold the encoding.
pub fn read_depth_png(path: impl AsRef<Path>) -> Result<DepthMap> {
    let path = path.as_ref();
    let bytes = crate::error::read_bytes(path)?;
    if image::guess_format(&bytes).ok() != Some(ImageFormat::Png) {
        return Err(DataError::invalid(path, "depth map: not a PNG file"));
    }
    let img = image::load_from_memory_with_format(&bytes, ImageFormat::Png)
        .map_err(|e| DataError::invalid(path, format!("corrupt depth map: {e}")))?;
    let image::DynamicImage::ImageLuma16(g) = img else {
        return Err(DataError::invalid(
            path,
            format!(
                "depth map: {:?} pixels; expected 16-bit greyscale (value = depth · 256)",
                img.color()
            ),
        ));
    };
    let (width, height) = g.dimensions();
    let depth = g
        .into_raw()
        .into_iter()
        .map(|v| {
            if v == 0 {
                f32::NAN
            } else {
                (v as f64 / DEPTH_SCALE) as f32
            }
        })
        .collect();
    Ok(DepthMap {
        width,
        height,
        depth,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::Mat4;
    use nalgebra::Matrix3;

    #[test]
    fn round_trip_keeps_depth_to_the_encoding_step_and_marks_missing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        let depth = vec![1.0, 12.3456, f32::INFINITY, 0.0, 255.99, 300.0];
        write_depth_png(&p, 3, 2, &depth).unwrap();
        let m = read_depth_png(&p).unwrap();
        assert_eq!((m.width, m.height), (3, 2));
        assert_eq!(m.at(0, 0), Some(1.0));
        assert!((m.at(1, 0).unwrap() - 12.3456).abs() <= 0.5 / 256.0 + 1e-6);
        assert_eq!(m.at(2, 0), None);
        assert_eq!(m.at(0, 1), None);
        assert!((m.at(1, 1).unwrap() - 255.99).abs() < 0.01);
        assert_eq!(m.at(2, 1), None, "beyond 255.99 m is not representable");
        assert_eq!(m.valid(), 3);
        assert!(write_depth_png(&p, 4, 2, &depth).is_err());
    }

    #[test]
    fn eight_bit_and_non_png_files_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb.png");
        crate::formats::image_io::write_rgb(&p, &image::RgbImage::new(2, 2)).unwrap();
        let e = read_depth_png(&p).unwrap_err().to_string();
        assert!(e.contains("rgb.png") && e.contains("16-bit"), "{e}");
        let q = dir.path().join("junk.png");
        std::fs::write(&q, b"not a png").unwrap();
        let e = read_depth_png(&q).unwrap_err().to_string();
        assert!(e.contains("junk.png"), "{e}");
    }

    #[test]
    fn ego_points_unproject_pixel_centres_at_their_depth() {
        let k = Matrix3::new(100.0, 0.0, 20.0, 0.0, 110.0, 10.0, 0.0, 0.0, 1.0);
        let mut c2e = Mat4::identity();
        c2e[(0, 3)] = 1.0;
        let calib = CameraCalib {
            k,
            cam2ego: c2e,
            image_size: (4, 2),
        };
        let mut depth = vec![f32::NAN; 8];
        depth[5] = 10.0; // (x 1, y 1)
        let m = DepthMap {
            width: 4,
            height: 2,
            depth,
        };
        let pts = m.ego_points(&calib, 1, Path::new("d.png")).unwrap();
        assert_eq!(pts.len(), 1);
        let p = pts[0];
        assert!((p[0] - (1.0 + (1.5 - 20.0) / 100.0 * 10.0) as f32).abs() < 1e-5);
        assert!((p[1] - ((1.5 - 10.0) / 110.0 * 10.0) as f32).abs() < 1e-5);
        assert!((p[2] - 10.0).abs() < 1e-6);
        // It projects back onto the pixel centre.
        let back = calib
            .project_ego(&Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .unwrap();
        assert!((back.x - 1.5).abs() < 1e-4 && (back.y - 1.5).abs() < 1e-4);
    }
}
