//! The official split JSON (`single-infrastructure-split-data.json`).

use std::collections::HashMap;
use std::path::Path;

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use crate::error::{read_text, DataError, Result};

use super::*;

// ---------------------------------------------------------------------------------------------
// Split json

/// A split file `{"train": [ids], "val": [ids], "test": [ids], …}`: any set of named splits,
/// kept in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Splits {
    pub splits: Vec<(String, Vec<String>)>,
}

impl Splits {
    pub fn get(&self, name: &str) -> Option<&[String]> {
        self.splits
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.splits.iter().map(|(n, _)| n.as_str())
    }

    /// Adds or replaces a split.
    pub fn set(&mut self, name: &str, ids: Vec<String>) {
        match self.splits.iter_mut().find(|(n, _)| n == name) {
            Some(slot) => slot.1 = ids,
            None => self.splits.push((name.to_string(), ids)),
        }
    }
}

struct SplitsVisitor;

impl<'de> serde::de::Visitor<'de> for SplitsVisitor {
    type Value = Splits;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object mapping split names to lists of id strings")
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(
        self,
        mut a: A,
    ) -> std::result::Result<Splits, A::Error> {
        let mut s = Splits::default();
        while let Some((k, v)) = a.next_entry::<String, Vec<String>>()? {
            if s.get(&k).is_some() {
                return Err(serde::de::Error::custom(format!(
                    "split `{k}` appears twice"
                )));
            }
            s.splits.push((k, v));
        }
        Ok(s)
    }
}

impl<'de> serde::Deserialize<'de> for Splits {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        d.deserialize_map(SplitsVisitor)
    }
}

impl Serialize for Splits {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.splits.len()))?;
        for (k, v) in &self.splits {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// Reads a split file. Ids must be strings, unique within a split (a duplicate is an error
/// naming both positions).
pub fn read_splits(path: impl AsRef<Path>) -> Result<Splits> {
    let path = path.as_ref();
    let s: Splits = serde_json::from_str(&read_text(path)?).map_err(|e| json_err(path, e))?;
    for (name, ids) in &s.splits {
        let mut seen: HashMap<&str, usize> = HashMap::with_capacity(ids.len());
        for (i, id) in ids.iter().enumerate() {
            if let Some(first) = seen.insert(id.as_str(), i) {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "split `{name}`: frame `{id}` is listed twice (entries {first} and {i}, \
                         0-based); ids must be unique"
                    ),
                ));
            }
        }
    }
    Ok(s)
}

/// Writes a split file atomically, byte-compatible with the official one (Python style).
pub fn write_splits(path: impl AsRef<Path>, s: &Splits) -> Result<()> {
    write_py_json(path.as_ref(), s)
}
