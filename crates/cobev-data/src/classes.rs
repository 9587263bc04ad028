//! Class mappings of the DAIR-V2X-I and Rope3D benchmarks (see `data-specs/classes.md`).
//!
//! A [`ClassMap`] folds raw dataset type names into the class names a step needs: KITTI-export
//! names, the detector's training classes, or the evaluation classes. Lookup is
//! case-insensitive; a name without an entry is dropped. Presets reproduce the reference tools;
//! any map can be replaced by a JSON file
//! `{"name": "...", "map": {"raw": "target", ...}, "ignore": ["raw", ...]}`.
//!
//! `ignore` lists the raw names the map drops on purpose: a preset ignores the rest of its
//! dataset's vocabulary. Reading a dataset's labels ([`crate::sample::ClassList::classify`])
//! refuses a name that is neither mapped nor ignored — a typo such as `"Car "` or a class of
//! another dataset — instead of training without those objects.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{read_text, DataError, Result};

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClassMap {
    pub name: String,
    /// raw name (any case) → target name.
    pub map: BTreeMap<String, String>,
    /// Raw names (lower case) the map drops on purpose.
    #[serde(default, skip_serializing_if = "BTreeSet::is_empty")]
    pub ignore: BTreeSet<String>,
}

/// The 10 nuScenes class names CoBEV/BEVHeight train on, in the reference's order (the order
/// of the CenterPoint tasks, docs/architecture.md); also the vocabulary of the `*-eval` maps,
/// which read predictions.
pub const TRAINING_CLASSES: [&str; 10] = [
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
];

/// Names of the presets accepted by [`ClassMap::preset`].
pub const PRESETS: [&str; 9] = [
    "dair-kitti",
    "dair-official-kitti",
    "dair-train",
    "dair-train-merged",
    "dair-eval",
    "rope3d-kitti",
    "rope3d-coarse",
    "rope3d-train",
    "rope3d-eval",
];

/// A preset: `groups` (target, raw names) over a dataset's vocabulary, whose unmapped names
/// are ignored.
fn build(name: &str, vocabulary: &[&str], groups: &[(&str, &[&str])]) -> ClassMap {
    let mut map = BTreeMap::new();
    for (target, raws) in groups {
        for raw in *raws {
            map.insert(raw.to_ascii_lowercase(), target.to_string());
        }
    }
    let ignore = vocabulary
        .iter()
        .map(|r| r.to_ascii_lowercase())
        .filter(|r| !map.contains_key(r))
        .collect();
    ClassMap {
        name: name.to_string(),
        map,
        ignore,
    }
}

/// The raw DAIR-V2X-I types (the dataset's README lists ten; its converters also spell the
/// cone `traffic_cone`), plus the names of KITTI exports of it (`DontCare`, `Misc`).
const DAIR_VOCABULARY: &[&str] = &[
    "car",
    "truck",
    "van",
    "bus",
    "pedestrian",
    "cyclist",
    "tricyclist",
    "motorcyclist",
    "barrowlist",
    "trafficcone",
    "traffic_cone",
    "dontcare",
    "misc",
];

/// The raw Rope3D types seen in its labels (no source lists all twelve of the paper).
const ROPE3D_VOCABULARY: &[&str] = &[
    "car",
    "van",
    "truck",
    "bus",
    "pedestrian",
    "cyclist",
    "motorcyclist",
    "tricyclist",
    "barrow",
    "trafficcone",
    "traffic_cone",
    "unknown_unmovable",
    "unknown_movable",
    "dontcare",
];

/// The raw DAIR types `gen_info_dair` trains as `bicycle`.
const DAIR_TRAIN_BICYCLE: &[&str] = &[
    "cyclist",
    "bicycle",
    "tricyclist",
    "motorcycle",
    "motorcyclist",
    "barrowlist",
    "barrow",
];

