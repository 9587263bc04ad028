//! Generating the whole set and writing it in the DAIR-V2X-I native layout through
//! `cobev_data::formats::dair` (see `data-specs/synthetic.md`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use cobev_data::error::write_atomic;
use cobev_data::formats::dair::{
    write_data_info, write_splits, DairFrameFiles, DataInfoRecord, Splits,
};
use cobev_data::formats::depth_map::write_depth_png;
use cobev_data::formats::image_io::{write_rgb_as, Encoding};
use cobev_data::formats::pcd::{write_pcd, PcdEncoding};
use cobev_data::frames::CameraCalib;
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::camera::CameraRig;
use crate::config::SynthConfig;
use crate::labels::{label_frame, SynthLabel};
use crate::lidar::{scan, LidarPattern};
use crate::objects::{populate, PlacementLimits};
use crate::render::{render_background, render_frame, scene_depth, Background, Rendered};
use crate::road::RoadLayout;
use crate::scene::{Lighting, Scene};
use crate::SynthError;

/// Name of the split file written at the dataset root (the official DAIR-V2X-I file name).
pub const SPLIT_FILE: &str = "single-infrastructure-split-data.json";
/// Name of the generator's own description of the set (cameras, roads, config).
pub const SYNTH_INFO: &str = "synth_info.json";

/// SplitMix64 of a seed and two indices: independent streams per intersection and frame.
fn mix_seed(seed: u64, a: u64, b: u64) -> u64 {
    let mut z = seed
        .wrapping_add(a.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(b.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One intersection: its fixed camera, road and lighting.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Intersection {
    pub index: usize,
    pub heterologous: bool,
    pub camera: CameraRig,
    pub road: RoadLayout,
    pub lighting: Lighting,
    pub texture_seed: u64,
}

impl Intersection {
    pub fn calib(&self) -> CameraCalib {
        self.camera.calib()
    }

    /// The scene without objects (for the background).
    fn empty_scene(&self) -> Scene {
        Scene::new(
            self.road.clone(),
            self.lighting.clone(),
            Vec::new(),
            self.texture_seed,
        )
    }
}

/// The intersections of a config (deterministic in `cfg.seed`).
pub fn intersections(cfg: &SynthConfig) -> Vec<Intersection> {
    (0..cfg.intersections)
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(cfg.seed, i as u64, u64::MAX));
            Intersection {
                index: i,
                heterologous: cfg.is_heterologous(i),
                camera: CameraRig::sample(&mut rng, i, cfg.intersections, cfg.image_scale),
                road: RoadLayout::sample(&mut rng),
                lighting: Lighting::sample(&mut rng),
                texture_seed: mix_seed(cfg.seed, i as u64, u64::MAX - 1),
            }
        })
        .collect()
}

/// A generated frame with everything the renderer knows about it.
#[derive(Debug, Clone)]
pub struct Frame {
    pub id: String,
    pub intersection: usize,
    pub calib: CameraCalib,
    pub scene: Scene,
    pub rendered: Rendered,
    pub labels: Vec<SynthLabel>,
    /// LiDAR returns `[x, y, z, intensity]` (ego frame) when `cfg.lidar`.
    pub points: Option<Vec<[f32; 4]>>,
    /// Camera depth per pixel (+∞ for sky) when `cfg.depth`.
    pub depth: Option<Vec<f32>>,
}

fn make_frame(cfg: &SynthConfig, inter: &Intersection, bg: &Background, j: usize) -> Frame {
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(cfg.seed, inter.index as u64, j as u64));
    let objects = populate(&mut rng, &inter.road, PlacementLimits::default());
    let scene = Scene::new(
        inter.road.clone(),
        inter.lighting.clone(),
        objects,
        inter.texture_seed,
    );
    let calib = inter.calib();
    let rendered = render_frame(
        bg,
        &scene,
        &calib,
        mix_seed(cfg.seed, inter.index as u64, j as u64 ^ 0xABCD),
    );
    let labels = label_frame(&scene, &calib, &rendered, cfg.min_visible_pixels);
    let points = cfg
        .lidar
        .then(|| scan(&scene, &LidarPattern::for_camera(&inter.camera), &mut rng));
    let depth = cfg.depth.then(|| scene_depth(bg, &rendered, &calib));
    Frame {
        id: cfg.frame_id(inter.index, j),
        intersection: inter.index,
        calib,
        scene,
        rendered,
        labels,
        points,
        depth,
    }
}

/// Generates frame `j` of intersection `i` in memory, exactly as [`generate`] writes it.
pub fn generate_frame(cfg: &SynthConfig, i: usize, j: usize) -> Result<Frame, SynthError> {
    cfg.validate()?;
    if i >= cfg.intersections || j >= cfg.frames_per_intersection {
        return Err(SynthError::Config {
            field: "frames_per_intersection",
            msg: format!(
                "frame ({i}, {j}) is outside {} intersections × {} frames",
                cfg.intersections, cfg.frames_per_intersection
            ),
        });
    }
    let inter = intersections(cfg).swap_remove(i);
    let bg = render_background(&inter.empty_scene(), &inter.calib());
    Ok(make_frame(cfg, &inter, &bg, j))
}

/// What [`generate`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SynthSummary {
    pub root: PathBuf,
    pub frames: usize,
    pub labelled_objects: usize,
    /// Labelled objects per DAIR `type`.
    pub per_class: BTreeMap<String, usize>,
    /// Frame counts of the `train`, `val` and `heterologous` splits.
    pub train: usize,
    pub val: usize,
    pub heterologous: usize,
    pub lidar_points: usize,
    pub seconds: f64,
}

