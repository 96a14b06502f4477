//! Parameter storage: deterministic seeded initialisation for training, strict loading from
//! safetensors for inference, and saving.
//!
//! Weight names are the module paths built with `VarBuilder::pp` (for example
//! `flow.encoder.stages.0.blocks.1.attn.q.weight`), so a checkpoint is read without renaming.
//! The initial value of a parameter depends only on the seed and its name (a ChaCha8 stream
//! keyed by an FNV-1a hash of the name), not on the order in which modules are built.

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Values for a parameter of `shape` with initialisation `init`, from the stream of `(seed, name)`.
fn init_values(seed: u64, name: &str, shape: &Shape, init: Init) -> Vec<f32> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name));
    let mut normal = |std: f64| -> f32 {
        let z: f64 = StandardNormal.sample(&mut rng);
        (z * std) as f32
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Randn { mean, stdev } => (0..n).map(|_| mean as f32 + normal(stdev)).collect(),
        Init::Uniform { lo, up } => {
            let mut r = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name));
            (0..n).map(|_| r.random_range(lo..up) as f32).collect()
        }
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let f = fan.for_shape(shape).max(1);
            let std = non_linearity.gain() / (f as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Normal => (0..n).map(|_| normal(std)).collect(),
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    let mut r = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name));
                    (0..n).map(|_| r.random_range(-b..b) as f32).collect()
                }
            }
        }
    }
}

/// Trainable parameters by name.
#[derive(Clone)]
pub struct ParamStore {
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
    seed: u64,
    device: Device,
}

impl std::fmt::Debug for ParamStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let vars = lock(&self.vars);
        f.debug_struct("ParamStore")
            .field("tensors", &vars.len())
            .field("seed", &self.seed)
            .finish()
    }
}

/// A name-to-variable table: [`ParamStore`]'s sorted map or a candle [`VarMap`]'s hash map.
trait VarTable {
    fn find(&self, name: &str) -> Option<&Var>;
    fn put(&mut self, name: String, var: Var);
}

impl VarTable for BTreeMap<String, Var> {
    fn find(&self, name: &str) -> Option<&Var> {
        self.get(name)
    }
    fn put(&mut self, name: String, var: Var) {
        self.insert(name, var);
    }
}

impl VarTable for HashMap<String, Var> {
    fn find(&self, name: &str) -> Option<&Var> {
        self.get(name)
    }
    fn put(&mut self, name: String, var: Var) {
        self.insert(name, var);
    }
}

/// The parameter `name` of `table`, created with the seeded values of `(seed, name)` when it is
/// missing; an existing one must have shape `s`.
fn get_or_create(
    table: &mut impl VarTable,
    seed: u64,
    (s, name, h): (Shape, &str, Init),
    dtype: DType,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    if let Some(v) = table.find(name) {
        if v.shape() != &s {
            candle_core::bail!(
                "parameter `{name}` requested with shape {s:?}, but it exists with {:?}",
                v.shape()
            );
        }
        return Ok(v.as_tensor().clone());
    }
    let t = Tensor::from_vec(init_values(seed, name, &s, h), s, dev)?.to_dtype(dtype)?;
    let var = Var::from_tensor(&t)?;
    let out = var.as_tensor().clone();
    table.put(name.to_string(), var);
    Ok(out)
}

struct SeededBackend {
    store: ParamStore,
}

impl SimpleBackend for SeededBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut vars = lock(&self.store.vars);
        get_or_create(&mut *vars, self.store.seed, (s, name, h), dtype, dev)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        match lock(&self.store.vars).get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("parameter `{name}` does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        lock(&self.store.vars).contains_key(name)
    }
}

impl ParamStore {
    /// An empty store whose parameters are created on first request with seeded values.
    pub fn new(seed: u64, device: &Device) -> Self {
        Self {
            vars: Arc::new(Mutex::new(BTreeMap::new())),
            seed,
            device: device.clone(),
        }
    }

    /// A `VarBuilder` that creates (or returns) the trainable parameters of this store.
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(
            Box::new(SeededBackend {
                store: self.clone(),
            }),
            DType::F32,
            self.device.clone(),
        )
    }

    /// The parameters, sorted by name.
    pub fn vars(&self) -> Vec<(String, Var)> {
        lock(&self.vars)
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Number of scalar parameters.
    pub fn num_parameters(&self) -> usize {
        lock(&self.vars).values().map(|v| v.elem_count()).sum()
    }

    /// The current values by name (for saving).
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        lock(&self.vars)
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Overwrites every parameter from `tensors`; every parameter must be present with its
    /// shape, and no other tensor may be present.
    ///
    /// # Errors
    /// A message naming the missing, unexpected or mis-shaped tensor.
    pub fn assign(&self, tensors: &HashMap<String, Tensor>) -> Result<(), String> {
        let vars = lock(&self.vars);
        for (name, var) in vars.iter() {
            let t = tensors
                .get(name)
                .ok_or_else(|| format!("missing tensor `{name}` (shape {:?})", var.shape()))?;
            if t.shape() != var.shape() {
                return Err(format!(
                    "tensor `{name}` has shape {:?}, expected {:?}",
                    t.shape(),
                    var.shape()
                ));
            }
            let t = t
                .to_dtype(var.dtype())
                .and_then(|t| t.to_device(var.device()))
                .map_err(|e| format!("tensor `{name}`: {e}"))?;
            var.set(&t).map_err(|e| format!("tensor `{name}`: {e}"))?;
        }
        if let Some(extra) = tensors.keys().find(|k| !vars.contains_key(*k)) {
            return Err(format!(
                "unexpected tensor `{extra}` (not a parameter of this configuration)"
            ));
        }
        Ok(())
    }
}

