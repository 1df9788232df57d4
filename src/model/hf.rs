//! HF-format weights in and out: a directory with `config.json` and `model.safetensors` (or a
//! sharded `model.safetensors.index.json`), tensors under the transformers names. Loading fills
//! a `VarMap` (trainable); saving writes every variable, sorted, atomically.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::de::DeserializeOwned;

use super::decoder::{Decoder, Qwen3Config};
use super::vit::{Dinov2Config, Vit};

/// Parse `dir/config.json` into `T`; errors name the file and the key.
pub fn read_config<T: DeserializeOwned>(dir: &Path) -> Result<T> {
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(de)
        .map_err(|e| anyhow::anyhow!("{}: key `{}`: {}", p.display(), e.path(), e.inner()))
}

/// `model_type` of an HF directory's `config.json`.
pub fn model_type(dir: &Path) -> Result<String> {
    let v: serde_json::Value = read_config(dir)?;
    v.get("model_type")
        .and_then(|m| m.as_str())
        .map(str::to_string)
        .with_context(|| format!("{}: no `model_type`", dir.join("config.json").display()))
}

/// All tensors of the directory's safetensors file(s).
pub fn read_tensors(dir: &Path, dev: &Device) -> Result<HashMap<String, Tensor>> {
    let single = dir.join("model.safetensors");
    if single.exists() {
        return candle_core::safetensors::load(&single, dev)
            .with_context(|| format!("reading {}", single.display()));
    }
    let index = dir.join("model.safetensors.index.json");
    let text = std::fs::read_to_string(&index)
        .with_context(|| format!("{}: neither model.safetensors nor its index", dir.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", index.display()))?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .with_context(|| format!("{}: no `weight_map`", index.display()))?;
    let mut files: Vec<&str> = map.values().filter_map(|f| f.as_str()).collect();
    files.sort_unstable();
    files.dedup();
    let mut out = HashMap::new();
    for f in files {
        let p = dir.join(f);
        out.extend(
            candle_core::safetensors::load(&p, dev).with_context(|| format!("reading {}", p.display()))?,
        );
    }
    Ok(out)
}

/// Overwrite every variable of `varmap` with the tensor of the same name (cast to the
/// variable's dtype). Missing names and shape mismatches are errors naming `origin`.
pub fn load_into_varmap(varmap: &VarMap, tensors: &HashMap<String, Tensor>, origin: &str) -> Result<()> {
    for (name, var) in crate::train::sorted_params(varmap) {
        let t = tensors.get(&name).with_context(|| format!("{origin}: tensor `{name}` is missing"))?;
        if t.shape() != var.shape() {
            bail!("{origin}: tensor `{name}` has shape {:?}, the config expects {:?}", t.dims(), var.dims());
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// Write `config` (plus `model_type`/`architectures`) and every variable of `varmap` to `dir`.
pub fn save_dir(dir: &Path, config: serde_json::Value, varmap: &VarMap) -> Result<()> {
    let vars = crate::train::sorted_params(varmap);
    let tensors: Vec<(String, Tensor)> = vars.into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let bytes = safetensors::tensor::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None)
        .context("serialising safetensors")?;
    crate::fsutil::atomic_write(&dir.join("model.safetensors"), &bytes)?;
    crate::fsutil::atomic_write(&dir.join("config.json"), serde_json::to_string_pretty(&config)?.as_bytes())
}

fn with_meta(cfg: impl serde::Serialize, model_type: &str, arch: &str) -> Result<serde_json::Value> {
    let mut v = serde_json::to_value(cfg)?;
    let o = v.as_object_mut().context("config serialises to an object")?;
    o.insert("model_type".into(), model_type.into());
    o.insert("architectures".into(), serde_json::json!([arch]));
    o.insert("torch_dtype".into(), "float32".into());
    Ok(v)
}

/// A trainable decoder from an HF `Qwen3ForCausalLM` directory (f32 on `dev`).
pub fn load_decoder(dir: &Path, dev: &Device) -> Result<(Decoder, VarMap)> {
    let cfg: Qwen3Config = read_config(dir)?;
    cfg.validate().with_context(|| format!("{}", dir.join("config.json").display()))?;
    let varmap = VarMap::new();
    let dec = Decoder::new(&cfg, crate::train::seeded_varbuilder(&varmap, 0, dev))?;
    load_into_varmap(&varmap, &read_tensors(dir, dev)?, &dir.display().to_string())?;
    Ok((dec, varmap))
}

pub fn save_decoder(dir: &Path, cfg: &Qwen3Config, varmap: &VarMap) -> Result<()> {
    save_dir(dir, with_meta(cfg, "qwen3", "Qwen3ForCausalLM")?, varmap)
}

/// A trainable ViT from an HF `Dinov2Model` directory (f32 on `dev`).
pub fn load_vit(dir: &Path, dev: &Device) -> Result<(Vit, VarMap)> {
    let cfg: Dinov2Config = read_config(dir)?;
    cfg.validate().with_context(|| format!("{}", dir.join("config.json").display()))?;
    let varmap = VarMap::new();
    let vit = Vit::new(&cfg, crate::train::seeded_varbuilder(&varmap, 0, dev))?;
    load_into_varmap(&varmap, &read_tensors(dir, dev)?, &dir.display().to_string())?;
    Ok((vit, varmap))
}

pub fn save_vit(dir: &Path, cfg: &Dinov2Config, varmap: &VarMap) -> Result<()> {
    save_dir(dir, with_meta(cfg, "dinov2", "Dinov2Model")?, varmap)
}
