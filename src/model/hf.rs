//! HF-format weights in and out: a directory with `config.json` and `model.safetensors` (or a
//! sharded `model.safetensors.index.json`), tensors under the transformers names. Loading fills
//! a `VarMap` (trainable); saving writes every variable, sorted, atomically.
use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::de::DeserializeOwned;

use super::decoder::Decoder;
use super::vit::Vit;
use crate::config::Dinov2Config;
use crate::config::Qwen3Config;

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
    for (name, var) in crate::nn::params::sorted_params(varmap) {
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
    let vars = crate::nn::params::sorted_params(varmap);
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
    let dec = Decoder::new(&cfg, crate::nn::params::seeded_varbuilder(&varmap, 0, dev))?;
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
    let vit = Vit::new(&cfg, crate::nn::params::seeded_varbuilder(&varmap, 0, dev))?;
    load_into_varmap(&varmap, &read_tensors(dir, dev)?, &dir.display().to_string())?;
    Ok((vit, varmap))
}

pub fn save_vit(dir: &Path, cfg: &Dinov2Config, varmap: &VarMap) -> Result<()> {
    save_dir(dir, with_meta(cfg, "dinov2", "Dinov2Model")?, varmap)
}

/// A model read from an HF directory, either kind.
pub enum HfModel {
    Decoder(Decoder, VarMap),
    Vit(Vit, VarMap),
}

/// Load whichever model `dir/config.json` describes (`qwen3` or `dinov2`).
pub fn load_any(dir: &Path, dev: &Device) -> Result<HfModel> {
    match model_type(dir)?.as_str() {
        "qwen3" => load_decoder(dir, dev).map(|(d, v)| HfModel::Decoder(d, v)),
        "dinov2" => load_vit(dir, dev).map(|(m, v)| HfModel::Vit(m, v)),
        other => bail!("{}: model_type `{other}` is not supported (qwen3, dinov2)", dir.display()),
    }
}

fn count(varmap: &VarMap) -> usize {
    crate::nn::params::sorted_params(varmap).iter().map(|(_, v)| v.elem_count()).sum()
}

/// A readable summary of an HF directory: its model type, the config as parsed, parameters.
pub fn inspect(dir: &Path, dev: &Device) -> Result<String> {
    let m = load_any(dir, dev)?;
    let (kind, cfg, n) = match &m {
        HfModel::Decoder(d, vm) => ("qwen3 decoder", serde_json::to_string_pretty(d.config())?, count(vm)),
        HfModel::Vit(v, vm) => ("dinov2 vit", serde_json::to_string_pretty(v.config())?, count(vm)),
    };
    Ok(format!(
        "{}: {kind}\nconfig (as used): {cfg}\nparameters: {n} ({:.2} M)\n",
        dir.display(),
        n as f64 / 1e6
    ))
}

