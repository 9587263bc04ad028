//! A dataset abstraction above the readers: it selects a split of one layout and decodes
//! samples in parallel.
//!
//! * [`Source`]: DAIR-V2X-I native, Rope3D native, or a KITTI-format export.
//! * [`Dataset`]: a source, the ids of one split and the [`SampleOptions`];
//!   [`Dataset::load_batch`] decodes a list of indices with rayon and
//!   [`Dataset::prefetch`] runs batches ahead of a training loop on a background thread.
//! * [`DatasetSpec`]: the serde form of all of the above, for configs.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::classes::ClassMap;
use crate::error::{DataError, Result};
use crate::formats::dair::DairDataset;
use crate::formats::image_io;
use crate::formats::kitti_layout::KittiLayout;
use crate::formats::pcd;
use crate::formats::rope3d::{Rope3dDataset, Rope3dProtocol, Rope3dSplit};
use crate::frames::Point;
use crate::sample::LabelSource;

use crate::sample::{ClassList, DepthSource, Sample, SampleObject, SampleOptions};

/// A dataset layout.
#[derive(Debug, Clone)]
pub enum Source {
    Dair(DairDataset),
    Rope3d(Rope3dDataset),
    Kitti(KittiLayout),
}

impl Source {
    pub fn root(&self) -> &Path {
        match self {
            Source::Dair(d) => d.root(),
            Source::Rope3d(d) => d.root(),
            Source::Kitti(d) => d.root(),
        }
    }

    /// Loads the sample of frame `id`.
    pub fn load(&self, id: &str, opts: &SampleOptions) -> Result<Sample> {
        let mut s = match self {
            Source::Dair(d) => load_dair(d, id, opts),
            Source::Rope3d(d) => d.sample(id, &opts.classes),
            Source::Kitti(d) => d.sample(id, &opts.classes, opts.load_points),
        }?;
        if opts.depth_source != DepthSource::None {
            s.depth_points = self.depth_points(&s, opts.depth_source)?;
        }
        Ok(s)
    }

    /// The files a frame's calibration is read from (intrinsics, extrinsics, ground plane), for
    /// errors about its geometry.
    pub fn calib_files(&self, id: &str) -> Vec<PathBuf> {
        let files = match self {
            Source::Dair(d) => [d.intrinsic_path(id), d.extrinsic_path(id)]
                .into_iter()
                .collect::<Result<Vec<_>>>(),
            Source::Rope3d(d) => [d.calib_path(id), d.denorm_path(id)]
                .into_iter()
                .collect::<Result<Vec<_>>>(),
            Source::Kitti(d) => Ok(vec![d.calib_path(id)]),
        };
        files.unwrap_or_default()
    }

    /// `frame {id} ({calibration files})`: the start of an error about a frame's geometry.
    pub fn describe_frame(&self, id: &str) -> String {
        let files: Vec<String> = self
            .calib_files(id)
            .iter()
            .map(|p| p.display().to_string())
            .collect();
        if files.is_empty() {
            format!("frame {id}")
        } else {
            format!("frame {id} (calibration {})", files.join(", "))
        }
    }

    /// The dense depth map file of a frame, where the layout has one (DAIR and KITTI exports:
    /// `depth/{id}.png` beside `image`); `None` for Rope3D.
    pub fn depth_map_path(&self, id: &str) -> Option<PathBuf> {
        match self {
            Source::Dair(d) => Some(d.root().join("depth").join(format!("{id}.png"))),
            Source::Kitti(d) => Some(d.root().join("training/depth").join(format!("{id}.png"))),
            Source::Rope3d(_) => None,
        }
    }

