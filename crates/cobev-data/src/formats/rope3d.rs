//! Rope3D, native layout: calib (P2), denorm (ground plane), label_2 rows, extrinsics yaml, the
//! dataset index with its homologous and heterologous splits, and samples in the ground
//! ("ego") frame BEVHeight builds from the denorm ([`GroundPlane::cam2ego`]).
//! See `data-specs/rope3d.md`.
//!
//! Two layouts are recognised by [`Rope3dDataset::open`]:
//!
//! ```text
//! full (datasets.md §2)                         flat (the rope3d-tools demo frame)
//! root/training/{label_2,calib,denorm}/…        root/{label_2,calib,denorm,extrinsics,image_2}/…
//! root/training/train.txt                       tokens = label_2/*.txt stems, sorted
//! root/validation/{label_2,calib,denorm}/…
//! root/validation/val.txt
//! root/training-image_2{a,b,c,d}/<token>.jpg
//! root/validation-image_2/<token>.jpg
//! ```

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use yaml_rust2::{Yaml, YamlLoader};

use crate::error::{parse_f64, read_text, write_atomic, DataError, Result};
use crate::formats::image_io;
use crate::formats::kitti::{self, KittiObject};
use crate::frames::{rigid, rigid_inverse, wrap_angle, CameraCalib, GroundPlane, Mat4, Vec3};
use crate::sample::{ClassList, Sample, SampleObject};

// ---------------------------------------------------------------------------------------------
// denorm

/// Parses a denorm file: one line `a b c d` (the ground plane in camera coordinates, upward
/// normal). A plane written with the opposite sign (d < 0) is flipped so that d > 0, i.e. the
/// camera is above the ground; a zero normal, d = 0, a non-finite value or extra numbers are
/// errors.
pub fn parse_denorm(text: &str, path: &Path) -> Result<GroundPlane> {
    let mut rows = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (i, line) = rows
        .next()
        .ok_or_else(|| DataError::invalid(path, "empty denorm file"))?;
    let line_no = i + 1;
    if let Some((j, _)) = rows.next() {
        return Err(DataError::parse(
            path,
            j + 1,
            "denorm has one line `a b c d`; found a second one",
        ));
    }
    let toks: Vec<&str> = line.split_whitespace().collect();
    if toks.len() != 4 {
        return Err(DataError::parse(
            path,
            line_no,
            format!("expected 4 numbers `a b c d`, found {}", toks.len()),
        ));
    }
    let mut c = [0.0; 4];
    for (k, name) in ["a", "b", "c", "d"].iter().enumerate() {
        c[k] = parse_f64(toks[k], path, line_no, name)?;
    }
    let mut g = GroundPlane::from_coeffs(c);
    if g.normal.norm() < 1e-9 {
        return Err(DataError::parse(path, line_no, "normal (a, b, c) is zero"));
    }
    if g.d == 0.0 {
        return Err(DataError::parse(
            path,
            line_no,
            "d = 0: the camera would lie on the ground plane",
        ));
    }
    if g.d < 0.0 {
        g = GroundPlane {
            normal: -g.normal,
            d: -g.d,
        };
    }
    crate::policy::check_ground(&g.normal, g.d)
        .map_err(|e| DataError::parse(path, line_no, format!("the ground plane {e}")))?;
    Ok(g)
}

pub fn read_denorm(path: impl AsRef<Path>) -> Result<GroundPlane> {
    let path = path.as_ref();
    parse_denorm(&read_text(path)?, path)
}

/// Formats `a b c d\n` with shortest round-trip numbers.
pub fn format_denorm(g: &GroundPlane) -> String {
    let c = g.coeffs();
    format!("{} {} {} {}\n", c[0], c[1], c[2], c[3])
}

pub fn write_denorm(path: impl AsRef<Path>, g: &GroundPlane) -> Result<()> {
    write_atomic(path, format_denorm(g).as_bytes())
}

// ---------------------------------------------------------------------------------------------
// calib and labels

/// Reads a Rope3D calib file (`P2: …`, 12 numbers, possibly without a trailing newline) and
/// returns K = P2[:, :3].
pub fn read_k(path: impl AsRef<Path>) -> Result<nalgebra::Matrix3<f64>> {
    let path = path.as_ref();
    kitti::read_calib(path)?
        .k()
        .ok_or_else(|| DataError::invalid(path, "no P2 line"))
}

