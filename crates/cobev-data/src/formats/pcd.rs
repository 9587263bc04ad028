//! Point clouds: PCD v0.7 (`DATA ascii`, `binary` and `binary_compressed` read; `ascii` and
//! `binary` written) and KITTI `velodyne/*.bin` (float32 x y z intensity, little-endian).
//! See `data-specs/pcd.md`.
//!
//! Points are `[x, y, z, intensity]` as `f32`, in the frame of the file (for DAIR-V2X-I the
//! virtual-LiDAR frame, which is the ego frame). A PCD without an `intensity` (or `i`) field
//! reads with intensity 0; one without x, y or z is an error. Points with a non-finite x, y or
//! z (PCD's marker for "no return" in organised clouds) are dropped.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{read_bytes, write_atomic, DataError, Result};
use crate::frames::Point;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    F32,
    F64,
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
}

impl Scalar {
    fn from_type_size(t: &str, size: usize) -> Option<Scalar> {
        Some(match (t, size) {
            ("F", 4) => Scalar::F32,
            ("F", 8) => Scalar::F64,
            ("U", 1) => Scalar::U8,
            ("U", 2) => Scalar::U16,
            ("U", 4) => Scalar::U32,
            ("U", 8) => Scalar::U64,
            ("I", 1) => Scalar::I8,
            ("I", 2) => Scalar::I16,
            ("I", 4) => Scalar::I32,
            ("I", 8) => Scalar::I64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::U8 | Scalar::I8 => 1,
            Scalar::U16 | Scalar::I16 => 2,
            Scalar::F32 | Scalar::U32 | Scalar::I32 => 4,
            Scalar::F64 | Scalar::U64 | Scalar::I64 => 8,
        }
    }

    /// Little-endian value at the start of `b` (which holds at least `size()` bytes).
    fn read(self, b: &[u8]) -> f64 {
        let a = |n: usize| -> [u8; 8] {
            let mut x = [0u8; 8];
            x[..n].copy_from_slice(&b[..n]);
            x
        };
        match self {
            Scalar::F32 => f32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
            Scalar::F64 => f64::from_le_bytes(a(8)),
            Scalar::U8 => b[0] as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U32 => u32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
            Scalar::U64 => u64::from_le_bytes(a(8)) as f64,
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes(b[..4].try_into().unwrap()) as f64,
            Scalar::I64 => i64::from_le_bytes(a(8)) as f64,
        }
    }
}

/// Storage of the data section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcdData {
    Ascii,
    Binary,
    BinaryCompressed,
}

/// The parsed header of a PCD file.
#[derive(Debug, Clone, PartialEq)]
pub struct PcdHeader {
    pub fields: Vec<String>,
    pub counts: Vec<usize>,
    pub width: usize,
    pub height: usize,
    pub points: usize,
    pub data: PcdData,
    scalars: Vec<Scalar>,
}

/// Largest point a header may declare (all fields with their COUNTs), bytes. Real clouds have
/// 16–48; the bound keeps every per-point table small whatever the header says.
pub const MAX_POINT_BYTES: usize = 1 << 16;

impl PcdHeader {
    /// Bytes per point in the binary layout.
    pub fn point_size(&self) -> usize {
        self.scalars
            .iter()
            .zip(&self.counts)
            .map(|(s, c)| s.size() * c)
            .sum()
    }

    /// Index of the first scalar (among all COUNT-expanded scalars) and the type of a field.
    fn locate(&self, name: &str) -> Option<(usize, Scalar)> {
        let mut off = 0;
        for ((f, s), c) in self.fields.iter().zip(&self.scalars).zip(&self.counts) {
            if f == name {
                return Some((off, *s));
            }
            off += c;
        }
        None
    }
}

