//! The parameter store: seeded, name-ordered variables and their safetensors files. Every
//! trained part (VLA, LWM) draws its parameters here, so initialisation is reproducible from a
//! seed and checkpoints list tensors in one stable order.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::Rng as _;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

/// Named trainable parameters, sorted by name (`VarMap::all_vars()` order is a HashMap's).
pub type Params = Vec<(String, Var)>;

/// The parameters of `varmap` sorted by name: the one order optimiser state and checkpoints use.
pub fn sorted_params(varmap: &VarMap) -> Params {
    let data = varmap.data().lock().expect("varmap lock");
    let mut v: Params = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// A [`VarMap`] backend whose fresh variables are drawn from `(seed, name)`: candle's CPU RNG
/// cannot be seeded, and drawing per name keeps init independent of construction order.
struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

fn init_values(init: &Init, shape: &Shape, seed: u64, name: &str) -> Vec<f32> {
    let n = shape.elem_count();
    let mut rng = crate::rng::rng_for(seed, &format!("init/{name}"), 0);
    let mut normal = |mean: f64, std: f64| -> Vec<f32> {
        (0..n)
            .map(|_| {
                // Box–Muller: no extra crate for one distribution.
                let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
                let u2: f64 = rng.random();
                (mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
            })
            .collect()
    };
    match init {
        Init::Const(c) => vec![*c as f32; n],
        Init::Randn { mean, stdev } => normal(*mean, *stdev),
        Init::Uniform { lo, up } => {
            let mut rng = crate::rng::rng_for(seed, &format!("init/{name}"), 0);
            (0..n).map(|_| (lo + (up - lo) * rng.random::<f64>()) as f32).collect()
        }
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape).max(1) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Normal => normal(0.0, std),
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    let mut rng = crate::rng::rng_for(seed, &format!("init/{name}"), 0);
                    (0..n).map(|_| (-b + 2.0 * b * rng.random::<f64>()) as f32).collect()
                }
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut data = self.varmap.data().lock().expect("varmap lock");
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape())
            }
            return Ok(v.as_tensor().clone());
        }
        let vals = init_values(&h, &s, self.seed, name);
        let var = Var::from_tensor(&Tensor::from_vec(vals, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("`get_unchecked` is not supported while initialising ({name})")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().expect("varmap lock").contains_key(name)
    }
}

/// A `VarBuilder` that creates trainable variables in `varmap`, initialised deterministically
/// from `seed` and each variable's name.
pub fn seeded_varbuilder(varmap: &VarMap, seed: u64, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SeededVarMap { varmap: varmap.clone(), seed }), DType::F32, dev.clone())
}

/// Serialise named f32 tensors (plus string metadata) to safetensors bytes.
pub fn safetensors_bytes(tensors: &[(String, Tensor)], meta: &HashMap<String, String>) -> Result<Vec<u8>> {
    let mut bufs = Vec::with_capacity(tensors.len());
    for (_, t) in tensors {
        let t = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        bufs.push(t.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
    }
    let views = tensors
        .iter()
        .zip(&bufs)
        .map(|((n, t), b)| Ok((n.clone(), TensorView::new(Dtype::F32, t.dims().to_vec(), b)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok(safetensors::serialize(views, Some(meta.clone()))?)
}

/// Read every tensor (as f32) and the metadata of a safetensors file.
pub fn read_safetensors(
    path: &Path,
    dev: &Device,
) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, md) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let meta = md.metadata().clone().unwrap_or_default();
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            bail!("{}: tensor `{name}` has dtype {:?}, expected F32", path.display(), view.dtype());
        }
        let vals: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.insert(name, Tensor::from_vec(vals, view.shape(), dev)?);
    }
    Ok((out, meta))
}

/// Write `params` to `path` atomically as safetensors with `meta`.
pub fn save_params(path: &Path, params: &[(String, Var)], meta: &HashMap<String, String>) -> Result<()> {
    let ts: Vec<(String, Tensor)> = params.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
    crate::fsutil::atomic_write(path, &safetensors_bytes(&ts, meta)?)
}

/// Load `path` into `params` (every parameter must be present with its shape; extra tensors in
/// the file are an error too, so a wrong checkpoint never half-loads). Returns the metadata.
pub fn load_params(path: &Path, params: &[(String, Var)]) -> Result<HashMap<String, String>> {
    let dev = params.first().map(|p| p.1.device().clone()).unwrap_or(Device::Cpu);
    let (mut ts, meta) = read_safetensors(path, &dev)?;
    for (name, var) in params {
        let t = ts.remove(name).with_context(|| format!("{}: missing tensor `{name}`", path.display()))?;
        if t.dims() != var.dims() {
            bail!(
                "{}: tensor `{name}` has shape {:?}, the model expects {:?}",
                path.display(),
                t.dims(),
                var.dims()
            );
        }
        var.set(&t)?;
    }
    if let Some(extra) = ts.keys().min() {
        bail!("{}: unexpected tensor `{extra}` (a checkpoint of a different model?)", path.display());
    }
    Ok(meta)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(seed: u64, order_ab: bool) -> Params {
        let vm = VarMap::new();
        let vb = seeded_varbuilder(&vm, seed, &Device::Cpu);
        if order_ab {
            candle_nn::linear(3, 4, vb.pp("a")).unwrap();
            candle_nn::embedding(5, 2, vb.pp("b")).unwrap();
        } else {
            candle_nn::embedding(5, 2, vb.pp("b")).unwrap();
            candle_nn::linear(3, 4, vb.pp("a")).unwrap();
        }
        sorted_params(&vm)
    }

    fn values(p: &Params) -> Vec<Vec<f32>> {
        p.iter().map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    }

    #[test]
    fn seeded_init_is_deterministic_and_order_free() {
        let a = build(7, true);
        let b = build(7, false);
        let c = build(8, true);
        let names: Vec<&str> = a.iter().map(|p| p.0.as_str()).collect();
        assert_eq!(names, ["a.bias", "a.weight", "b.weight"]);
        assert_eq!(values(&a), values(&b));
        assert_ne!(values(&a), values(&c));
        // Embedding init N(0, 1): the sample moments of 10 values are loosely right, not constant.
        let e = &values(&a)[2];
        assert!(e.iter().any(|&x| x != e[0]));
    }

    #[test]
    fn params_round_trip_and_reject_mismatches() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("w.safetensors");
        let a = build(1, true);
        let meta = HashMap::from([("k".to_string(), "v".to_string())]);
        save_params(&p, &a, &meta).unwrap();
        let b = build(2, true);
        assert_eq!(load_params(&p, &b).unwrap(), meta);
        assert_eq!(values(&a), values(&b));
        // A model with a different shape is refused with the tensor's name.
        let vm = VarMap::new();
        candle_nn::linear(3, 5, seeded_varbuilder(&vm, 0, &Device::Cpu).pp("a")).unwrap();
        let msg = format!("{:#}", load_params(&p, &sorted_params(&vm)).unwrap_err());
        assert!(msg.contains("a.bias") || msg.contains("a.weight"), "{msg}");
    }
}