/// [`read_k`], then the principal point checked against the image size (input policy).
pub fn read_k_for_image(
    path: impl AsRef<Path>,
    image_size: (u32, u32),
) -> Result<nalgebra::Matrix3<f64>> {
    let path = path.as_ref();
    let k = read_k(path)?;
    crate::policy::check_intrinsics(&k, Some(image_size))
        .map_err(|e| DataError::invalid(path, format!("`P2`: {e}")))?;
    Ok(k)
}

/// The converters' angle fix for Rope3D rows: when alpha > π, alpha −= 2π and
/// ry = alpha + atan2(x, z), wrapped to (−π, π]. Other rows are unchanged.
pub fn fix_angles(o: &mut KittiObject) {
    if o.alpha > std::f64::consts::PI {
        o.alpha -= 2.0 * std::f64::consts::PI;
        o.rotation_y = wrap_angle(o.alpha + o.location[0].atan2(o.location[2]));
    }
}

// ---------------------------------------------------------------------------------------------
// extrinsics yaml

/// `extrinsics/<token>.yaml`: the camera pose in the world frame (camera → world).
#[derive(Debug, Clone, PartialEq)]
pub struct Rope3dExtrinsics {
    /// `transform.translation`: the camera centre in world coordinates (UTM-like, metres).
    pub translation: Vec3,
    /// `transform.rotation` {w, x, y, z}, normalised.
    pub rotation: UnitQuaternion<f64>,
    /// `header.frame_id` (e.g. `world`).
    pub frame_id: Option<String>,
    /// `child_frame_id` (e.g. `camera1`).
    pub child_frame_id: Option<String>,
    pub camera_id: Option<String>,
    pub cross_ip: Option<String>,
    /// `points_lane_detection`, a flat list of world x y z triples.
    pub lane_points: Vec<Vec3>,
    /// `points_hdmap_lanes`: lane name → its world points, in file order.
    pub hdmap_lanes: Vec<(String, Vec<Vec3>)>,
    /// Every other top-level scalar (calibration QA, metadata) as text, in file order.
    pub meta: Vec<(String, String)>,
}

impl Rope3dExtrinsics {
    /// camera → world.
    pub fn cam2world(&self) -> Mat4 {
        rigid(
            &self.rotation.to_rotation_matrix().into_inner(),
            &self.translation,
        )
    }

    /// world → camera (what the Rope3D tools build by inverting the stored transform).
    pub fn world2cam(&self) -> Mat4 {
        rigid_inverse(&self.cam2world())
    }

    /// Angle of the optical axis (camera +z) below the world horizontal, degrees.
    pub fn pitch_down_deg(&self) -> f64 {
        let z = self.rotation * Vec3::z();
        (-z.z).asin().to_degrees()
    }
}

fn yaml_scalar_text(y: &Yaml) -> Option<String> {
    Some(match y {
        Yaml::Real(s) | Yaml::String(s) => s.clone(),
        Yaml::Integer(i) => i.to_string(),
        Yaml::Boolean(b) => b.to_string(),
        Yaml::Null => "null".into(),
        _ => return None,
    })
}

fn yaml_num(y: &Yaml, path: &Path, field: &str) -> Result<f64> {
    let v = match y {
        Yaml::Integer(i) => *i as f64,
        Yaml::Real(s) => s
            .parse::<f64>()
            .ok()
            .or_else(|| y.as_f64())
            .ok_or_else(|| {
                DataError::invalid(path, format!("field `{field}`: `{s}` is not a number"))
            })?,
        Yaml::BadValue => {
            return Err(DataError::invalid(
                path,
                format!("field `{field}`: missing"),
            ))
        }
        other => {
            return Err(DataError::invalid(
                path,
                format!("field `{field}`: expected a number, found {other:?}"),
            ))
        }
    };
    if !v.is_finite() {
        return Err(DataError::invalid(
            path,
            format!("field `{field}`: `{v}` is not finite"),
        ));
    }
    Ok(v)
}

