use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use cobev_data::classes::ClassMap;
use cobev_data::dataset::Source;
use cobev_data::formats::dair::DairDataset;
use cobev_data::formats::kitti_layout::KittiLayout;
use cobev_data::formats::rope3d::Rope3dDataset;
use cobev_data::sample::{Sample, SampleOptions};

/// Print a frame's calibration and objects and write a PNG of its boxes (image + BEV).
#[derive(clap::Args)]
pub struct Args {
    /// Dataset root: DAIR-V2X-I native (data_info.json), Rope3D (full or flat demo layout) or a
    /// KITTI-format export (training/ + ImageSets/).
    pub root: PathBuf,
    /// Frame id (DAIR/KITTI) or token (Rope3D); the dataset's first frame when omitted.
    pub id: Option<String>,
    /// Layout of the dataset; detected from its files by default.
    #[arg(long, value_enum, default_value_t = Format::Auto)]
    pub format: Format,
    /// Where to write the PNG [default: inspect-<id>.png in the current folder].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Auto,
    Dair,
    Rope3d,
    Kitti,
}

/// Opens a dataset root in the given (or detected) layout.
pub fn open_source(root: &Path, format: Format) -> anyhow::Result<Source> {
    let format = match format {
        Format::Auto if root.join("ImageSets").is_dir() => Format::Kitti,
        Format::Auto if root.join(cobev_data::formats::dair::DATA_INFO).is_file() => Format::Dair,
        Format::Auto => Format::Rope3d,
        f => f,
    };
    Ok(match format {
        Format::Dair => Source::Dair(DairDataset::open(root)?),
        Format::Kitti => Source::Kitti(KittiLayout::open(root)?),
        _ => Source::Rope3d(Rope3dDataset::open(root)?),
    })
}

fn first_id(src: &Source) -> anyhow::Result<String> {
    let id = match src {
        Source::Dair(d) => d.ids().next().map(String::from),
        Source::Rope3d(d) => d.tokens().first().cloned(),
        Source::Kitti(d) => d.ids()?.first().cloned(),
    };
    id.with_context(|| format!("{}: the dataset has no frames", src.root().display()))
}

/// Loads a sample with every raw class kept (the class map only matters for training), and its
/// DAIR point cloud when the file exists.
pub fn load_sample(src: &Source, id: &str) -> anyhow::Result<Sample> {
    let preset = match src {
        Source::Rope3d(_) => "rope3d-train",
        _ => "dair-train",
    };
    let map = ClassMap::preset(preset).context("built-in class map")?;
    let mut opts = SampleOptions::with_map(map);
    if let Source::Dair(d) = src {
        opts.load_points = d.pointcloud_path(id).is_ok_and(|p| p.is_file());
    }
    Ok(src.load(id, &opts)?)
}

/// The calibration and object summary `cobev inspect` prints.
pub fn summary(s: &Sample) -> String {
    let c = &s.calib;
    let g = &s.ground;
    let (w, h) = c.image_size;
    let vfov = 2.0 * (h as f64 / (2.0 * c.fy())).atan().to_degrees();
    let axis = c.cam2ego.fixed_view::<3, 1>(0, 2).into_owned();
    let mut out = String::new();
    let mut line = |t: String| {
        out.push_str(&t);
        out.push('\n');
    };
    line(format!("frame {}", s.id));
    line(format!("  image            {w} x {h} px"));
    line(format!(
        "  focal length     fx {:.2}  fy {:.2} px",
        c.fx(),
        c.fy()
    ));
    line(format!(
        "  principal point  cx {:.2}  cy {:.2} px",
        c.cx(),
        c.cy()
    ));
    line(format!(
        "  field of view    H {:.2}°  V {:.2}°",
        c.hfov_deg(),
        vfov
    ));
    line(format!(
        "  camera height    {:.3} m above the ground plane",
        g.camera_height()
    ));
    line(format!(
        "  pitch            {:.2}° (optical axis below the ground plane)",
        g.pitch_down_deg()
    ));
    line(format!(
        "  roll             {:.2}° (camera x axis against the ground plane)",
        g.roll_deg()
    ));
    line(format!(
        "  camera in ego    x {:.3}  y {:.3}  z {:.3} m, axis yaw {:.2}°",
        c.cam2ego[(0, 3)],
        c.cam2ego[(1, 3)],
        c.cam2ego[(2, 3)],
        axis.y.atan2(axis.x).to_degrees()
    ));
    let mut counts: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for o in &s.objects {
        let e = counts.entry(o.class_raw.as_str()).or_default();
        if o.ego_box.is_some() {
            e.0 += 1;
        } else {
            e.1 += 1;
        }
    }
    let n3: usize = counts.values().map(|c| c.0).sum();
    let n2: usize = counts.values().map(|c| c.1).sum();
    line(format!(
        "  objects          {n3} with 3D boxes, {n2} 2D-only"
    ));
    for (k, (a, b)) in &counts {
        let extra = if *b > 0 {
            format!(" (+{b} 2D-only)")
        } else {
            String::new()
        };
        line(format!("    {k:<18} {a}{extra}"));
    }
    out
}

/// Writes the overlay + BEV panel of a sample.
pub fn write_panel(s: &Sample, out: &Path) -> anyhow::Result<()> {
    let boxes = cobev_viz::sample_boxes(s);
    let title = format!("{} BEV (m)", short(&s.id));
    let points = s.points.as_deref().unwrap_or(&[]);
    let panel = cobev_viz::inspect_panel(&s.image, &s.calib, &boxes, points, &title);
    cobev_viz::save_png(&panel, out)?;
    Ok(())
}

/// The first 24 characters of an id (Rope3D tokens are 60 long).
fn short(id: &str) -> String {
    id.chars().take(24).collect()
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let src = open_source(&a.root, a.format)?;
    let id = match a.id {
        Some(id) => id,
        None => first_id(&src)?,
    };
    let s = load_sample(&src, &id)?;
    print!("{}", summary(&s));
    let out = a
        .out
        .unwrap_or_else(|| PathBuf::from(format!("inspect-{}.png", short(&id))));
    write_panel(&s, &out)?;
    println!(
        "  picture          {} (left: 3D boxes on the image, right: BEV)",
        out.display()
    );
    Ok(())
}