#[derive(Serialize)]
struct SynthInfo<'a> {
    generator: &'static str,
    config: &'a SynthConfig,
    split_file: &'static str,
    occlusion_thresholds: (f64, f64),
    intersections: Vec<IntersectionInfo<'a>>,
}

#[derive(Serialize)]
struct IntersectionInfo<'a> {
    #[serde(flatten)]
    inter: &'a Intersection,
    frame_ids: Vec<String>,
}

struct Written {
    id: String,
    labels: Vec<(String, usize)>,
    points: usize,
}

fn write_frame(root: &Path, cfg: &SynthConfig, f: &Frame) -> Result<Written, SynthError> {
    write_rgb_as(
        root.join(format!("image/{}.jpg", f.id)),
        &f.rendered.image,
        Encoding::Jpeg(cfg.jpeg_quality),
    )?;
    let objects = f.labels.iter().map(|l| l.dair.clone()).collect();
    let mut files = DairFrameFiles::standard(&f.id, &f.calib, objects);
    if f.points.is_none() {
        files.record.pointcloud_path = None;
    }
    files.write(root)?;
    let mut points = 0;
    if let Some(p) = &f.points {
        points = p.len();
        write_pcd(
            root.join(format!("velodyne/{}.pcd", f.id)),
            p,
            PcdEncoding::Binary,
        )?;
    }
    if let Some(d) = &f.depth {
        write_depth_png(
            root.join(format!("depth/{}.png", f.id)),
            f.rendered.width(),
            f.rendered.image.height(),
            d,
        )?;
    }
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for l in &f.labels {
        *counts.entry(l.dair.kind.clone()).or_default() += 1;
    }
    Ok(Written {
        id: f.id.clone(),
        labels: counts.into_iter().collect(),
        points,
    })
}

/// Generates the set into `root` (created if needed; files of the same names are replaced).
/// Intersections are processed one after another, the frames of each in parallel.
pub fn generate(cfg: &SynthConfig, root: &Path) -> Result<SynthSummary, SynthError> {
    cfg.validate()?;
    let start = Instant::now();
    std::fs::create_dir_all(root).map_err(|e| cobev_data::DataError::io(root, e))?;
    let inters = intersections(cfg);
    let total = (cfg.intersections * cfg.frames_per_intersection) as u64;
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(
            "synth {bar:40} {pos}/{len} frames [{elapsed_precise}<{eta_precise}]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut written: Vec<(usize, usize, Written)> = Vec::with_capacity(total as usize);
    for inter in &inters {
        let calib = inter.calib();
        tracing::debug!(
            intersection = inter.index,
            height = inter.camera.height,
            pitch = inter.camera.pitch_deg,
            hfov = inter.camera.hfov_deg,
            width = calib.image_size.0,
            "rendering intersection"
        );
        let bg = render_background(&inter.empty_scene(), &calib);
        let frames: Vec<Result<Written, SynthError>> = (0..cfg.frames_per_intersection)
            .into_par_iter()
            .map(|j| {
                let f = make_frame(cfg, inter, &bg, j);
                let w = write_frame(root, cfg, &f);
                pb.inc(1);
                w
            })
            .collect();
        for (j, w) in frames.into_iter().enumerate() {
            written.push((inter.index, j, w?));
        }
    }
    pb.finish_and_clear();

    let mut records = Vec::with_capacity(written.len());
    let (mut train, mut val, mut het) = (Vec::new(), Vec::new(), Vec::new());
    let mut per_class: BTreeMap<String, usize> = BTreeMap::new();
    let mut lidar_points = 0;
    for (i, j, w) in &written {
        let mut rec = DataInfoRecord::standard(&w.id);
        if !cfg.lidar {
            rec.pointcloud_path = None;
        }
        records.push(rec);
        if inters[*i].heterologous {
            het.push(w.id.clone());
        } else if cfg.is_val_frame(*j) {
            val.push(w.id.clone());
        } else {
            train.push(w.id.clone());
        }
        for (k, n) in &w.labels {
            *per_class.entry(k.clone()).or_default() += n;
        }
        lidar_points += w.points;
    }
    write_data_info(root.join(cobev_data::formats::dair::DATA_INFO), &records)?;
    let mut splits = Splits::default();
    splits.set("train", train.clone());
    splits.set("val", val.clone());
    splits.set("heterologous", het.clone());
    write_splits(root.join(SPLIT_FILE), &splits)?;
    let info = SynthInfo {
        generator: concat!("cobev-synth ", env!("CARGO_PKG_VERSION")),
        config: cfg,
        split_file: SPLIT_FILE,
        occlusion_thresholds: (
            crate::labels::OCCLUSION_NONE_MAX,
            crate::labels::OCCLUSION_PARTIAL_MAX,
        ),
        intersections: inters
            .iter()
            .map(|inter| IntersectionInfo {
                inter,
                frame_ids: (0..cfg.frames_per_intersection)
                    .map(|j| cfg.frame_id(inter.index, j))
                    .collect(),
            })
            .collect(),
    };
    let info_path = root.join(SYNTH_INFO);
    let bytes = serde_json::to_vec_pretty(&info).map_err(|e| {
        cobev_data::DataError::invalid(&info_path, format!("cannot serialise: {e}"))
    })?;
    write_atomic(&info_path, &bytes)?;
    let summary = SynthSummary {
        root: root.to_path_buf(),
        frames: written.len(),
        labelled_objects: per_class.values().sum(),
        per_class,
        train: train.len(),
        val: val.len(),
        heterologous: het.len(),
        lidar_points,
        seconds: start.elapsed().as_secs_f64(),
    };
    tracing::info!(
        frames = summary.frames,
        objects = summary.labelled_objects,
        seconds = summary.seconds,
        root = %root.display(),
        "synthetic set written"
    );
    Ok(summary)
}