/// Parses the header; returns it and the byte offset of the data section.
fn parse_header(bytes: &[u8], path: &Path) -> Result<(PcdHeader, usize)> {
    let mut pos = 0;
    let mut line_no = 0;
    let mut fields: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let (mut width, mut height, mut points) = (None, None, None);
    loop {
        if pos >= bytes.len() {
            return Err(DataError::invalid(
                path,
                "bad PCD header: no DATA line before the end of the file",
            ));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |e| pos + e);
        line_no += 1;
        let line = std::str::from_utf8(&bytes[pos..end])
            .map_err(|_| DataError::parse(path, line_no, "bad PCD header: line is not text"))?;
        pos = (end + 1).min(bytes.len());
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut toks = line.split_whitespace();
        let key = toks.next().unwrap_or("");
        let rest: Vec<&str> = toks.collect();
        let bad = |msg: String| DataError::parse(path, line_no, format!("bad PCD header: {msg}"));
        let ints = |what: &str| -> Result<Vec<usize>> {
            rest.iter()
                .map(|t| {
                    t.parse::<usize>()
                        .map_err(|_| bad(format!("{what}: `{t}` is not a non-negative integer")))
                })
                .collect()
        };
        let one = |what: &str| -> Result<usize> {
            match ints(what)?.as_slice() {
                [v] => Ok(*v),
                _ => Err(bad(format!("{what} needs one value"))),
            }
        };
        match key {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => fields = Some(rest.iter().map(|s| s.to_string()).collect()),
            "SIZE" => sizes = Some(ints("SIZE")?),
            "TYPE" => types = Some(rest.iter().map(|s| s.to_string()).collect()),
            "COUNT" => counts = Some(ints("COUNT")?),
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                let data = match rest.first().copied() {
                    Some("ascii") => PcdData::Ascii,
                    Some("binary") => PcdData::Binary,
                    Some("binary_compressed") => PcdData::BinaryCompressed,
                    other => {
                        return Err(bad(format!(
                            "DATA must be ascii, binary or binary_compressed, found `{}`",
                            other.unwrap_or("")
                        )))
                    }
                };
                let fields = fields.ok_or_else(|| bad("no FIELDS line".into()))?;
                let n = fields.len();
                let sizes = sizes.ok_or_else(|| bad("no SIZE line".into()))?;
                let types = types.ok_or_else(|| bad("no TYPE line".into()))?;
                let counts = counts.unwrap_or_else(|| vec![1; n]);
                if let Some((f, c)) = fields.iter().zip(&counts).find(|(_, &c)| c == 0) {
                    return Err(bad(format!("field `{f}`: COUNT {c} (must be at least 1)")));
                }
                if sizes.len() != n || types.len() != n || counts.len() != n {
                    return Err(bad(format!(
                        "FIELDS has {n} entries but SIZE {}, TYPE {}, COUNT {}",
                        sizes.len(),
                        types.len(),
                        counts.len()
                    )));
                }
                let scalars = types
                    .iter()
                    .zip(&sizes)
                    .zip(&fields)
                    .map(|((t, s), f)| {
                        Scalar::from_type_size(t, *s).ok_or_else(|| {
                            bad(format!("field `{f}`: TYPE {t} SIZE {s} unsupported"))
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                // Checked: a header is untrusted, and WIDTH × HEIGHT or the point size may
                // overflow (the data length is checked against them before any allocation).
                let mut point_size = 0usize;
                for ((s, c), f) in scalars.iter().zip(&counts).zip(&fields) {
                    point_size = s
                        .size()
                        .checked_mul(*c)
                        .and_then(|b| point_size.checked_add(b))
                        .filter(|&b| b <= MAX_POINT_BYTES)
                        .ok_or_else(|| {
                            bad(format!(
                                "field `{f}`: COUNT {c} makes a point larger than \
                                 {MAX_POINT_BYTES} bytes"
                            ))
                        })?;
                }
                let width = width.ok_or_else(|| bad("no WIDTH line".into()))?;
                let height = height.unwrap_or(1);
                let wh = width
                    .checked_mul(height)
                    .ok_or_else(|| bad(format!("WIDTH {width} × HEIGHT {height} overflows")))?;
                let points = points.unwrap_or(wh);
                if points != wh {
                    return Err(bad(format!(
                        "POINTS {points} ≠ WIDTH {width} × HEIGHT {height}"
                    )));
                }
                let h = PcdHeader {
                    fields,
                    counts,
                    width,
                    height,
                    points,
                    data,
                    scalars,
                };
                for f in ["x", "y", "z"] {
                    if h.locate(f).is_none() {
                        return Err(DataError::invalid(
                            path,
                            format!(
                                "PCD has no `{f}` field (fields: {}); x, y and z are required",
                                h.fields.join(" ")
                            ),
                        ));
                    }
                }
                return Ok((h, pos));
            }
            other => return Err(bad(format!("unknown header key `{other}`"))),
        }
    }
}

/// Largest expansion of LZF: a 3-byte back-reference copies up to 264 bytes.
const LZF_MAX_RATIO: usize = 88;

/// LZF decompression (liblzf's format, used by PCL's `binary_compressed`).
pub fn lzf_decompress(input: &[u8], out_len: usize) -> std::result::Result<Vec<u8>, String> {
    if out_len > input.len().saturating_mul(LZF_MAX_RATIO) {
        return Err(format!(
            "{} compressed bytes cannot expand to the announced {out_len}",
            input.len()
        ));
    }
    let mut out: Vec<u8> = Vec::new();
    out.try_reserve_exact(out_len)
        .map_err(|e| format!("cannot allocate {out_len} bytes: {e}"))?;
    let mut ip = 0;
    while ip < input.len() {
        let ctrl = input[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            let len = ctrl + 1;
            if ip + len > input.len() {
                return Err("literal run past the end of the input".into());
            }
            out.extend_from_slice(&input[ip..ip + len]);
            ip += len;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += *input.get(ip).ok_or("truncated back-reference")? as usize;
                ip += 1;
            }
            let lo = *input.get(ip).ok_or("truncated back-reference")? as usize;
            ip += 1;
            let back = ((ctrl & 0x1f) << 8) + lo + 1;
            if back > out.len() {
                return Err("back-reference before the start of the output".into());
            }
            let start = out.len() - back;
            for k in 0..len + 2 {
                let b = out[start + k];
                out.push(b);
            }
        }
        if out.len() > out_len {
            return Err("output longer than announced".into());
        }
    }
    if out.len() != out_len {
        return Err(format!(
            "decompressed {} bytes, header announced {out_len}",
            out.len()
        ));
    }
    Ok(out)
}

fn intensity_field(h: &PcdHeader) -> Option<(usize, Scalar)> {
    h.locate("intensity").or_else(|| h.locate("i"))
}

fn push_point(out: &mut Vec<Point>, x: f64, y: f64, z: f64, i: f64) {
    if x.is_finite() && y.is_finite() && z.is_finite() {
        out.push([x as f32, y as f32, z as f32, i as f32]);
    }
}

/// Parses PCD bytes; `path` names the source in errors.
pub fn parse_pcd(bytes: &[u8], path: impl AsRef<Path>) -> Result<Vec<Point>> {
    let path = path.as_ref();
    let (h, data_at) = parse_header(bytes, path)?;
    let field = |f: &str| {
        h.locate(f).ok_or_else(|| {
            DataError::invalid(
                path,
                format!("PCD has no `{f}` field; x, y and z are required"),
            )
        })
    };
    let (xo, xs) = field("x")?;
    let (yo, ys) = field("y")?;
    let (zo, zs) = field("z")?;
    let inten = intensity_field(&h);
    let data = &bytes[data_at..];
    // Bounded by MAX_POINT_BYTES (every scalar is at least one byte).
    let n_scalars: usize = h.counts.iter().sum();
    let ps = h.point_size();
    // What the header announces is checked against what the file can hold before anything is
    // allocated: an ascii point takes at least one character per value, a binary point `ps`
    // bytes, and LZF expands at most ~88× (a 3-byte back-reference yields 264 bytes).
    let fits = match h.data {
        PcdData::Ascii => h
            .points
            .checked_mul(n_scalars)
            .is_some_and(|b| b <= data.len()),
        PcdData::Binary => h.points.checked_mul(ps).is_some_and(|b| b <= data.len()),
        PcdData::BinaryCompressed => h
            .points
            .checked_mul(ps)
            .is_some_and(|b| b <= data.len().saturating_mul(LZF_MAX_RATIO)),
    };
    if !fits {
        return Err(DataError::invalid(
            path,
            format!(
                "data truncated: the header announces {} points of {ps} bytes, more than the \
                 {} bytes of data (DATA {}) can hold",
                h.points,
                data.len(),
                match h.data {
                    PcdData::Ascii => "ascii",
                    PcdData::Binary => "binary",
                    PcdData::BinaryCompressed => "binary_compressed",
                }
            ),
        ));
    }
    let mut out = Vec::new();
    out.try_reserve_exact(h.points).map_err(|e| {
        DataError::invalid(path, format!("cannot allocate {} points: {e}", h.points))
    })?;
    match h.data {
        PcdData::Ascii => {
            let text = std::str::from_utf8(data)
                .map_err(|_| DataError::invalid(path, "DATA ascii section is not text"))?;
            let header_lines = bytes[..data_at].iter().filter(|&&b| b == b'\n').count();
            let mut n = 0;
            for (k, raw) in text.lines().enumerate() {
                let line = header_lines + k + 1;
                let toks: Vec<&str> = raw.split_whitespace().collect();
                if toks.is_empty() {
                    continue;
                }
                if toks.len() != n_scalars {
                    return Err(DataError::parse(
                        path,
                        line,
                        format!("expected {n_scalars} values, found {}", toks.len()),
                    ));
                }
                // ASCII PCD writes "nan" for missing points: parse without rejecting it here.
                let v = |i: usize, f: &str| -> Result<f64> {
                    toks[i].parse::<f64>().map_err(|_| {
                        DataError::parse(
                            path,
                            line,
                            format!("field `{f}`: `{}` is not a number", toks[i]),
                        )
                    })
                };
                let i = match inten {
                    Some((o, _)) => v(o, "intensity")?,
                    None => 0.0,
                };
                push_point(&mut out, v(xo, "x")?, v(yo, "y")?, v(zo, "z")?, i);
                n += 1;
            }
            if n != h.points {
                return Err(DataError::invalid(
                    path,
                    format!("header announces {} points, data has {n}", h.points),
                ));
            }
        }
        PcdData::Binary => {
            let need = ps * h.points;
            if data.len() < need {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "binary data truncated: {} bytes for {} points of {ps} bytes",
                        data.len(),
                        h.points
                    ),
                ));
            }
            // Byte offset of each COUNT-expanded scalar within a point.
            let mut offs = Vec::with_capacity(n_scalars);
            let mut o = 0;
            for (s, c) in h.scalars.iter().zip(&h.counts) {
                for _ in 0..*c {
                    offs.push(o);
                    o += s.size();
                }
            }
            for row in data[..need].chunks_exact(ps) {
                let get = |(k, s): (usize, Scalar)| s.read(&row[offs[k]..]);
                let i = inten.map_or(0.0, get);
                push_point(&mut out, get((xo, xs)), get((yo, ys)), get((zo, zs)), i);
            }
        }
        PcdData::BinaryCompressed => {
            if data.len() < 8 {
                return Err(DataError::invalid(path, "binary_compressed data truncated"));
            }
            let word =
                |k: usize| u32::from_le_bytes([data[k], data[k + 1], data[k + 2], data[k + 3]]);
            let csize = word(0) as usize;
            let usize_ = word(4) as usize;
            if usize_ != ps * h.points {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "binary_compressed: uncompressed size {usize_} ≠ {} points × {ps} bytes",
                        h.points
                    ),
                ));
            }
            let comp = data
                .get(8..8 + csize)
                .ok_or_else(|| DataError::invalid(path, "binary_compressed data truncated"))?;
            let raw = lzf_decompress(comp, usize_)
                .map_err(|e| DataError::invalid(path, format!("binary_compressed: {e}")))?;
            // Column layout: all values of field 0 (with its COUNT), then field 1, …
            let mut col_start = Vec::with_capacity(n_scalars);
            let mut col_size = Vec::with_capacity(n_scalars);
            let mut o = 0;
            for (s, c) in h.scalars.iter().zip(&h.counts) {
                for _ in 0..*c {
                    col_start.push(o);
                    col_size.push(s.size());
                    o += s.size() * h.points;
                }
            }
            for p in 0..h.points {
                let get = |(k, s): (usize, Scalar)| s.read(&raw[col_start[k] + p * col_size[k]..]);
                let i = inten.map_or(0.0, get);
                push_point(&mut out, get((xo, xs)), get((yo, ys)), get((zo, zs)), i);
            }
        }
    }
    Ok(out)
}

