//! Parameter accounting by name, without allocating the weights.
//!
//! [`shape_only`] builds any module through a `VarBuilder` whose tensors are zero-strided
//! broadcasts of one scalar: the module gets tensors of the right shapes (so its constructor
//! runs its checks) while memory stays O(1) per parameter, which makes the 134 M-parameter
//! configs countable in milliseconds. [`ParamTable`] groups the recorded names by their
//! PyTorch module path (`backbone.img_backbone.layer3.…`).

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

/// BatchNorm running statistics (and the like): state, not parameters (architecture.md §6).
pub fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean")
        || name.ends_with("running_var")
        || name.ends_with("num_batches_tracked")
}

#[derive(Clone, Default)]
struct Recorder {
    shapes: Arc<Mutex<BTreeMap<String, Vec<usize>>>>,
}

impl SimpleBackend for Recorder {
    fn get(&self, s: Shape, name: &str, _h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.shapes
            .lock()
            .expect("recorder poisoned")
            .insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("shape-only builder: `{name}` requested without a shape")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Runs `build` on a shape-only `VarBuilder` (f32, CPU) and returns its result together with
/// every tensor name and shape it requested (parameters and buffers).
pub fn shape_only<T>(
    build: impl FnOnce(VarBuilder) -> Result<T>,
) -> Result<(T, BTreeMap<String, Vec<usize>>)> {
    let rec = Recorder::default();
    let vb = VarBuilder::from_backend(Box::new(rec.clone()), DType::F32, Device::Cpu);
    let out = build(vb)?;
    let shapes = rec.shapes.lock().expect("recorder poisoned").clone();
    Ok((out, shapes))
}

/// Names and shapes of the tensors of a `VarMap`.
pub fn varmap_shapes(vm: &VarMap) -> BTreeMap<String, Vec<usize>> {
    vm.data()
        .lock()
        .expect("varmap poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
        .collect()
}

/// Parameter counts grouped by module path.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamTable {
    /// Every parameter (buffers excluded): name → element count.
    pub params: BTreeMap<String, usize>,
}

impl ParamTable {
    pub fn from_shapes(shapes: &BTreeMap<String, Vec<usize>>) -> Self {
        ParamTable {
            params: shapes
                .iter()
                .filter(|(n, _)| !is_buffer(n))
                .map(|(n, s)| (n.clone(), s.iter().product()))
                .collect(),
        }
    }

    pub fn total(&self) -> usize {
        self.params.values().sum()
    }

    /// Sum over the parameters whose name starts with `prefix` followed by `.` (or equals it).
    pub fn under(&self, prefix: &str) -> usize {
        self.params
            .iter()
            .filter(|(n, _)| {
                n.as_str() == prefix
                    || (n.starts_with(prefix) && n.as_bytes().get(prefix.len()) == Some(&b'.'))
            })
            .map(|(_, c)| c)
            .sum()
    }

    /// Counts grouped by the first `depth` components of the name, in name order.
    pub fn grouped(&self, depth: usize) -> Vec<(String, usize)> {
        let mut g: BTreeMap<String, usize> = BTreeMap::new();
        for (n, c) in &self.params {
            let key: Vec<&str> = n.split('.').take(depth).collect();
            *g.entry(key.join(".")).or_default() += c;
        }
        g.into_iter().collect()
    }

    /// The groups of depth `depth` inside `prefix`.
    pub fn children(&self, prefix: &str, depth: usize) -> Vec<(String, usize)> {
        self.grouped(depth)
            .into_iter()
            .filter(|(n, _)| n.starts_with(prefix) && n.as_bytes().get(prefix.len()) == Some(&b'.'))
            .collect()
    }
}
