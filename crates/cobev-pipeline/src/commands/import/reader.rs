//! Reading `torch.save` files without Python: the zip archive torch ≥ 1.6 writes (one
//! `<archive>/data.pkl` pickle, one `<archive>/data/<key>` entry per storage), unpickled with
//! candle's pickle machine (`candle_core::pickle`).
//!
//! candle's own loaders (`PthTensors`, `read_all`) are not used for the tensors: they refuse
//! every non-contiguous view, and they print and skip a tensor they cannot decode (an int32
//! buffer, say), which would surface later as a "missing" key. Here a tensor's storage is read
//! once and every view of it is gathered with its own offset and strides, bounds-checked, and
//! an undecodable entry is an error naming its key.
//!
//! What candle's unpickler reads: pickle protocol 2 (torch.save's default, also Lightning's),
//! tensors of `Float`, `Double`, `Half`, `BFloat16`, `Long` and `Byte` storages. Other
//! storage types (int32, int16, bool) are refused with the key named; a file written with a
//! higher pickle protocol fails with the op-code it does not know.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::pickle::{Object, Stack, TensorInfo};
use candle_core::{DType, Device, Tensor};

use crate::error::{PipelineError, Result};

/// The state_dict of a `torch.save` file and what lies beside it.
#[derive(Debug)]
pub struct TorchFile {
    pub path: PathBuf,
    /// Whether the weights were under a top-level `state_dict` key (Lightning, mmcv) rather
    /// than being the top-level dict itself (torchvision's releases).
    pub nested: bool,
    /// Every tensor of the state_dict by its key, in the dtype it was saved in.
    pub tensors: BTreeMap<String, Tensor>,
    /// State-dict entries that are not tensors (`_metadata` aside): module extra state.
    pub non_tensors: Vec<String>,
    /// The top-level entries other than `state_dict`, converted to JSON (tensors become
    /// `"<tensor [dims] dtype>"`; see [`object_to_json`]). Empty for a plain state_dict.
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn err(path: &Path, msg: impl Into<String>) -> PipelineError {
    PipelineError::checkpoint(path, msg)
}

/// The zip magic every `torch.save` file of torch ≥ 1.6 starts with.
pub fn is_torch_zip(path: &Path) -> Result<bool> {
    cobev_data::error::check_regular_file(path)?;
    let mut magic = [0u8; 4];
    let mut f = std::fs::File::open(path)
        .map_err(|e| PipelineError::Data(cobev_data::DataError::io(path, e)))?;
    Ok(f.read_exact(&mut magic).is_ok() && magic == *b"PK\x03\x04")
}

type Zip = zip::ZipArchive<std::io::BufReader<std::fs::File>>;

impl TorchFile {
    /// Reads every tensor of the file's state_dict (see the module docs).
    pub fn open(path: &Path) -> Result<Self> {
        if !path.exists() {
            return Err(err(path, "no such file"));
        }
        if !is_torch_zip(path)? {
            return Err(err(
                path,
                "not a PyTorch checkpoint: torch.save files (torch >= 1.6) are zip archives, \
                 this one does not start with the zip signature (a file of the legacy \
                 torch.save format needs `torch.save(torch.load(f), f2)` in a recent torch \
                 first)",
            ));
        }
        let file = std::fs::File::open(path)
            .map_err(|e| PipelineError::Data(cobev_data::DataError::io(path, e)))?;
        let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
            .map_err(|e| err(path, format!("cannot read the zip archive: {e}")))?;
        let names = zip
            .file_names()
            .map(|n| n.map(|n| n.into_owned()))
            .collect::<std::result::Result<Vec<String>, _>>()
            .map_err(|e| err(path, format!("cannot list the zip archive: {e}")))?;
        let pkls: Vec<&String> = names.iter().filter(|n| n.ends_with("data.pkl")).collect();
        let pkl = match pkls.as_slice() {
            [one] => (*one).clone(),
            [] => {
                return Err(err(
                    path,
                    "a zip archive without a `data.pkl`: not written by torch.save",
                ))
            }
            many => {
                return Err(err(
                    path,
                    format!(
                        "{} pickles ({}): a TorchScript or other multi-object archive, not a \
                         torch.save state_dict",
                        many.len(),
                        many.iter()
                            .map(|s| s.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ))
            }
        };
        let archive = pkl.strip_suffix("data.pkl").unwrap_or_default().to_string();
        check_byteorder(&mut zip, &archive, path)?;
        let top = unpickle(&mut zip, &pkl, path)?;
        let Object::Dict(entries) = top else {
            return Err(err(
                path,
                format!(
                    "holds a {}, not a dict: expected a state_dict or a checkpoint dict with a \
                     `state_dict` entry",
                    describe(&top)
                ),
            ));
        };
        let mut state = None;
        let mut extra = serde_json::Map::new();
        let mut rest = Vec::new();
        for (k, v) in entries {
            match (&k, &v) {
                (Object::Unicode(name), Object::Dict(_)) if name == "state_dict" => {
                    state = Some(v);
                }
                _ => rest.push((k, v)),
            }
        }
        let (nested, state_entries) = match state {
            Some(Object::Dict(sd)) => {
                for (k, v) in rest {
                    extra.insert(key_string(&k), object_to_json(&v));
                }
                (true, sd)
            }
            _ => (false, rest),
        };
        // The tensors of the state dict, then their data.
        let dir = Path::new(archive.trim_end_matches('/')).join("data");
        let mut infos = Vec::new();
        let mut non_tensors = Vec::new();
        for (k, v) in state_entries {
            let Object::Unicode(name) = &k else {
                non_tensors.push(key_string(&k));
                continue;
            };
            let name = name.clone();
            if !well_formed(&v) {
                return Err(err(
                    path,
                    format!("state_dict entry `{name}`: a malformed tensor record in the pickle"),
                ));
            }
            match v.into_tensor_info(k, &dir) {
                Ok(Some(info)) => infos.push(info),
                Ok(None) if name == "_metadata" => {}
                Ok(None) => non_tensors.push(name),
                Err(e) => {
                    return Err(err(
                        path,
                        format!("state_dict entry `{name}`: {}", first_line(&e)),
                    ));
                }
            }
        }
        let tensors = read_tensors(&mut zip, &infos, path)?;
        Ok(TorchFile {
            path: path.to_path_buf(),
            nested,
            tensors,
            non_tensors,
            extra,
        })
    }
}

fn check_byteorder(zip: &mut Zip, archive: &str, path: &Path) -> Result<()> {
    // Files of torch < 1.10 have no `byteorder` entry; they are little-endian.
    let Ok(mut f) = zip.by_name(&format!("{archive}byteorder")) else {
        return Ok(());
    };
    let mut s = String::new();
    f.read_to_string(&mut s)
        .map_err(|e| err(path, format!("cannot read `{archive}byteorder`: {e}")))?;
    if s.trim() != "little" {
        return Err(err(
            path,
            format!(
                "written on a `{}`-endian machine; only little-endian files are read",
                s.trim()
            ),
        ));
    }
    Ok(())
}

fn unpickle(zip: &mut Zip, pkl: &str, path: &Path) -> Result<Object> {
    let mut entry = zip
        .by_name(pkl)
        .map_err(|e| err(path, format!("cannot open `{pkl}`: {e}")))?;
    let mut bytes = Vec::new();
    (&mut entry)
        .take(MAX_PICKLE_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| err(path, format!("cannot read `{pkl}`: {e}")))?;
    if bytes.len() as u64 > MAX_PICKLE_BYTES {
        return Err(err(
            path,
            format!("`{pkl}` is larger than {MAX_PICKLE_BYTES} bytes: not a checkpoint's pickle"),
        ));
    }
    let bad = |msg: String| {
        err(
            path,
            format!(
                "cannot unpickle `{pkl}`: {msg} (torch.save writes pickle protocol 2 unless \
                 told otherwise; that is what this reader knows)"
            ),
        )
    };
    check_pickle(&bytes).map_err(bad)?;
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut std::io::Cursor::new(bytes))
        .and_then(|_| stack.finalize())
        .map_err(|e| bad(first_line(&e)))
}

/// 1 GiB: a checkpoint's pickle holds names and small values (the tensors are separate
/// entries); a 500 MB checkpoint's is a few MB.
const MAX_PICKLE_BYTES: u64 = 1 << 30;
/// Nesting deeper than this is no state_dict (theirs is a handful of levels).
const MAX_PICKLE_DEPTH: u32 = 512;
/// Objects the unpickled tree may hold, memo copies counted.
const MAX_PICKLE_NODES: u64 = 50_000_000;

/// Walks the op-codes of a pickle before candle's machine runs it, simulating only the depth
/// and the size of each stack value, and refuses what that machine would not survive: a LONG1
/// of more than 8 bytes (its decoder overflows a shift), nesting deep enough to overflow the
/// native stack when the tree is dropped, and memo copies (`BINGET` clones the object) that
/// multiply the tree past any memory. Op-codes and argument sizes are those of
/// `candle_core::pickle::OpCode` (pickle protocol 2).
fn check_pickle(b: &[u8]) -> std::result::Result<(), String> {
    const MARK: (u32, u64) = (u32::MAX, 0);
    let mut stack: Vec<(u32, u64)> = Vec::new();
    let mut memo: HashMap<u32, (u32, u64)> = HashMap::new();
    let mut i = 0usize;
    let take = |i: &mut usize, n: usize| -> std::result::Result<&[u8], String> {
        let s = b
            .get(*i..*i + n)
            .ok_or_else(|| format!("truncated at byte {}", *i))?;
        *i += n;
        Ok(s)
    };
    let le = |s: &[u8]| s.iter().rev().fold(0u64, |a, &x| (a << 8) | x as u64);
    let pop = |stack: &mut Vec<(u32, u64)>, at: usize| {
        stack
            .pop()
            .filter(|v| *v != MARK)
            .ok_or_else(|| format!("stack underflow at byte {at}"))
    };
    let to_mark = |stack: &mut Vec<(u32, u64)>, at: usize| {
        let m = stack
            .iter()
            .rposition(|v| *v == MARK)
            .ok_or_else(|| format!("no mark at byte {at}"))?;
        let items = stack.split_off(m + 1);
        stack.pop();
        Ok::<_, String>(items)
    };
    // A value built from `parts`: one level deeper, the sizes summed.
    let join = |parts: &[(u32, u64)]| -> std::result::Result<(u32, u64), String> {
        let depth = parts.iter().map(|p| p.0).max().unwrap_or(0) + 1;
        let size = parts.iter().fold(1u64, |a, p| a.saturating_add(p.1));
        if depth > MAX_PICKLE_DEPTH {
            return Err(format!(
                "objects nested deeper than {MAX_PICKLE_DEPTH} levels"
            ));
        }
        if size > MAX_PICKLE_NODES {
            return Err(format!(
                "more than {MAX_PICKLE_NODES} objects (memo copies counted)"
            ));
        }
        Ok((depth, size))
    };
    loop {
        let at = i;
        let op = *take(&mut i, 1)?.first().expect("one byte");
        match op {
            0x80 => {
                take(&mut i, 1)?;
            }
            b'c' => {
                for _ in 0..2 {
                    let n = b[i..]
                        .iter()
                        .position(|&c| c == b'\n')
                        .ok_or_else(|| format!("unterminated GLOBAL at byte {at}"))?;
                    i += n + 1;
                }
                stack.push((1, 1));
            }
            // `d` (DICT) is read as an empty dict by candle's machine, as here.
            b'K' | b'M' | b'J' | b'G' | b'X' | b'N' | 0x88 | 0x89 | b')' | b'}' | b'd' | b']'
            | 0x8a => {
                match op {
                    b'K' => drop(take(&mut i, 1)?),
                    b'M' => drop(take(&mut i, 2)?),
                    b'J' => drop(take(&mut i, 4)?),
                    b'G' => drop(take(&mut i, 8)?),
                    b'X' => {
                        let n = le(take(&mut i, 4)?) as usize;
                        take(&mut i, n)?;
                    }
                    0x8a => {
                        let n = take(&mut i, 1)?[0] as usize;
                        if n > 8 {
                            return Err(format!(
                                "an integer of {n} bytes at byte {at} (at most 8 are read)"
                            ));
                        }
                        take(&mut i, n)?;
                    }
                    _ => {}
                }
                stack.push((1, 1));
            }
            b'(' => stack.push(MARK),
            b'q' | b'r' => {
                let id = le(take(&mut i, if op == b'q' { 1 } else { 4 })?) as u32;
                let top = *stack
                    .last()
                    .filter(|v| **v != MARK)
                    .ok_or_else(|| format!("nothing to memoize at byte {at}"))?;
                memo.insert(id, top);
            }
            b'h' | b'j' => {
                let id = le(take(&mut i, if op == b'h' { 1 } else { 4 })?) as u32;
                let v = *memo
                    .get(&id)
                    .ok_or_else(|| format!("memo {id} unset at byte {at}"))?;
                // The machine clones the object: its size counts again.
                let total = stack.iter().fold(v.1, |a, s| a.saturating_add(s.1));
                if total > MAX_PICKLE_NODES {
                    return Err(format!(
                        "more than {MAX_PICKLE_NODES} objects (memo copies counted)"
                    ));
                }
                stack.push(v);
            }
            b't' => {
                let items = to_mark(&mut stack, at)?;
                stack.push(join(&items)?);
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut parts = Vec::with_capacity(n);
                for _ in 0..n {
                    parts.push(pop(&mut stack, at)?);
                }
                stack.push(join(&parts)?);
            }
            b'Q' => {
                let v = pop(&mut stack, at)?;
                stack.push(join(&[v])?);
            }
            b'R' | b'b' | 0x81 => {
                let (a, c) = (pop(&mut stack, at)?, pop(&mut stack, at)?);
                stack.push(join(&[a, c])?);
            }
            b'a' | b's' | b'e' | b'u' => {
                let mut parts = match op {
                    b'a' => vec![pop(&mut stack, at)?],
                    b's' => vec![pop(&mut stack, at)?, pop(&mut stack, at)?],
                    _ => to_mark(&mut stack, at)?,
                };
                parts.push(pop(&mut stack, at)?);
                stack.push(join(&parts)?);
            }
            b'.' => return Ok(()),
            other => return Err(format!("unknown op-code {other} at byte {at}")),
        }
    }
}

/// Reads the storages of `infos` (each once) and gathers every tensor from its storage.
fn read_tensors(
    zip: &mut Zip,
    infos: &[TensorInfo],
    path: &Path,
) -> Result<BTreeMap<String, Tensor>> {
    let mut uses: HashMap<&str, usize> = HashMap::new();
    for i in infos {
        *uses.entry(i.path.as_str()).or_default() += 1;
    }
    let mut cache: HashMap<&str, Vec<u8>> = HashMap::new();
    let mut out = BTreeMap::new();
    for info in infos {
        let key = info.path.as_str();
        if !cache.contains_key(key) {
            let mut entry = zip.by_name(key).map_err(|e| {
                err(
                    path,
                    format!("`{}`: its storage `{key}` is missing: {e}", info.name),
                )
            })?;
            // Not `with_capacity(entry.size())`: the size is the file's claim, the data is real.
            let mut bytes = Vec::new();
            entry
                .read_to_end(&mut bytes)
                .map_err(|e| err(path, format!("`{}`: cannot read `{key}`: {e}", info.name)))?;
            cache.insert(key, bytes);
        }
        let t = gather(&cache[key], info)
            .map_err(|msg| err(path, format!("state_dict entry `{}`: {msg}", info.name)))?;
        out.insert(info.name.clone(), t);
        let n = uses.get_mut(key).expect("counted above");
        *n -= 1;
        if *n == 0 {
            cache.remove(key);
        }
    }
    Ok(out)
}

/// 16 GiB: far beyond any weight tensor, small enough that a corrupt shape is refused before
/// an allocation the machine cannot make.
const MAX_TENSOR_BYTES: usize = 1 << 34;

/// The tensor `info` describes, copied out of its storage's bytes (any strides).
fn gather(storage: &[u8], info: &TensorInfo) -> std::result::Result<Tensor, String> {
    let size = info.dtype.size_in_bytes();
    let dims = info.layout.dims();
    let strides = info.layout.stride();
    let offset = info.layout.start_offset() / size;
    let have = storage.len() / size;
    if have < info.storage_size {
        return Err(format!(
            "its storage holds {have} elements, the pickle says {}: the file is truncated",
            info.storage_size
        ));
    }
    if dims.len() != strides.len() {
        return Err(format!(
            "shape {dims:?} with strides {strides:?}: not the same number of dimensions"
        ));
    }
    let n = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|n| n.checked_mul(size).is_some_and(|b| b <= MAX_TENSOR_BYTES))
        .ok_or_else(|| format!("shape {dims:?} is larger than a tensor of this reader may be"))?;
    let mut data = Vec::with_capacity(n * size);
    if n > 0 {
        let reach = dims.iter().zip(strides).try_fold(offset, |acc, (&d, &s)| {
            (d - 1).checked_mul(s).and_then(|x| x.checked_add(acc))
        });
        match reach {
            Some(last) if last < info.storage_size => {}
            _ => {
                return Err(format!(
                    "a view of shape {dims:?}, strides {strides:?}, offset {offset} reaches past \
                     its storage of {} elements",
                    info.storage_size
                ))
            }
        }
        if info.layout.is_contiguous() {
            data.extend_from_slice(&storage[offset * size..(offset + n) * size]);
        } else {
            // Row-major walk over the view's indices.
            let mut idx = vec![0usize; dims.len()];
            for _ in 0..n {
                let e = offset + idx.iter().zip(strides).map(|(i, s)| i * s).sum::<usize>();
                data.extend_from_slice(&storage[e * size..(e + 1) * size]);
                for d in (0..dims.len()).rev() {
                    idx[d] += 1;
                    if idx[d] < dims[d] {
                        break;
                    }
                    idx[d] = 0;
                }
            }
        }
    }
    Tensor::from_raw_buffer(&data, info.dtype, dims, &Device::Cpu).map_err(|e| first_line(&e))
}

/// A candle error's message without the backtrace candle appends when `RUST_BACKTRACE` is set.
fn first_line(e: &candle_core::Error) -> String {
    e.to_string().lines().next().unwrap_or_default().to_string()
}

/// Whether candle's `into_tensor_info` can look at `o` without panicking: it takes tuple items
/// with `Vec::remove`, which panics on a short tuple. This mirrors each of those calls (the
/// `torch._utils` rebuild functions and the persistent storage id); everything else it reads
/// with checked conversions.
fn well_formed(o: &Object) -> bool {
    fn class(o: &Object) -> Option<(&str, &str)> {
        match o {
            Object::Class {
                module_name,
                class_name,
            } => Some((module_name.as_str(), class_name.as_str())),
            _ => None,
        }
    }
    // `_rebuild_tensor_v2(storage, offset, size, stride, ...)`, storage = persistent id
    // ('storage', class, key, location, numel). candle multiplies the offset by the element
    // size unchecked, so it must be a sane element count too.
    fn tensor_args(args: &Object) -> bool {
        match args {
            Object::Tuple(a) => {
                a.len() >= 4
                    && match &a[1] {
                        Object::Int(v) => *v >= 0,
                        Object::Long(v) => (0..=1i64 << 40).contains(v),
                        _ => true,
                    }
                    && match &a[0] {
                        Object::PersistentLoad(id) => match id.as_ref() {
                            Object::Tuple(s) => s.len() >= 5,
                            _ => true,
                        },
                        _ => true,
                    }
            }
            _ => true,
        }
    }
    fn rebuild(callable: &Object, args: &Object) -> bool {
        match class(callable) {
            Some(("torch._utils", "_rebuild_tensor_v2")) => tensor_args(args),
            _ => true,
        }
    }
    let Object::Reduce { callable, args } = o else {
        return true;
    };
    match (class(callable), args.as_ref()) {
        (Some(("torch._tensor", "_rebuild_from_type_v2")), Object::Tuple(a)) => {
            a.len() >= 3 && rebuild(&a[0], &a[2])
        }
        (Some(("torch._utils", "_rebuild_parameter")), Object::Tuple(a)) => match a.first() {
            Some(Object::Reduce { callable, args }) => rebuild(callable, args),
            Some(_) => true,
            None => false,
        },
        _ => rebuild(callable, args),
    }
}

/// A dict key as a string (pickled dicts may have int or tuple keys).
fn key_string(k: &Object) -> String {
    match k {
        Object::Unicode(s) => s.clone(),
        Object::Int(i) => i.to_string(),
        Object::Long(i) => i.to_string(),
        other => describe(other),
    }
}

/// A short description of a pickled object for messages.
fn describe(o: &Object) -> String {
    match o {
        Object::Class {
            module_name,
            class_name,
        } => format!("{module_name}.{class_name}"),
        Object::Reduce { callable, .. } | Object::Build { callable, .. } => describe(callable),
        Object::Int(_) | Object::Long(_) => "int".into(),
        Object::Float(_) => "float".into(),
        Object::Unicode(_) => "str".into(),
        Object::Bool(_) => "bool".into(),
        Object::None => "None".into(),
        Object::Tuple(_) => "tuple".into(),
        Object::List(_) => "list".into(),
        Object::Dict(_) => "dict".into(),
        Object::Mark => "mark".into(),
        Object::PersistentLoad(_) => "storage".into(),
    }
}

/// A pickled Python value as JSON, for the record and for reading hyper-parameters: dicts,
/// lists, tuples, numbers, strings, booleans and None map to their JSON counterparts
/// (`Counter(d)` and other dict subclasses rebuilt from a dict become that dict); a tensor
/// becomes `"<tensor [dims] dtype>"`, non-finite floats `"inf"` / `"-inf"` / `"nan"`, anything
/// else the `"<module.class>"` that rebuilds it.
pub fn object_to_json(o: &Object) -> serde_json::Value {
    use serde_json::Value;
    match o {
        Object::Int(i) => Value::from(*i),
        Object::Long(i) => Value::from(*i),
        Object::Float(f) if f.is_finite() => Value::from(*f),
        Object::Float(f) => Value::from(f.to_string().to_lowercase()),
        Object::Unicode(s) => Value::from(s.clone()),
        Object::Bool(b) => Value::from(*b),
        Object::None | Object::Mark => Value::Null,
        Object::Tuple(v) | Object::List(v) => Value::Array(v.iter().map(object_to_json).collect()),
        Object::Dict(kv) => Value::Object(
            kv.iter()
                .map(|(k, v)| (key_string(k), object_to_json(v)))
                .collect(),
        ),
        Object::Reduce { callable, args } => {
            let info = well_formed(o).then(|| {
                o.clone()
                    .into_tensor_info(Object::Unicode(String::new()), Path::new(""))
            });
            if let Some(Ok(Some(info))) = info {
                return Value::from(format!(
                    "<tensor {:?} {:?}>",
                    info.layout.dims(),
                    info.dtype
                ));
            }
            match args.as_ref() {
                Object::Tuple(a) if matches!(a.as_slice(), [Object::Dict(_)]) => {
                    object_to_json(&a[0])
                }
                _ => Value::from(format!("<{}>", describe(callable))),
            }
        }
        Object::Build { callable, args } => match (callable.as_ref(), args.as_ref()) {
            (_, Object::Dict(_)) => object_to_json(args),
            (c, _) => Value::from(format!("<{}>", describe(c))),
        },
        Object::Class { .. } | Object::PersistentLoad(_) => {
            Value::from(format!("<{}>", describe(o)))
        }
    }
}

/// A dtype's name as torch spells it (for messages).
pub fn torch_dtype_name(d: DType) -> &'static str {
    match d {
        DType::F32 => "float32",
        DType::F16 => "float16",
        DType::BF16 => "bfloat16",
        DType::F64 => "float64",
        DType::I64 => "int64",
        DType::U8 => "uint8",
        _ => "other",
    }
}