/// Reads a PCD file.
pub fn read_pcd(path: impl AsRef<Path>) -> Result<Vec<Point>> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    parse_pcd(&bytes, path)
}

/// Reads the header of a PCD file.
pub fn read_pcd_header(path: impl AsRef<Path>) -> Result<PcdHeader> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    Ok(parse_header(&bytes, path)?.0)
}

/// Encoding of [`write_pcd`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PcdEncoding {
    /// Text, one point per line, shortest round-trip `f32` formatting.
    Ascii,
    /// Little-endian float32 rows.
    #[default]
    Binary,
}

/// Formats a PCD v0.7 file with fields `x y z intensity` (F 4), an unorganised cloud
/// (HEIGHT 1) and the identity viewpoint.
pub fn format_pcd(points: &[Point], enc: PcdEncoding) -> Vec<u8> {
    let n = points.len();
    let mut s = String::new();
    s.push_str("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n");
    s.push_str("FIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n");
    writeln!(
        s,
        "WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}"
    )
    .unwrap();
    match enc {
        PcdEncoding::Ascii => {
            s.push_str("DATA ascii\n");
            for p in points {
                writeln!(s, "{} {} {} {}", p[0], p[1], p[2], p[3]).unwrap();
            }
            s.into_bytes()
        }
        PcdEncoding::Binary => {
            s.push_str("DATA binary\n");
            let mut b = s.into_bytes();
            b.reserve(n * 16);
            for p in points {
                for v in p {
                    b.extend_from_slice(&v.to_le_bytes());
                }
            }
            b
        }
    }
}