fn yaml_triples(y: &Yaml, path: &Path, field: &str) -> Result<Vec<Vec3>> {
    let a = match y {
        Yaml::BadValue | Yaml::Null => return Ok(Vec::new()),
        Yaml::Array(a) => a,
        _ => {
            return Err(DataError::invalid(
                path,
                format!("field `{field}`: expected a list of numbers"),
            ))
        }
    };
    if a.len() % 3 != 0 {
        return Err(DataError::invalid(
            path,
            format!(
                "field `{field}`: {} numbers is not a list of x y z triples",
                a.len()
            ),
        ));
    }
    a.chunks_exact(3)
        .enumerate()
        .map(|(k, c)| {
            let f = |j: usize| yaml_num(&c[j], path, &format!("{field}[{}]", 3 * k + j));
            Ok(Vec3::new(f(0)?, f(1)?, f(2)?))
        })
        .collect()
}

/// Parses an extrinsics yaml; `path` names the source in errors.
pub fn parse_extrinsics(text: &str, path: &Path) -> Result<Rope3dExtrinsics> {
    let docs = YamlLoader::load_from_str(text)
        .map_err(|e| DataError::parse(path, e.marker().line(), format!("invalid YAML: {e}")))?;
    let doc = docs
        .first()
        .ok_or_else(|| DataError::invalid(path, "empty YAML document"))?;
    let tr = &doc["transform"]["translation"];
    let ro = &doc["transform"]["rotation"];
    let n = |y: &Yaml, f: &str| yaml_num(y, path, f);
    let translation = Vec3::new(
        n(&tr["x"], "transform.translation.x")?,
        n(&tr["y"], "transform.translation.y")?,
        n(&tr["z"], "transform.translation.z")?,
    );
    let q = Quaternion::new(
        n(&ro["w"], "transform.rotation.w")?,
        n(&ro["x"], "transform.rotation.x")?,
        n(&ro["y"], "transform.rotation.y")?,
        n(&ro["z"], "transform.rotation.z")?,
    );
    let qn = q.norm();
    if (qn - 1.0).abs() > 1e-3 {
        return Err(DataError::invalid(
            path,
            format!("field `transform.rotation`: quaternion norm {qn:.6} is not 1"),
        ));
    }
    let text_of = |y: &Yaml| yaml_scalar_text(y).filter(|_| !matches!(y, Yaml::BadValue));
    let mut hdmap_lanes = Vec::new();
    if let Yaml::Hash(h) = &doc["points_hdmap_lanes"] {
        for (k, v) in h {
            let name = yaml_scalar_text(k).unwrap_or_default();
            let pts = yaml_triples(v, path, &format!("points_hdmap_lanes.{name}"))?;
            hdmap_lanes.push((name, pts));
        }
    }
    let mut meta = Vec::new();
    if let Yaml::Hash(h) = doc {
        for (k, v) in h {
            let key = yaml_scalar_text(k).unwrap_or_default();
            if matches!(key.as_str(), "cameraID" | "crossIP" | "child_frame_id") {
                continue;
            }
            if let Some(t) = yaml_scalar_text(v) {
                meta.push((key, t));
            }
        }
    }
    Ok(Rope3dExtrinsics {
        translation,
        rotation: UnitQuaternion::from_quaternion(q),
        frame_id: text_of(&doc["header"]["frame_id"]),
        child_frame_id: text_of(&doc["child_frame_id"]),
        camera_id: text_of(&doc["cameraID"]),
        cross_ip: text_of(&doc["crossIP"]),
        lane_points: yaml_triples(&doc["points_lane_detection"], path, "points_lane_detection")?,
        hdmap_lanes,
        meta,
    })
}

pub fn read_extrinsics(path: impl AsRef<Path>) -> Result<Rope3dExtrinsics> {
    let path = path.as_ref();
    parse_extrinsics(&read_text(path)?, path)
}

// ---------------------------------------------------------------------------------------------
// The dataset

/// How train and val are formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rope3dProtocol {
    /// BEVHeight's `gen_info_rope3d`: official training ∪ validation (in that order), shuffled
    /// with a seeded ChaCha8 generator (the reference uses an unseeded `random.shuffle`), the
    /// first ⌊0.7 n⌋ tokens train, the rest val.
    #[default]
    Homologous,
    /// The official training vs validation lists (different scenes and cameras).
    Heterologous,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rope3dSplit {
    Train,
    Val,
}

/// Fraction of the homologous pool that goes to train.
pub const HOMOLOGOUS_TRAIN_FRACTION: f64 = 0.7;

/// Splits a token pool as [`Rope3dProtocol::Homologous`] does.
pub fn homologous_split(pool: &[String], seed: u64) -> (Vec<String>, Vec<String>) {
    let mut v = pool.to_vec();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    v.shuffle(&mut rng);
    let n_train = (v.len() as f64 * HOMOLOGOUS_TRAIN_FRACTION).floor() as usize;
    let val = v.split_off(n_train);
    (v, val)
}

