//! JSON helpers of the DAIR-V2X-I files: numbers-or-strings, errors that name the file, the
//! object and the field, and Python `json.dump`-style writing.

use std::io;
use std::path::Path;

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};
use serde_json::{Map, Value};

use crate::error::{read_text, write_atomic, DataError, Result};

// ---------------------------------------------------------------------------------------------
// JSON helpers: numbers-or-strings, errors that name the file, the object and the field.

pub(super) fn json_err(path: &Path, e: serde_json::Error) -> DataError {
    if e.line() > 0 {
        DataError::parse(path, e.line(), format!("invalid JSON: {e}"))
    } else {
        DataError::invalid(path, format!("invalid JSON: {e}"))
    }
}

pub(super) fn read_json(path: &Path) -> Result<Value> {
    serde_json::from_str(&read_text(path)?).map_err(|e| json_err(path, e))
}

/// Where in a file a value sits, for error messages (`object 3: field `2d_box.xmin``).
#[derive(Clone, Copy)]
pub(super) struct At<'a> {
    pub(super) path: &'a Path,
    pub(super) ctx: &'a str,
}

impl At<'_> {
    pub(super) fn err(&self, field: &str, msg: impl std::fmt::Display) -> DataError {
        let pre = if self.ctx.is_empty() {
            String::new()
        } else {
            format!("{}: ", self.ctx)
        };
        DataError::invalid(self.path, format!("{pre}field `{field}`: {msg}"))
    }

    pub(super) fn obj<'v>(&self, v: &'v Value, field: &str) -> Result<&'v Map<String, Value>> {
        v.as_object()
            .ok_or_else(|| self.err(field, format!("expected an object, found {}", kind_of(v))))
    }

    pub(super) fn get<'v>(
        &self,
        m: &'v Map<String, Value>,
        key: &str,
        field: &str,
    ) -> Result<&'v Value> {
        m.get(key).ok_or_else(|| self.err(field, "missing"))
    }

    pub(super) fn num(&self, v: &Value, field: &str) -> Result<f64> {
        let x = match v {
            Value::Number(n) => n
                .as_f64()
                .ok_or_else(|| self.err(field, format!("`{n}` is not representable")))?,
            Value::String(s) => s
                .trim()
                .parse::<f64>()
                .map_err(|_| self.err(field, format!("`{s}` is not a number")))?,
            other => {
                return Err(self.err(
                    field,
                    format!("expected a number, found {}", kind_of(other)),
                ))
            }
        };
        if !x.is_finite() {
            return Err(self.err(field, format!("`{x}` is not finite")));
        }
        Ok(x)
    }

    pub(super) fn num_key(&self, m: &Map<String, Value>, key: &str, field: &str) -> Result<f64> {
        self.num(self.get(m, key, field)?, field)
    }

    pub(super) fn state(&self, m: &Map<String, Value>, key: &str) -> Result<i32> {
        let x = self.num_key(m, key, key)?;
        if x.fract() != 0.0 || !(0.0..=2.0).contains(&x) {
            return Err(self.err(key, format!("`{x}` is not one of 0, 1, 2")));
        }
        Ok(x as i32)
    }

    pub(super) fn nums(&self, v: &Value, field: &str) -> Result<Vec<f64>> {
        let a = v
            .as_array()
            .ok_or_else(|| self.err(field, format!("expected a list, found {}", kind_of(v))))?;
        a.iter()
            .enumerate()
            .map(|(i, x)| self.num(x, &format!("{field}[{i}]")))
            .collect()
    }

    pub(super) fn string(&self, m: &Map<String, Value>, key: &str) -> Result<String> {
        match self.get(m, key, key)? {
            Value::String(s) => Ok(s.clone()),
            other => Err(self.err(key, format!("expected a string, found {}", kind_of(other)))),
        }
    }
}

pub(super) fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

pub(super) fn extras(m: &Map<String, Value>, known: &[&str]) -> Map<String, Value> {
    m.iter()
        .filter(|(k, _)| !known.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// serde_json formatter reproducing Python's `json.dump` defaults (`", "`, `": "`).
pub(super) struct PyFormatter;

impl serde_json::ser::Formatter for PyFormatter {
    fn begin_array_value<W: ?Sized + io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> io::Result<()> {
        if first {
            Ok(())
        } else {
            w.write_all(b", ")
        }
    }
    fn begin_object_key<W: ?Sized + io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> io::Result<()> {
        if first {
            Ok(())
        } else {
            w.write_all(b", ")
        }
    }
    fn begin_object_value<W: ?Sized + io::Write>(&mut self, w: &mut W) -> io::Result<()> {
        w.write_all(b": ")
    }
}

pub(super) fn to_py_json<T: Serialize + ?Sized>(v: &T, path: &Path) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut out, PyFormatter);
    v.serialize(&mut ser)
        .map_err(|e| DataError::invalid(path, format!("cannot serialise: {e}")))?;
    Ok(out)
}

pub(super) fn write_py_json<T: Serialize + ?Sized>(path: &Path, v: &T) -> Result<()> {
    write_atomic(path, &to_py_json(v, path)?)
}

/// Serialises `(key, value)` pairs in the given order, then the extra keys (sorted).
pub(super) struct Ordered<'a> {
    pub(super) fields: Vec<(&'a str, Value)>,
    pub(super) extra: &'a Map<String, Value>,
}

impl Serialize for Ordered<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.fields.len() + self.extra.len()))?;
        for (k, v) in &self.fields {
            m.serialize_entry(k, v)?;
        }
        for (k, v) in self.extra {
            if !self.fields.iter().any(|(f, _)| f == k) {
                m.serialize_entry(k, v)?;
            }
        }
        m.end()
    }
}

pub(super) fn jnum(x: f64) -> Value {
    serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)
}

pub(super) fn jobj(pairs: &[(&str, f64)]) -> Value {
    Value::Object(
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), jnum(*v)))
            .collect(),
    )
}
