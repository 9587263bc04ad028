//! Image files, decoded by **content**, never by extension: the Rope3D demo frame is PNG data
//! under a `.jpg` name, and exports re-encode images freely. Every error names the file.
//! See `data-specs/README.md` (images).

use std::io::Cursor;
use std::path::Path;

use image::{ImageFormat, ImageReader, RgbImage};

use crate::error::{check_regular_file, read_bytes, write_atomic, DataError, Result};

fn reader(path: &Path) -> Result<ImageReader<std::io::BufReader<std::fs::File>>> {
    check_regular_file(path)?;
    ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))
}

fn unknown_format(path: &Path) -> DataError {
    DataError::invalid(
        path,
        "not an image: the content is neither PNG nor JPEG (images are recognised by content)",
    )
}

/// Decodes an image file to 8-bit RGB (grey, alpha and 16-bit images are converted).
pub fn read_rgb(path: impl AsRef<Path>) -> Result<RgbImage> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    decode_rgb(&bytes, path)
}

/// Decodes image bytes already in memory; `path` only names the source in errors. The format
/// comes from the content alone. A JPEG must end its last scan with an end-of-image marker:
/// the decoder fills a truncated file with grey instead of failing, which would silently train
/// on half-missing images.
pub fn decode_rgb(bytes: &[u8], path: impl AsRef<Path>) -> Result<RgbImage> {
    let path = path.as_ref();
    let format = image::guess_format(bytes).map_err(|_| unknown_format(path))?;
    if format == ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        return Err(DataError::invalid(
            path,
            "corrupt image: truncated JPEG (no end-of-image marker after the last scan)",
        ));
    }
    image::load_from_memory_with_format(bytes, format)
        .map(|i| i.into_rgb8())
        .map_err(|e| DataError::invalid(path, format!("corrupt image: {e}")))
}

/// Whether an EOI marker (FF D9) follows the last start-of-scan marker (FF DA). Neither byte
/// pair can occur inside entropy-coded data (0xFF is stuffed there), so the last SOS belongs
/// to the main image even when an EXIF thumbnail precedes it.
fn jpeg_is_complete(b: &[u8]) -> bool {
    let last = |m: u8| b.windows(2).rposition(|w| w[0] == 0xFF && w[1] == m);
    match (last(0xDA), last(0xD9)) {
        (Some(sos), Some(eoi)) => eoi > sos,
        _ => false,
    }
}

/// Width and height from the image header only (no pixel decoding).
pub fn image_size(path: impl AsRef<Path>) -> Result<(u32, u32)> {
    let path = path.as_ref();
    let r = reader(path)?;
    if r.format().is_none() {
        return Err(unknown_format(path));
    }
    r.into_dimensions()
        .map_err(|e| DataError::invalid(path, format!("unreadable image header: {e}")))
}

/// Encoding chosen by [`write_rgb`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Png,
    /// JPEG with a quality in 1..=100.
    Jpeg(u8),
}

impl Encoding {
    /// PNG for `.png`, JPEG quality 95 for `.jpg`/`.jpeg` (case-insensitive); `None` otherwise.
    pub fn from_extension(path: &Path) -> Option<Encoding> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "png" => Some(Encoding::Png),
            "jpg" | "jpeg" => Some(Encoding::Jpeg(95)),
            _ => None,
        }
    }
}

/// Encodes an image to bytes.
pub fn encode_rgb(img: &RgbImage, enc: Encoding, path: impl AsRef<Path>) -> Result<Vec<u8>> {
    let path = path.as_ref();
    let mut buf = Cursor::new(Vec::new());
    let res = match enc {
        Encoding::Png => img.write_to(&mut buf, ImageFormat::Png),
        Encoding::Jpeg(q) => {
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, q.clamp(1, 100))
                .encode_image(img)
        }
    };
    res.map_err(|e| DataError::invalid(path, format!("cannot encode image: {e}")))?;
    Ok(buf.into_inner())
}

/// Writes an image atomically, encoded as the extension says (`.png`, `.jpg`, `.jpeg`).
pub fn write_rgb(path: impl AsRef<Path>, img: &RgbImage) -> Result<()> {
    let path = path.as_ref();
    let enc = Encoding::from_extension(path).ok_or_else(|| {
        DataError::invalid(
            path,
            "unsupported image extension (use .png, .jpg or .jpeg)",
        )
    })?;
    write_rgb_as(path, img, enc)
}

/// Writes an image atomically with an explicit encoding, whatever the extension.
pub fn write_rgb_as(path: impl AsRef<Path>, img: &RgbImage, enc: Encoding) -> Result<()> {
    let path = path.as_ref();
    write_atomic(path, &encode_rgb(img, enc, path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 128]))
    }

    #[test]
    fn png_round_trip_is_exact_and_content_wins_over_extension() {
        let dir = tempfile::tempdir().unwrap();
        let img = gradient(33, 17);
        // PNG bytes under a .jpg name, as in the Rope3D demo.
        let p = dir.path().join("a.jpg");
        write_rgb_as(&p, &img, Encoding::Png).unwrap();
        assert_eq!(image_size(&p).unwrap(), (33, 17));
        assert_eq!(read_rgb(&p).unwrap(), img);
    }

    #[test]
    fn jpeg_round_trip_is_close() {
        let dir = tempfile::tempdir().unwrap();
        let img = gradient(40, 24);
        let p = dir.path().join("b.jpg");
        write_rgb(&p, &img).unwrap();
        let back = read_rgb(&p).unwrap();
        assert_eq!(back.dimensions(), (40, 24));
        let err: f64 = img
            .as_raw()
            .iter()
            .zip(back.as_raw())
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / img.as_raw().len() as f64;
        assert!(err < 4.0, "mean abs error {err}");
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.png");
        assert!(read_rgb(&missing)
            .unwrap_err()
            .to_string()
            .contains("missing.png"));
        let junk = dir.path().join("junk.jpg");
        std::fs::write(&junk, b"hello, not an image").unwrap();
        let e = read_rgb(&junk).unwrap_err().to_string();
        assert!(e.contains("junk.jpg") && e.contains("not an image"), "{e}");
        let junk = dir.path().join("junk.dat");
        std::fs::write(&junk, b"hello, not an image").unwrap();
        let e = image_size(&junk).unwrap_err().to_string();
        assert!(e.contains("junk.dat") && e.contains("not an image"), "{e}");
        assert!(write_rgb(dir.path().join("x.bmp"), &gradient(2, 2)).is_err());
    }
}