    /// The LiDAR cloud of a frame, read when the layout has one.
    fn lidar_points(&self, s: &Sample, required: bool) -> Result<Option<Vec<Point>>> {
        if let Some(p) = &s.points {
            return Ok(Some(p.clone()));
        }
        match self {
            Source::Dair(d) => {
                let path = d.pointcloud_path(&s.id)?;
                if !required && !present(&path) {
                    return Ok(None);
                }
                Ok(Some(pcd::read_points(path)?))
            }
            Source::Kitti(d) => {
                let path = d.velodyne_path(&s.id);
                if !required && !present(&path) {
                    return Ok(None);
                }
                Ok(Some(pcd::read_bin(path)?))
            }
            Source::Rope3d(d) if required => Err(DataError::invalid(
                d.root(),
                "Rope3D has no point clouds: `depth_points` = \"lidar\" cannot be used",
            )),
            Source::Rope3d(_) => Ok(None),
        }
    }

    fn depth_points(&self, s: &Sample, src: DepthSource) -> Result<Option<Vec<[f32; 3]>>> {
        let from_map = |path: &Path| -> Result<Vec<[f32; 3]>> {
            let m = crate::formats::depth_map::read_depth_png(path)?;
            m.ego_points(&s.calib, 1, path)
        };
        let from_lidar = |p: Vec<Point>| p.into_iter().map(|q| [q[0], q[1], q[2]]).collect();
        match src {
            DepthSource::None => Ok(None),
            DepthSource::DepthMap => match self.depth_map_path(&s.id) {
                Some(p) => Ok(Some(from_map(&p)?)),
                None => Err(DataError::invalid(
                    self.root(),
                    "this layout has no depth maps: `depth_points` = \"depth-map\" cannot be used",
                )),
            },
            DepthSource::Lidar => Ok(self.lidar_points(s, true)?.map(from_lidar)),
            DepthSource::Auto => {
                if let Some(p) = self.depth_map_path(&s.id).filter(|p| present(p)) {
                    return Ok(Some(from_map(&p)?));
                }
                let points = self.lidar_points(s, false)?.map(from_lidar);
                if points.is_none() {
                    warn_unsupervised(&s.id, self.root());
                }
                Ok(points)
            }
        }
    }
}

/// Whether anything is at `path`, be it a file, a folder, a FIFO or a dangling or looping
/// symlink: an `auto` depth source reads what is there, so that a depth map or cloud that is
/// not a readable file is an error naming it instead of a frame trained without supervision.
fn present(path: &Path) -> bool {
    path.symlink_metadata().is_ok()
}

/// Says once per process that a frame has neither a depth map nor a LiDAR cloud, so an
/// `auto` depth source trains it without depth/height supervision.
fn warn_unsupervised(id: &str, root: &Path) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        tracing::warn!(
            "{}: frame {id} has neither a depth map nor a LiDAR cloud; it trains without depth/height \
             supervision (set `depth_points` to `depth-map` or `lidar` to make that an error; \
             later frames like it are not reported)",
            root.display()
        )
    });
}

fn load_dair(d: &DairDataset, id: &str, opts: &SampleOptions) -> Result<Sample> {
    let image = image_io::read_rgb(d.image_path(id)?)?;
    let calib = d.calib_for_image(id, image.dimensions())?;
    let label_path = d.label_path(id, opts.dair_labels)?;
    let objects = crate::formats::dair::read_objects(&label_path)?
        .into_iter()
        .enumerate()
        .map(|(k, o)| {
            Ok(SampleObject {
                class_id: opts.classes.classify(
                    &o.kind,
                    &label_path,
                    format_args!("object {k}"),
                )?,
                ego_box: Some(o.ego_box()),
                bbox: o.bbox,
                truncated: o.truncated_state as f64,
                occluded: o.occluded_state,
                alpha: o.alpha,
                class_raw: o.kind,
            })
        })
        .collect::<Result<_>>()?;
    let points = if opts.load_points {
        Some(pcd::read_points(d.pointcloud_path(id)?)?)
    } else {
        None
    };
    Ok(Sample {
        id: id.to_string(),
        ground: calib.ground(),
        image,
        calib,
        objects,
        points,
        depth_points: None,
    })
}

/// A source restricted to the ids of one split.
#[derive(Debug, Clone)]
pub struct Dataset {
    source: Source,
    ids: Vec<String>,
    opts: SampleOptions,
}

impl Dataset {
    pub fn new(source: Source, ids: Vec<String>, opts: SampleOptions) -> Self {
        Dataset { source, ids, opts }
    }