/// Writes a PCD file atomically.
pub fn write_pcd(path: impl AsRef<Path>, points: &[Point], enc: PcdEncoding) -> Result<()> {
    write_atomic(path, &format_pcd(points, enc))
}

/// Reads a KITTI `velodyne/*.bin` file (float32 x y z intensity rows).
pub fn read_bin(path: impl AsRef<Path>) -> Result<Vec<Point>> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    if bytes.len() % 16 != 0 {
        return Err(DataError::invalid(
            path,
            format!(
                "size {} is not a multiple of 16 bytes (4 float32 per point)",
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().unwrap());
            [f(0), f(1), f(2), f(3)]
        })
        .collect())
}

/// Writes a KITTI `.bin` file atomically.
pub fn write_bin(path: impl AsRef<Path>, points: &[Point]) -> Result<()> {
    let mut b = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomic(path, &b)
}

/// Reads a point cloud of either format, recognised by content (a PCD header starts with a
/// `#` comment, `VERSION` or `FIELDS`; anything else is read as `.bin`).
pub fn read_points(path: impl AsRef<Path>) -> Result<Vec<Point>> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    let head = &bytes[..bytes.len().min(16)];
    if head.starts_with(b"#") || head.starts_with(b"VERSION") || head.starts_with(b"FIELDS") {
        parse_pcd(&bytes, path)
    } else {
        read_bin(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<Point> {
        vec![
            [1.5, -2.25, 0.125, 0.5],
            [100.123_45, 3.0e-5, -7.0, 1.0],
            [0.0, 0.0, 0.0, 0.0],
        ]
    }

    #[test]
    fn lzf_literals_and_back_references() {
        // "abc" literal, then a 6-byte back-reference 3 bytes back: "abcabcabc".
        let data = [2u8, b'a', b'b', b'c', 0x80, 2];
        assert_eq!(lzf_decompress(&data, 9).unwrap(), b"abcabcabc");
        // A long back-reference (len field 7 + extension byte).
        let data = [0u8, b'z', 0xE0, 3, 0];
        assert_eq!(lzf_decompress(&data, 13).unwrap(), vec![b'z'; 13]);
        assert!(lzf_decompress(&[0x80, 5], 2).is_err());
        assert!(lzf_decompress(&[5, 1, 2], 6).is_err());
    }

    #[test]
    fn binary_compressed_reads() {
        // Two points, fields x y z (F4) intensity (U1): column-major after LZF.
        let pts = [[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let mut raw = Vec::new();
        for c in 0..3 {
            for p in &pts {
                raw.extend_from_slice(&p[c].to_le_bytes());
            }
        }
        raw.extend_from_slice(&[7u8, 9u8]);
        // Literal-only LZF stream.
        let mut comp = Vec::new();
        for chunk in raw.chunks(32) {
            comp.push((chunk.len() - 1) as u8);
            comp.extend_from_slice(chunk);
        }
        let mut b = b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary_compressed\n".to_vec();
        b.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        b.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        b.extend_from_slice(&comp);
        let got = parse_pcd(&b, "c.pcd").unwrap();
        assert_eq!(got, vec![[1.0, 2.0, 3.0, 7.0], [4.0, 5.0, 6.0, 9.0]]);
    }

    #[test]
    fn other_field_sets() {
        // Extra fields, a COUNT > 1, doubles, no intensity, and a NaN point that is dropped.
        let text = "VERSION .7\nFIELDS rgb x y z normal\nSIZE 4 8 8 8 4\nTYPE U F F F F\nCOUNT 1 1 1 1 3\nWIDTH 2\nHEIGHT 1\nDATA ascii\n5 1 2 3 0 0 1\n5 nan 2 3 0 0 1\n";
        let got = parse_pcd(text.as_bytes(), "o.pcd").unwrap();
        assert_eq!(got, vec![[1.0, 2.0, 3.0, 0.0]]);
        let e = parse_pcd(
            b"FIELDS a b\nSIZE 4 4\nTYPE F F\nWIDTH 0\nDATA ascii\n",
            "n.pcd",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("n.pcd") && e.contains("no `x` field"), "{e}");
    }

    #[test]
    fn writers_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        for enc in [PcdEncoding::Ascii, PcdEncoding::Binary] {
            let p = dir.path().join(format!("{enc:?}.pcd"));
            write_pcd(&p, &cloud(), enc).unwrap();
            assert_eq!(read_pcd(&p).unwrap(), cloud(), "{enc:?}");
            assert_eq!(read_points(&p).unwrap(), cloud());
        }
        let p = dir.path().join("v.bin");
        write_bin(&p, &cloud()).unwrap();
        assert_eq!(read_bin(&p).unwrap(), cloud());
        assert_eq!(read_points(&p).unwrap(), cloud());
    }
}