/// A `VarBuilder` backend that creates missing parameters in a candle [`VarMap`] with the same
/// seeded values as [`ParamStore`] (for the networks trained with candle's optimisers over a
/// `VarMap`, the place recognizers).
struct SeededVarMap {
    map: VarMap,
    seed: u64,
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = lock(self.map.data());
        get_or_create(&mut *data, self.seed, (s, name, h), dtype, dev)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        match lock(self.map.data()).get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("parameter `{name}` does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        lock(self.map.data()).contains_key(name)
    }
}

/// A builder that creates missing parameters in `map` (on the CPU) with values determined by
/// `seed` and the parameter's name, as [`ParamStore`] does.
pub fn seeded_var_builder(map: &VarMap, seed: u64) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap {
            map: map.clone(),
            seed,
        }),
        DType::F32,
        Device::Cpu,
    )
}

/// A `VarBuilder` backend over loaded tensors that reports missing and mis-shaped tensors by
/// name and records which ones were used.
pub(crate) struct StrictBackend {
    tensors: HashMap<String, Tensor>,
    used: Arc<Mutex<BTreeSet<String>>>,
}

impl SimpleBackend for StrictBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = match self.tensors.get(name) {
            Some(t) => t,
            None => candle_core::bail!("missing tensor `{name}` (expected shape {s:?})"),
        };
        if t.shape() != &s {
            candle_core::bail!("tensor `{name}` has shape {:?}, expected {s:?}", t.shape());
        }
        lock(&self.used).insert(name.to_string());
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => {
                lock(&self.used).insert(name.to_string());
                t.to_dtype(dtype)?.to_device(dev)
            }
            None => candle_core::bail!("missing tensor `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// A strict builder over `tensors`, and the set of names it handed out (to detect leftovers).
pub(crate) fn strict_var_builder(
    tensors: HashMap<String, Tensor>,
    device: &Device,
) -> (VarBuilder<'static>, Arc<Mutex<BTreeSet<String>>>) {
    let used = Arc::new(Mutex::new(BTreeSet::new()));
    let vb = VarBuilder::from_backend(
        Box::new(StrictBackend {
            tensors,
            used: used.clone(),
        }),
        DType::F32,
        device.clone(),
    );
    (vb, used)
}

/// The first name of `all` that is not in `used`.
pub(crate) fn first_unused(all: &[String], used: &Mutex<BTreeSet<String>>) -> Option<String> {
    let used = lock(used);
    all.iter().find(|n| !used.contains(*n)).cloned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_depends_on_seed_and_name_only() {
        let dev = Device::Cpu;
        let a = ParamStore::new(7, &dev);
        let b = ParamStore::new(7, &dev);
        let va = a.var_builder();
        let vb = b.var_builder();
        let _ = vb.get_with_hints(3, "other", Init::Const(1.0)).unwrap();
        let x = va
            .get_with_hints(
                (2, 3),
                "w",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )
            .unwrap();
        let y = vb
            .get_with_hints(
                (2, 3),
                "w",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )
            .unwrap();
        assert_eq!(x.to_vec2::<f32>().unwrap(), y.to_vec2::<f32>().unwrap());
        let c = ParamStore::new(8, &dev);
        let z = c
            .var_builder()
            .get_with_hints(
                (2, 3),
                "w",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )
            .unwrap();
        assert_ne!(x.to_vec2::<f32>().unwrap(), z.to_vec2::<f32>().unwrap());
    }

    #[test]
    fn strict_backend_names_missing_and_misshaped_tensors() {
        let dev = Device::Cpu;
        let mut m = HashMap::new();
        m.insert(
            "a.weight".to_string(),
            Tensor::zeros((2, 2), DType::F32, &dev).unwrap(),
        );
        let (vb, _) = strict_var_builder(m, &dev);
        let e = vb.get((2, 3), "a.weight").unwrap_err().to_string();
        assert!(e.contains("a.weight") && e.contains("[2, 2]"), "{e}");
        let e = vb.pp("b").get(4, "bias").unwrap_err().to_string();
        assert!(e.contains("b.bias"), "{e}");
    }
}