impl ClassMap {
    /// Target name for a raw type, or `None` if the map drops it.
    pub fn get(&self, raw: &str) -> Option<&str> {
        self.map.get(&raw.to_ascii_lowercase()).map(String::as_str)
    }

    /// The distinct target names, sorted.
    pub fn targets(&self) -> Vec<&str> {
        let mut t: Vec<&str> = self.map.values().map(String::as_str).collect();
        t.sort_unstable();
        t.dedup();
        t
    }

    /// A named preset (see [`PRESETS`]).
    pub fn preset(name: &str) -> Option<ClassMap> {
        Some(match name {
            // BEVHeight/CoBEV `scripts/data_converter`: the merge of the official converter plus
            // the cyclist-like classes into Cyclist.
            "dair-kitti" => build(
                name,
                DAIR_VOCABULARY,
                &[
                    ("Car", &["car", "truck", "van", "bus"]),
                    (
                        "Cyclist",
                        &["cyclist", "tricyclist", "motorcyclist", "barrowlist"],
                    ),
                    ("Pedestrian", &["pedestrian"]),
                ],
            ),
            // The official DAIR-V2X converter with its default class merge.
            "dair-official-kitti" => build(
                name,
                DAIR_VOCABULARY,
                &[
                    ("Car", &["car", "truck", "van", "bus"]),
                    ("Pedestrian", &["pedestrian"]),
                    ("Cyclist", &["cyclist"]),
                    ("Tricyclist", &["tricyclist"]),
                    ("Motorcyclist", &["motorcyclist"]),
                    ("Barrowlist", &["barrowlist"]),
                    ("Trafficcone", &["trafficcone"]),
                ],
            ),
            // gen_info_dair: raw DAIR types → nuScenes training names. The reference looks up
            // "traffic_cone" only, so raw "TrafficCone" would be dropped there; it is kept here.
            "dair-train" => build(
                name,
                DAIR_VOCABULARY,
                &[
                    ("car", &["car", "van"]),
                    ("truck", &["truck"]),
                    ("bus", &["bus"]),
                    ("bicycle", DAIR_TRAIN_BICYCLE),
                    ("pedestrian", &["pedestrian"]),
                    ("traffic_cone", &["traffic_cone", "trafficcone"]),
                ],
            ),
            // dair-train with every vehicle type in `car`: the protocol scores car, van,
            // truck and bus as one class (Car), so a head can learn them as one.
            "dair-train-merged" => build(
                name,
                DAIR_VOCABULARY,
                &[
                    ("car", &["car", "van", "truck", "bus"]),
                    ("bicycle", DAIR_TRAIN_BICYCLE),
                    ("pedestrian", &["pedestrian"]),
                    ("traffic_cone", &["traffic_cone", "trafficcone"]),
                ],
            ),
            // det_evaluators: nuScenes prediction names → DAIR-V2X-I evaluation classes.
            "dair-eval" => build(
                name,
                &TRAINING_CLASSES,
                &[
                    ("Car", &["car", "van", "truck", "bus"]),
                    ("Pedestrian", &["pedestrian"]),
                    ("Cyclist", &["bicycle", "trailer", "motorcycle"]),
                ],
            ),
            // rope2kitti.py: Big Vehicle is written as "Bus".
            "rope3d-kitti" => build(
                name,
                ROPE3D_VOCABULARY,
                &[
                    ("Car", &["car", "van"]),
                    ("Bus", &["truck", "bus"]),
                    ("Cyclist", &["cyclist", "motorcyclist", "tricyclist"]),
                    ("Pedestrian", &["pedestrian"]),
                ],
            ),
            // The official Rope3D eval's convert_FineclsToCoarse.
            "rope3d-coarse" => build(
                name,
                ROPE3D_VOCABULARY,
                &[
                    ("car", &["car", "van"]),
                    ("big_vehicle", &["bus", "truck"]),
                    ("cyclist", &["cyclist", "motorcyclist", "tricyclist"]),
                    ("pedestrian", &["pedestrian", "barrow"]),
                ],
            ),
            // gen_info_rope3d: raw Rope3D types → nuScenes training names.
            "rope3d-train" => build(
                name,
                ROPE3D_VOCABULARY,
                &[
                    ("car", &["car", "van"]),
                    ("truck", &["truck"]),
                    ("bus", &["bus"]),
                    ("bicycle", &["cyclist"]),
                    ("trailer", &["tricyclist"]),
                    ("motorcycle", &["motorcyclist"]),
                    ("pedestrian", &["pedestrian"]),
                    ("traffic_cone", &["trafficcone", "traffic_cone"]),
                ],
            ),
            // det_evaluators for Rope3D: like DAIR, except truck and bus → Bus.
            "rope3d-eval" => build(
                name,
                &TRAINING_CLASSES,
                &[
                    ("Car", &["car", "van"]),
                    ("Bus", &["truck", "bus"]),
                    ("Pedestrian", &["pedestrian"]),
                    ("Cyclist", &["bicycle", "trailer", "motorcycle"]),
                ],
            ),
            _ => return None,
        })
    }