    /// Opens the dataset a spec describes (see [`DatasetSpec`]).
    pub fn open(spec: &DatasetSpec) -> Result<Self> {
        spec.open()
    }

    pub fn source(&self) -> &Source {
        &self.source
    }

    pub fn options(&self) -> &SampleOptions {
        &self.opts
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    pub fn ids(&self) -> &[String] {
        &self.ids
    }

    /// Loads sample `i` of the split.
    pub fn load(&self, i: usize) -> Result<Sample> {
        let id = self.ids.get(i).ok_or_else(|| {
            DataError::invalid(
                self.source.root(),
                format!("sample index {i} out of range ({} samples)", self.ids.len()),
            )
        })?;
        self.source.load(id, &self.opts)
    }

    /// Decodes the samples at `indices` in parallel (rayon); results keep the order of
    /// `indices`, and one bad frame does not stop the others.
    pub fn load_batch(&self, indices: &[usize]) -> Vec<Result<Sample>> {
        indices.par_iter().map(|&i| self.load(i)).collect()
    }

    /// Decodes `batches` ahead of the consumer on a background thread, keeping at most `depth`
    /// decoded batches waiting (each batch decoded with [`Self::load_batch`]). Dropping the
    /// iterator stops the thread after the batch in flight.
    pub fn prefetch(self: &Arc<Self>, batches: Vec<Vec<usize>>, depth: usize) -> Prefetch {
        let (tx, rx) = sync_channel(depth.max(1));
        let ds = Arc::clone(self);
        let handle = std::thread::spawn(move || {
            for b in batches {
                if tx.send(ds.load_batch(&b)).is_err() {
                    break;
                }
            }
        });
        Prefetch {
            rx: Some(rx),
            handle: Some(handle),
        }
    }
}

/// Iterator returned by [`Dataset::prefetch`]: one `Vec<Result<Sample>>` per batch, in order.
pub struct Prefetch {
    rx: Option<Receiver<Vec<Result<Sample>>>>,
    handle: Option<JoinHandle<()>>,
}

impl Iterator for Prefetch {
    type Item = Vec<Result<Sample>>;
    fn next(&mut self) -> Option<Self::Item> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl Drop for Prefetch {
    fn drop(&mut self) {
        // Closing the channel first makes the producer's next send fail, so the join is short.
        self.rx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Dataset layout named in a [`DatasetSpec`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetFormat {
    /// DAIR-V2X-I single-infrastructure native layout.
    Dair,
    /// Rope3D native layout.
    Rope3d,
    /// A KITTI-format export (`training/…` + `ImageSets/*.txt`).
    Kitti,
}

fn default_split() -> String {
    "train".into()
}

/// Serde description of a dataset split, for configs:
///
/// ```json
/// {"format": "dair", "root": "data/dair", "split": "train",
///  "split_file": "data/dair/split.json", "class_map": "dair-train"}
/// ```
///
/// * `split`: DAIR: a split name of `split_file` (required unless the split is `all`, which
///   takes every frame of `data_info.json`); Rope3D: `train` or `val` of `rope3d_protocol`
///   (or `all`); KITTI export: `ImageSets/{split}.txt` (or `split_file`, a token list).
/// * `class_map`: a [`ClassMap`] preset or JSON file; default `dair-train` / `rope3d-train` /
///   `dair-kitti`. `classes`: the class list (default [`TRAINING_CLASSES`](crate::sample::TRAINING_CLASSES) for the native
///   layouts, the map's targets for a KITTI export).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    pub format: DatasetFormat,
    pub root: PathBuf,
    #[serde(default = "default_split")]
    pub split: String,
    #[serde(default)]
    pub split_file: Option<PathBuf>,
    #[serde(default)]
    pub rope3d_protocol: Rope3dProtocol,
    /// Seed of the homologous Rope3D shuffle.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub class_map: Option<String>,
    #[serde(default)]
    pub classes: Option<Vec<String>>,
    #[serde(default)]
    pub load_points: bool,
    #[serde(default)]
    pub dair_labels: LabelSource,
    /// Points for the depth/height supervision ([`DepthSource`]; default none).
    #[serde(default)]
    pub depth_points: DepthSource,
}

/// Checks a spec's `classes`: at least one, each once (a class listed twice would own two
/// heatmap channels of which only the first is ever a target). The message names the entry.
pub fn check_class_list(names: &[String]) -> std::result::Result<(), String> {
    if names.is_empty() {
        return Err("empty: list at least one class".into());
    }
    for (i, n) in names.iter().enumerate() {
        if let Some(first) = names[..i].iter().position(|m| m == n) {
            return Err(format!("lists `{n}` twice (entries {first} and {i})"));
        }
    }
    Ok(())
}

impl DatasetSpec {
    /// Reads a spec from a JSON file; unknown keys and bad values are errors naming the file.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        crate::error::parse_json_object(&crate::error::read_text(path)?, path)
    }

    /// A spec with defaults for everything but format, root and split.
    pub fn new(format: DatasetFormat, root: impl Into<PathBuf>, split: &str) -> Self {
        DatasetSpec {
            format,
            root: root.into(),
            split: split.to_string(),
            split_file: None,
            rope3d_protocol: Rope3dProtocol::default(),
            seed: 0,
            class_map: None,
            classes: None,
            load_points: false,
            dair_labels: LabelSource::Camera,
            depth_points: DepthSource::None,
        }
    }

    fn options(&self) -> Result<SampleOptions> {
        let default_map = match self.format {
            DatasetFormat::Dair => "dair-train",
            DatasetFormat::Rope3d => "rope3d-train",
            DatasetFormat::Kitti => "dair-kitti",
        };
        let map = ClassMap::load(self.class_map.as_deref().unwrap_or(default_map))?;
        let classes = match (&self.classes, self.format) {
            (Some(names), _) => {
                check_class_list(names)
                    .map_err(|e| DataError::invalid(&self.root, format!("`classes`: {e}")))?;
                ClassList::new(map, names.clone())
            }
            (None, DatasetFormat::Kitti) => ClassList::from_map(map),
            (None, _) => ClassList::training(map),
        };
        Ok(SampleOptions {
            classes,
            load_points: self.load_points,
            dair_labels: self.dair_labels,
            depth_source: self.depth_points,
        })
    }

    pub fn open(&self) -> Result<Dataset> {
        let opts = self.options()?;
        let (source, ids) = match self.format {
            DatasetFormat::Dair => {
                let d = DairDataset::open(&self.root)?;
                let ids = match (&self.split_file, self.split.as_str()) {
                    (_, "all") => d.ids().map(String::from).collect(),
                    (Some(f), name) => d.split(f, name)?,
                    (None, name) => {
                        return Err(DataError::invalid(
                            &self.root,
                            format!("DAIR split `{name}` needs a `split_file` (or use `all`)"),
                        ))
                    }
                };
                (Source::Dair(d), ids)
            }
            DatasetFormat::Rope3d => {
                let d = Rope3dDataset::open(&self.root)?;
                let ids = match self.split.as_str() {
                    "all" => d.tokens().to_vec(),
                    "train" => d.split(self.rope3d_protocol, Rope3dSplit::Train, self.seed),
                    "val" => d.split(self.rope3d_protocol, Rope3dSplit::Val, self.seed),
                    other => {
                        return Err(DataError::invalid(
                            &self.root,
                            format!("Rope3D split must be train, val or all, found `{other}`"),
                        ))
                    }
                };
                (Source::Rope3d(d), ids)
            }
            DatasetFormat::Kitti => {
                let d = KittiLayout::open(&self.root)?;
                let ids = match (&self.split_file, self.split.as_str()) {
                    (Some(f), _) => crate::formats::kitti_layout::read_id_list(f)?,
                    (None, "all") => d.ids()?,
                    (None, name) => d.split(name)?,
                };
                (Source::Kitti(d), ids)
            }
        };
        Ok(Dataset::new(source, ids, opts))
    }
}