/// One official part (training or validation): its folder, token list and image folders.
#[derive(Debug, Clone)]
struct Part {
    dir: PathBuf,
    tokens: Vec<String>,
    image_dirs: Vec<PathBuf>,
}

/// Reads a token list (one token per line; blank lines skipped; a trailing file extension is
/// not stripped). A token listed twice is an error naming both lines (it would otherwise be
/// trained on or evaluated twice).
pub fn read_tokens(path: impl AsRef<Path>) -> Result<Vec<String>> {
    let path = path.as_ref();
    let text = read_text(path)?;
    let mut seen: HashMap<&str, usize> = HashMap::new();
    let mut out = Vec::new();
    for (i, l) in text.lines().enumerate() {
        let t = l.trim();
        if t.is_empty() {
            continue;
        }
        if let Some(first) = seen.insert(t, i + 1) {
            return Err(DataError::parse(
                path,
                i + 1,
                format!("id `{t}` is listed twice (first on line {first}); ids must be unique"),
            ));
        }
        out.push(t.to_string());
    }
    Ok(out)
}

/// A Rope3D dataset (full or flat layout, see the module docs).
#[derive(Debug, Clone)]
pub struct Rope3dDataset {
    root: PathBuf,
    training: Option<Part>,
    validation: Option<Part>,
    /// token → whether it belongs to the validation part.
    index: HashMap<String, bool>,
    all: Vec<String>,
}