    /// Reads a map from a JSON file; keys are lower-cased so lookups stay case-insensitive.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<ClassMap> {
        let path = path.as_ref();
        let mut m: ClassMap = serde_json::from_str(&read_text(path)?)
            .map_err(|e| DataError::invalid(path, format!("not a class map: {e}")))?;
        m.map = m
            .map
            .into_iter()
            .map(|(k, v)| (k.to_ascii_lowercase(), v))
            .collect();
        m.ignore = m.ignore.iter().map(|k| k.to_ascii_lowercase()).collect();
        Ok(m)
    }

    /// A preset name or a path to a JSON map.
    pub fn load(spec: &str) -> Result<ClassMap> {
        match Self::preset(spec) {
            Some(m) => Ok(m),
            None if Path::new(spec).exists() => Self::from_json_file(spec),
            None => Err(DataError::invalid(
                spec,
                format!(
                    "neither a class-map preset ({}) nor an existing file",
                    PRESETS.join(", ")
                ),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_resolve_case_insensitively() {
        for p in PRESETS {
            assert!(ClassMap::preset(p).is_some(), "{p}");
        }
        let m = ClassMap::preset("dair-kitti").unwrap();
        assert_eq!(m.get("Truck"), Some("Car"));
        assert_eq!(m.get("Barrowlist"), Some("Cyclist"));
        assert_eq!(m.get("TrafficCone"), None);
        assert_eq!(m.targets(), vec!["Car", "Cyclist", "Pedestrian"]);
        let r = ClassMap::preset("rope3d-coarse").unwrap();
        assert_eq!(r.get("barrow"), Some("pedestrian"));
        assert_eq!(r.get("unknown_unmovable"), None);
        assert!(r.ignore.contains("unknown_unmovable") && r.ignore.contains("trafficcone"));
        assert!(
            !r.ignore.contains("car"),
            "a mapped name is not also ignored"
        );
        assert!(m.ignore.contains("trafficcone") && m.ignore.contains("dontcare"));
        assert_eq!(
            ClassMap::preset("rope3d-eval").unwrap().get("truck"),
            Some("Bus")
        );
    }

    #[test]
    fn json_map_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.json");
        std::fs::write(
            &p,
            r#"{"name":"mine","map":{"Car":"vehicle","BUS":"vehicle"}}"#,
        )
        .unwrap();
        let m = ClassMap::load(p.to_str().unwrap()).unwrap();
        assert_eq!(m.get("bus"), Some("vehicle"));
        assert!(ClassMap::load("no-such-preset").is_err());
        std::fs::write(&p, "{").unwrap();
        let e = ClassMap::from_json_file(&p).unwrap_err();
        assert!(e.to_string().contains("m.json"), "{e}");
    }
}
