//! The optional ROI-mask filter of the official Rope3D tools (`eval_tools/roi_filter.py`).
//!
//! A box (GT or prediction) is kept iff its 2D-box centre `(int((x1+x2)/2), int((y1+y2)/2))`
//! has `x < width`, `200 ≤ y < height` and the mask pixel there is exactly (255, 255, 255).
//! The masks are lossy JPEGs, so the exact-white test is brittle at mask edges, and a
//! different JPEG decoder than PIL's may flip pixels right at the edge. A centre with x < 0
//! (python would index from the right) is dropped here.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use cobev_data::formats::kitti::KittiObject;
use cobev_data::DataError;
use image::RgbImage;

use crate::error::{EvalError, Result};
use crate::labels::FrameLabels;

/// One decoded mask.
#[derive(Debug, Clone)]
pub struct RoiMask {
    img: RgbImage,
}

impl RoiMask {
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = cobev_data::error::read_bytes(path)?;
        let img = image::load_from_memory(&bytes)
            .map_err(|e| DataError::invalid(path, format!("cannot decode ROI mask: {e}")))?
            .to_rgb8();
        Ok(RoiMask { img })
    }

    pub fn from_image(img: RgbImage) -> Self {
        RoiMask { img }
    }

    /// Whether a 2D box passes the filter.
    pub fn keeps(&self, bbox: &[f64; 4]) -> bool {
        // python int() truncates toward zero.
        let cx = ((bbox[0] + bbox[2]) / 2.0).trunc();
        let cy = ((bbox[1] + bbox[3]) / 2.0).trunc();
        let (w, h) = (self.img.width() as f64, self.img.height() as f64);
        if cx >= w || cy >= h || cy < 200.0 || cx < 0.0 {
            return false;
        }
        self.img.get_pixel(cx as u32, cy as u32).0 == [255, 255, 255]
    }
}

/// Where the masks come from.
#[derive(Debug, Clone)]
pub enum RoiMasks {
    /// One mask for every frame.
    Single(RoiMask),
    /// The official `mask/` folder: a frame's mask is the first (sorted) `<key>*.jpg`, with the
    /// key the calib file's first value as written.
    Folder {
        dir: PathBuf,
        cache: HashMap<String, RoiMask>,
    },
}

impl RoiMasks {
    /// A mask image file or a mask folder.
    pub fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            Ok(RoiMasks::Folder {
                dir: path.to_path_buf(),
                cache: HashMap::new(),
            })
        } else {
            Ok(RoiMasks::Single(RoiMask::load(path)?))
        }
    }

    fn mask_for(&mut self, frame: &FrameLabels) -> Result<&RoiMask> {
        match self {
            RoiMasks::Single(m) => Ok(m),
            RoiMasks::Folder { dir, cache } => {
                let key = frame.roi_key.clone().ok_or_else(|| {
                    EvalError::Missing(format!(
                        "frame {}: picking a ROI mask from a folder needs the frame's calib \
                         file (pass --calib DIR)",
                        frame.id
                    ))
                })?;
                if !cache.contains_key(&key) {
                    let rd = std::fs::read_dir(&*dir).map_err(|e| DataError::io(&*dir, e))?;
                    let mut cands: Vec<PathBuf> = rd
                        .filter_map(|e| e.ok())
                        .map(|e| e.path())
                        .filter(|p| {
                            p.file_name()
                                .and_then(|n| n.to_str())
                                .is_some_and(|n| n.starts_with(&key) && n.ends_with(".jpg"))
                        })
                        .collect();
                    cands.sort();
                    let Some(p) = cands.first() else {
                        return Err(EvalError::Missing(format!(
                            "frame {}: no ROI mask `{key}*.jpg` in {}",
                            frame.id,
                            dir.display()
                        )));
                    };
                    cache.insert(key.clone(), RoiMask::load(p)?);
                }
                Ok(&cache[&key])
            }
        }
    }

    /// Filters GT and predictions of every frame; returns how many objects were removed.
    pub fn filter(&mut self, frames: &mut [FrameLabels]) -> Result<usize> {
        let mut removed = 0;
        for f in frames.iter_mut() {
            let mask = self.mask_for(f)?;
            let keep = |v: &mut Vec<KittiObject>| {
                let n = v.len();
                v.retain(|o| mask.keeps(&o.bbox));
                n - v.len()
            };
            let mut gt = std::mem::take(&mut f.gt);
            let mut pred = std::mem::take(&mut f.pred);
            removed += keep(&mut gt) + keep(&mut pred);
            f.gt = gt;
            f.pred = pred;
        }
        Ok(removed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_white_centre_rule() {
        let mut img = RgbImage::from_pixel(400, 300, image::Rgb([0, 0, 0]));
        for y in 200..300 {
            for x in 0..200 {
                img.put_pixel(x, y, image::Rgb([255, 255, 255]));
            }
        }
        img.put_pixel(150, 250, image::Rgb([254, 255, 255]));
        let m = RoiMask::from_image(img);
        assert!(m.keeps(&[100.0, 240.0, 120.0, 260.0]));
        // Centre y = 199.9 → int 199 < 200.
        assert!(!m.keeps(&[100.0, 199.0, 120.0, 200.8]));
        // Not exactly white.
        assert!(!m.keeps(&[140.0, 240.0, 160.0, 260.0]));
        // Outside the image.
        assert!(!m.keeps(&[390.0, 240.0, 420.0, 260.0]));
        // Black region.
        assert!(!m.keeps(&[300.0, 240.0, 320.0, 260.0]));
    }
}