impl Rope3dDataset {
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let (training, validation) =
            if root.join("training").is_dir() || root.join("validation").is_dir() {
                let part = |name: &str, list: &str, imgs: Vec<PathBuf>| -> Result<Option<Part>> {
                    let dir = root.join(name);
                    if !dir.is_dir() {
                        return Ok(None);
                    }
                    let mut image_dirs = imgs;
                    image_dirs.push(dir.join("image_2"));
                    Ok(Some(Part {
                        tokens: read_tokens(dir.join(list))?,
                        dir,
                        image_dirs,
                    }))
                };
                let t_imgs = ["a", "b", "c", "d"]
                    .iter()
                    .map(|s| root.join(format!("training-image_2{s}")))
                    .collect();
                (
                    part("training", "train.txt", t_imgs)?,
                    part(
                        "validation",
                        "val.txt",
                        vec![root.join("validation-image_2")],
                    )?,
                )
            } else if root.join("label_2").is_dir() {
                let dir = root.join("label_2");
                let rd = std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))?;
                let mut tokens = Vec::new();
                for e in rd {
                    let p = e.map_err(|e| DataError::io(&dir, e))?.path();
                    if p.extension().is_some_and(|x| x == "txt") {
                        if let Some(s) = p.file_stem().and_then(|s| s.to_str()) {
                            tokens.push(s.to_string());
                        }
                    }
                }
                tokens.sort();
                (
                    Some(Part {
                        dir: root.clone(),
                        tokens,
                        image_dirs: vec![root.join("image_2")],
                    }),
                    None,
                )
            } else {
                return Err(DataError::invalid(
                    &root,
                    "not a Rope3D dataset: no training/, validation/ or label_2/ folder",
                ));
            };
        let mut index = HashMap::new();
        let mut all = Vec::new();
        for (part, is_val) in [(&training, false), (&validation, true)] {
            if let Some(p) = part {
                for t in &p.tokens {
                    if index.insert(t.clone(), is_val).is_some() {
                        return Err(DataError::invalid(
                            &p.dir,
                            format!("token `{t}` is listed twice"),
                        ));
                    }
                    all.push(t.clone());
                }
            }
        }
        Ok(Rope3dDataset {
            root,
            training,
            validation,
            index,
            all,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Every token: training first, then validation, in list order.
    pub fn tokens(&self) -> &[String] {
        &self.all
    }

    /// Official training tokens (empty when absent).
    pub fn training_tokens(&self) -> &[String] {
        self.training.as_ref().map_or(&[], |p| p.tokens.as_slice())
    }

    /// Official validation tokens (empty when absent).
    pub fn validation_tokens(&self) -> &[String] {
        self.validation
            .as_ref()
            .map_or(&[], |p| p.tokens.as_slice())
    }

    /// The tokens of one split under a protocol.
    pub fn split(&self, protocol: Rope3dProtocol, which: Rope3dSplit, seed: u64) -> Vec<String> {
        match protocol {
            Rope3dProtocol::Heterologous => match which {
                Rope3dSplit::Train => self.training_tokens().to_vec(),
                Rope3dSplit::Val => self.validation_tokens().to_vec(),
            },
            Rope3dProtocol::Homologous => {
                let (t, v) = homologous_split(&self.all, seed);
                match which {
                    Rope3dSplit::Train => t,
                    Rope3dSplit::Val => v,
                }
            }
        }
    }

    fn part(&self, token: &str) -> Result<&Part> {
        let is_val = self
            .index
            .get(token)
            .ok_or_else(|| DataError::invalid(&self.root, format!("unknown token `{token}`")))?;
        Ok(if *is_val {
            self.validation.as_ref()
        } else {
            self.training.as_ref()
        }
        .expect("indexed tokens come from a present part"))
    }

    pub fn label_path(&self, token: &str) -> Result<PathBuf> {
        Ok(self
            .part(token)?
            .dir
            .join("label_2")
            .join(format!("{token}.txt")))
    }

    pub fn calib_path(&self, token: &str) -> Result<PathBuf> {
        Ok(self
            .part(token)?
            .dir
            .join("calib")
            .join(format!("{token}.txt")))
    }

    pub fn denorm_path(&self, token: &str) -> Result<PathBuf> {
        Ok(self
            .part(token)?
            .dir
            .join("denorm")
            .join(format!("{token}.txt")))
    }

    /// `<part>/extrinsics/<token>.yaml`, or `root/extrinsics/<token>.yaml` if only that exists.
    pub fn extrinsics_path(&self, token: &str) -> Result<PathBuf> {
        let name = format!("{token}.yaml");
        let p = self.part(token)?.dir.join("extrinsics").join(&name);
        if p.exists() {
            return Ok(p);
        }
        let q = self.root.join("extrinsics").join(&name);
        Ok(if q.exists() { q } else { p })
    }

    /// The image of a token: the first existing `<dir>/<token>.{jpg,png}` among the part's
    /// image folders; the error lists where it looked.
    pub fn image_path(&self, token: &str) -> Result<PathBuf> {
        let part = self.part(token)?;
        for d in &part.image_dirs {
            for ext in ["jpg", "png"] {
                let p = d.join(format!("{token}.{ext}"));
                if p.is_file() {
                    return Ok(p);
                }
            }
        }
        let tried: Vec<String> = part
            .image_dirs
            .iter()
            .map(|d| d.display().to_string())
            .collect();
        Err(DataError::invalid(
            part.image_dirs[0].join(format!("{token}.jpg")),
            format!("image not found (looked in {})", tried.join(", ")),
        ))
    }

    pub fn labels(&self, token: &str) -> Result<Vec<KittiObject>> {
        kitti::read_labels(self.label_path(token)?)
    }

    pub fn denorm(&self, token: &str) -> Result<GroundPlane> {
        read_denorm(self.denorm_path(token)?)
    }

    pub fn extrinsics(&self, token: &str) -> Result<Rope3dExtrinsics> {
        read_extrinsics(self.extrinsics_path(token)?)
    }

    /// The camera: K from P2, cam→ego = the denorm's ground frame, image size from the header.
    pub fn calib(&self, token: &str) -> Result<CameraCalib> {
        let size = image_io::image_size(self.image_path(token)?)?;
        self.calib_for_image(token, size)
    }

    /// [`Self::calib_with_image_size`] for the frame's real image size: the principal point
    /// must fit that image (input policy); the error names the calib file.
    pub fn calib_for_image(&self, token: &str, size: (u32, u32)) -> Result<CameraCalib> {
        Ok(CameraCalib {
            k: read_k_for_image(self.calib_path(token)?, size)?,
            cam2ego: self.denorm(token)?.cam2ego(),
            image_size: size,
        })
    }

    /// The camera with a given image size (not checked against K: callers may pass a
    /// placeholder).
    pub fn calib_with_image_size(&self, token: &str, size: (u32, u32)) -> Result<CameraCalib> {
        Ok(CameraCalib {
            k: read_k(self.calib_path(token)?)?,
            cam2ego: self.denorm(token)?.cam2ego(),
            image_size: size,
        })
    }

    /// Loads a sample: boxes via [`crate::frames::CamBox::to_ego`] (ry read in the camera's
    /// ground-aligned frame), 2D-only rows kept with `ego_box: None`, alpha wrapped to
    /// (−π, π].
    pub fn sample(&self, token: &str, classes: &ClassList) -> Result<Sample> {
        let image = image_io::read_rgb(self.image_path(token)?)?;
        let ground = self.denorm(token)?;
        let calib = CameraCalib {
            k: read_k_for_image(self.calib_path(token)?, image.dimensions())?,
            cam2ego: ground.cam2ego(),
            image_size: image.dimensions(),
        };
        let label_path = self.label_path(token)?;
        let objects = kitti_rows_to_objects(
            kitti::read_labels(&label_path)?,
            &calib,
            classes,
            &label_path,
        )?;
        Ok(Sample {
            id: token.to_string(),
            image,
            calib,
            ground,
            objects,
            points: None,
            depth_points: None,
        })
    }
}

/// KITTI-style camera-frame rows (of the label file `path`) as sample objects (shared by
/// Rope3D and KITTI exports). A class name the map does not know is an error naming the file
/// and the row (counted from 1, blank lines skipped).
pub(crate) fn kitti_rows_to_objects(
    rows: Vec<KittiObject>,
    calib: &CameraCalib,
    classes: &ClassList,
    path: &Path,
) -> Result<Vec<SampleObject>> {
    rows.into_iter()
        .enumerate()
        .map(|(k, o)| {
            Ok(SampleObject {
                class_id: classes.classify(&o.kind, path, format_args!("row {}", k + 1))?,
                ego_box: o.cam_box().map(|b| b.to_ego(calib)),
                bbox: o.bbox,
                truncated: o.truncated,
                occluded: o.occluded,
                alpha: wrap_angle(o.alpha),
                class_raw: o.kind,
            })
        })
        .collect()
}

/// Writes a token list (one per line).
pub fn write_tokens(path: impl AsRef<Path>, tokens: &[String]) -> Result<()> {
    let mut s = String::new();
    for t in tokens {
        writeln!(s, "{t}").unwrap();
    }
    write_atomic(path, s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn denorm_parse_and_errors() {
        let p = Path::new("d.txt");
        let g = parse_denorm("-0.01091203 -0.9771157 -0.2124285 7.0043797493", p).unwrap();
        assert!((g.camera_height() - 7.0043797).abs() < 1e-6);
        assert_eq!(parse_denorm(&format_denorm(&g), p).unwrap(), g);
        let flipped = parse_denorm("0.01 0.97 0.21 -7.0", p).unwrap();
        assert!(flipped.d > 0.0 && flipped.normal.y < 0.0);
        for bad in [
            "1 2 3",
            "0 -1 0 nan",
            "0 -1 0 x",
            "0 0 0 5",
            "0 -1 0 0",
            "0 -1 0 5\n1 2 3 4",
        ] {
            let e = parse_denorm(bad, p).unwrap_err().to_string();
            assert!(e.starts_with("d.txt:"), "{bad}: {e}");
        }
    }

    #[test]
    fn homologous_split_is_seeded_and_complete() {
        let pool: Vec<String> = (0..101).map(|i| format!("t{i}")).collect();
        let (a, b) = homologous_split(&pool, 7);
        assert_eq!((a.len(), b.len()), (70, 31));
        assert_eq!(homologous_split(&pool, 7), (a.clone(), b.clone()));
        assert_ne!(homologous_split(&pool, 8).0, a);
        let mut all: Vec<String> = a.into_iter().chain(b).collect();
        all.sort();
        let mut want = pool.clone();
        want.sort();
        assert_eq!(all, want);
    }

    #[test]
    fn fix_angles_like_the_converters() {
        let mut o = kitti::parse_labels(
            "car 0 0 4.6186385288763105 970.65387 592.088684 1233.723389 874.641296 1.050537 1.840151 4.396938 1.04055703866 1.88766092789 23.8994780405 4.66214995109",
            Path::new("x"),
        )
        .unwrap()
        .remove(0);
        fix_angles(&mut o);
        assert!((o.alpha - (4.6186385288763105 - 2.0 * std::f64::consts::PI)).abs() < 1e-12);
        // ry is recomputed from alpha and equals the original modulo 2π to label precision.
        assert!(wrap_angle(o.rotation_y - 4.66214995109).abs() < 1e-3);
    }
}