/// Run the model of `dir` on the tensors of `inputs` and write the outputs to `out`:
/// Qwen3 `input_ids (B, T)` → `last_hidden_state`, `logits`; DINOv2 `pixel_values (B, C, H, W)`
/// → `last_hidden_state`. Lets anyone compare a checkpoint with another implementation.
pub fn run_inputs(dir: &Path, inputs: &Path, out: &Path, dev: &Device) -> Result<Vec<(String, Vec<usize>)>> {
    let m = load_any(dir, dev)?;
    let ins = candle_core::safetensors::load(inputs, dev)
        .with_context(|| format!("reading {}", inputs.display()))?;
    let get = |k: &str| ins.get(k).with_context(|| format!("{}: no tensor `{k}`", inputs.display()));
    let outs: Vec<(String, Tensor)> = match &m {
        HfModel::Decoder(d, _) => {
            let ids = get("input_ids")?.to_dtype(DType::U32)?;
            let (_, t) =
                ids.dims2().with_context(|| format!("{}: `input_ids` must be (B, T)", inputs.display()))?;
            if let Some(bad) = ids
                .flatten_all()?
                .to_vec1::<u32>()?
                .into_iter()
                .find(|&i| i as usize >= d.config().vocab_size)
            {
                bail!("{}: `input_ids` holds {bad} ≥ vocab_size {}", inputs.display(), d.config().vocab_size);
            }
            if t > d.config().max_position_embeddings {
                bail!("{}: {t} tokens exceed max_position_embeddings", inputs.display());
            }
            let h = d.forward_ids(&ids, 0, None)?;
            let l = d.logits(&h)?;
            vec![("last_hidden_state".into(), h), ("logits".into(), l)]
        }
        HfModel::Vit(v, _) => {
            let px = get("pixel_values")?.to_dtype(DType::F32)?;
            px.dims4()
                .with_context(|| format!("{}: `pixel_values` must be (B, C, H, W)", inputs.display()))?;
            vec![("last_hidden_state".into(), v.forward(&px)?)]
        }
    };
    let shapes = outs.iter().map(|(n, t)| (n.clone(), t.dims().to_vec())).collect();
    let outs: Vec<(String, Tensor)> = outs
        .into_iter()
        .map(|(n, t)| Ok((n, t.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    let bytes = safetensors::tensor::serialize(outs.iter().map(|(n, t)| (n.as_str(), t)), None)?;
    crate::fsutil::atomic_write(out, &bytes)?;
    Ok(shapes)
}

/// The backbone of a run config's `[model]` section: from HF directories where given, else
/// seeded from `seed`.
pub struct Backbone {
    pub vit: Vit,
    pub decoder: Decoder,
    pub vit_vars: VarMap,
    pub decoder_vars: VarMap,
}

pub fn build_backbone(cfg: &crate::config::ModelConfig, seed: u64) -> Result<Backbone> {
    let dev = cfg.device.open()?;
    let (vit, vit_vars) = match &cfg.vit_hf_dir {
        Some(d) => load_vit(d, &dev)?,
        None => {
            let vm = VarMap::new();
            (Vit::new(&cfg.vit, crate::nn::params::seeded_varbuilder(&vm, seed, &dev))?, vm)
        }
    };
    let (decoder, decoder_vars) = match &cfg.decoder_hf_dir {
        Some(d) => load_decoder(d, &dev)?,
        None => {
            let vm = VarMap::new();
            (Decoder::new(&cfg.decoder, crate::nn::params::seeded_varbuilder(&vm, seed, &dev))?, vm)
        }
    };
    Ok(Backbone { vit, decoder, vit_vars, decoder_vars })
}

/// `lcdrive weights init`: build the `[model]` backbone, report parameter counts, optionally run
/// one forward (one camera frame of the config's size through the ViT, its tokens plus 64 ids
/// through the decoder) and save both parts as HF directories under `out/{vit,decoder}`.
pub fn init_report(cfg: &crate::config::Config, forward: bool, out: Option<&Path>) -> Result<String> {
    use std::fmt::Write as _;
    let t0 = std::time::Instant::now();
    let bb = build_backbone(&cfg.model, cfg.seed)?;
    let mut s = String::new();
    let (nv, nd) = (count(&bb.vit_vars), count(&bb.decoder_vars));
    let dc = bb.decoder.config();
    writeln!(
        s,
        "decoder: {} layers, hidden {}, {} q / {} kv heads × {}, MLP {}, vocab {}, tied {}: {nd} parameters ({:.1} M)",
        dc.num_hidden_layers,
        dc.hidden_size,
        dc.num_attention_heads,
        dc.num_key_value_heads,
        dc.head_dim(),
        dc.intermediate_size,
        dc.vocab_size,
        dc.tie_word_embeddings,
        nd as f64 / 1e6
    )?;
    let vc = bb.vit.config();
    let (h, w) = (cfg.camera.height, cfg.camera.width);
    writeln!(
        s,
        "vit: {} layers, hidden {}, {} heads, patch {}: {nv} parameters ({:.1} M); {h}×{w} input → {} tokens",
        vc.num_hidden_layers,
        vc.hidden_size,
        vc.num_attention_heads,
        vc.patch_size,
        nv as f64 / 1e6,
        bb.vit.num_tokens(h, w)
    )?;
    writeln!(s, "total: {} parameters; built in {:.1} s", nv + nd, t0.elapsed().as_secs_f64())?;
    if forward {
        let dev = bb.decoder.device().clone();
        let px = Tensor::zeros((1, vc.num_channels, h, w), DType::F32, &dev)?;
        let t = std::time::Instant::now();
        let img = bb.vit.forward(&px)?;
        let tv = t.elapsed().as_secs_f64();
        let n_img = img.dim(1)?;
        // A fixed projection stands in for the VLA's adapter (vit hidden → decoder hidden).
        let proj = Tensor::ones((vc.hidden_size, dc.hidden_size), DType::F32, &dev)?
            .affine(1.0 / vc.hidden_size as f64, 0.0)?;
        let img = img.squeeze(0)?.matmul(&proj)?.unsqueeze(0)?;
        let ids: Vec<u32> = (0..64u32).map(|i| i % dc.vocab_size as u32).collect();
        let x = Tensor::cat(&[img, bb.decoder.embed(&Tensor::from_vec(ids, (1, 64), &dev)?)?], 1)?;
        let t = std::time::Instant::now();
        let hdn = bb.decoder.forward_embeds(&x, 0, None)?;
        let logits = bb.decoder.logits(&hdn.narrow(1, n_img + 63, 1)?)?;
        let td = t.elapsed().as_secs_f64();
        let finite = logits.flatten_all()?.to_vec1::<f32>()?.iter().all(|v| v.is_finite());
        writeln!(
            s,
            "forward: vit {n_img} tokens in {tv:.2} s; decoder {} tokens in {td:.2} s; last logits finite: {finite}",
            n_img + 64
        )?;
        if !finite {
            bail!("forward produced non-finite logits");
        }
    }
    if let Some(o) = out {
        save_vit(&o.join("vit"), bb.vit.config(), &bb.vit_vars)?;
        save_decoder(&o.join("decoder"), bb.decoder.config(), &bb.decoder_vars)?;
        writeln!(s, "saved HF directories {} and {}", o.join("vit").display(), o.join("decoder").display())?;
    }
    Ok(s)
}
