//! Typed configuration. One TOML file per run (`configs/*.toml`), overridden by repeated
//! `--set a.b=value`. Unknown keys are errors that name the key; `validate` checks ranges once so
//! nothing downstream re-checks. This module is the schema every other module reads: it imports
//! nothing from the crate but the file helpers, so any layer may take the section it needs.
//!
//! One file per section, in the order the configs read: [`data`] (`[data]`, `[world]`,
//! `[camera]`), [`lwm`], [`codebook`], [`model`] (with [`backbone`], which mirrors the HF
//! `config.json` of the decoder and the ViT), [`vit`], [`vla`], [`train`], [`grpo`], [`eval`]
//! (with `[sampling]`), [`text`], [`closed_loop`], [`privileged`], [`reproduce`]. Every type is
//! re-exported here, so callers name `crate::config::X`.

pub mod backbone;
mod closed_loop;
mod codebook;
mod data;
pub mod docs;
mod eval;
mod grpo;
mod lwm;
mod model;
mod privileged;
mod reproduce;
mod text;
mod train;
mod vit;
mod vla;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use crate::geometry::EgoBox;

pub use backbone::{Dinov2Config, Qwen3Config, RopeParameters};
pub use closed_loop::{ClosedLoopConfig, SimEgo};
pub use codebook::CodebookConfig;
pub use data::{CameraConfig, DataConfig, DataLimits, WorldConfig};
pub use eval::{EgoBoxRule, EvalConfig, SamplingConfig};
pub use grpo::{GrpoConfig, GrpoNorm};
pub use lwm::{LwmConfig, LwmSource, TargetAnchor};
pub use model::{DeviceSpec, ModelConfig, ModelDtype};
pub use privileged::PrivilegedConfig;
pub use reproduce::{ReproduceConfig, SeedScope};
pub use text::{RationaleSource, TextConfig};
pub use train::{LwmLoss, RunConfig, TrainConfig};
pub use vit::VitConfig;
pub use vla::VlaConfig;

/// The whole run configuration. Sections that a pipeline stage does not use keep their defaults.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Master seed: every command derives its randomness from it.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub data: DataConfig,
    #[serde(default)]
    pub world: WorldConfig,
    #[serde(default)]
    pub camera: CameraConfig,
    /// The synthetic ego's box, and the metrics' box where `eval.ego_box = "config"` (by
    /// default the metrics use each clip's own `ego_dims`).
    #[serde(default)]
    pub ego: EgoBox,
    #[serde(default)]
    pub lwm: LwmConfig,
    #[serde(default)]
    pub model: ModelConfig,
    #[serde(default)]
    pub vla: VlaConfig,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub sampling: SamplingConfig,
    #[serde(default)]
    pub grpo: GrpoConfig,
    #[serde(default)]
    pub codebook: CodebookConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    #[serde(default)]
    pub text: TextConfig,
    #[serde(default)]
    pub reproduce: ReproduceConfig,
    #[serde(default)]
    pub closed_loop: ClosedLoopConfig,
    /// Left out of the stored config when default, so runs from before the section resume unchanged.
    #[serde(default, skip_serializing_if = "PrivilegedConfig::is_default")]
    pub privileged: PrivilegedConfig,
    /// How the ViT is trained (its shape is `[model.vit]`). Left out of the stored config when
    /// default, so runs from before the section resume unchanged.
    #[serde(default, skip_serializing_if = "VitConfig::is_default")]
    pub vit: VitConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            seed: 0,
            data: DataConfig::default(),
            world: WorldConfig::default(),
            camera: CameraConfig::default(),
            ego: EgoBox::default(),
            lwm: LwmConfig::default(),
            model: ModelConfig::default(),
            grpo: GrpoConfig::default(),
            codebook: CodebookConfig::default(),
            eval: EvalConfig::default(),
            reproduce: ReproduceConfig::default(),
            privileged: PrivilegedConfig::default(),
            vit: VitConfig::default(),
            vla: Default::default(),
            train: TrainConfig::default(),
            sampling: SamplingConfig::default(),
            text: TextConfig::default(),
            closed_loop: ClosedLoopConfig::default(),
        }
    }
}

impl Config {
    /// Load `path` (or the defaults when `None`) with the files it `extends`, apply `--set`
    /// overrides, validate.
    pub fn load(path: Option<&Path>, sets: &[String]) -> Result<Self> {
        let (mut table, origin) = match path {
            Some(p) => (read_extended(p, &mut Vec::new())?, p.display().to_string()),
            None => (toml::Table::new(), "<defaults>".to_string()),
        };
        for s in sets {
            apply_set(&mut table, s)?;
        }
        Self::from_table(table, &origin)
    }

    /// Parse a TOML string (tests, embedded configs).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self> {
        let t: toml::Table = toml::from_str(text).with_context(|| format!("parsing config {origin}"))?;
        Self::from_table(t, origin)
    }

    fn from_table(table: toml::Table, origin: &str) -> Result<Self> {
        let cfg = Self::from_table_unchecked(table, origin)?;
        cfg.validate().with_context(|| format!("config {origin}"))?;
        Ok(cfg)
    }

    /// Keys and types only: `table` over the defaults, no range checks.
    fn from_table_unchecked(table: toml::Table, origin: &str) -> Result<Self> {
        check_backbone_keys(&table).with_context(|| format!("config {origin}"))?;
        // Keys a table leaves out take the *enclosing* default's values, not their own type's
        // `Default`: e.g. `[train.stage2]` with only `steps` keeps Stage 2's lr 1e-6 (serde's
        // field defaults would give RunConfig's 1e-3), and `[model.decoder]` keeps the default
        // decoder's keys (HF config structs have required fields).
        let mut value = toml::Value::try_from(Config::default()).expect("the default config serialises");
        merge(&mut value, toml::Value::Table(table));
        serde_path_to_error::deserialize(value).map_err(|e| {
            let path = e.path().to_string();
            anyhow::anyhow!("config {origin}: key `{path}`: {}", e.into_inner())
        })
    }

    /// Range checks; each message names the key. Each section checks its own keys; the few
    /// checks across sections are here.
    pub fn validate(&self) -> Result<()> {
        self.vla.validate()?;
        self.vit.validate()?;
        self.train.validate()?;
        self.sampling.validate()?;
        self.data.validate()?;
        self.world.validate()?;
        self.camera.validate()?;
        self.closed_loop.validate()?;
        let e = &self.ego;
        check(e.length > 0.0 && e.width > 0.0, "ego.length", "ego box must have positive size")?;
        self.lwm.validate()?;
        self.model.validate()?;
        self.grpo.validate()?;
        self.codebook.validate()?;
        self.eval.validate()?;
        self.text.validate()?;
        self.privileged.validate()?;
        self.reproduce.validate(self.vla.max_branches)
    }

    /// Stable hash of the whole config (checkpoints and artefacts record it).
    pub fn hash(&self) -> String {
        crate::fsutil::sha256_hex(toml::to_string(self).expect("config serialises").as_bytes())
    }
}

fn check(ok: bool, key: &str, msg: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        bail!("key `{key}`: {msg}")
    }
}

/// The top-level key by which a config file names the file it builds on.
pub const EXTENDS: &str = "extends";

/// Read the config file `path` as one table: the file it `extends` (a path relative to `path`'s
/// directory) first, recursively, then `path`'s own keys over it. Each file's keys are checked
/// on their own, so an unknown key names the file it is in. `chain` holds the files that
/// include this one, to refuse a cycle naming it.
fn read_extended(path: &Path, chain: &mut Vec<(PathBuf, String)>) -> Result<toml::Table> {
    let name = path.display().to_string();
    let canon = path.canonicalize().with_context(|| format!("reading config {name}"))?;
    if let Some(i) = chain.iter().position(|(c, _)| *c == canon) {
        let names: Vec<&str> = chain[i..].iter().map(|(_, n)| n.as_str()).chain([name.as_str()]).collect();
        bail!("config {}: `{EXTENDS}` cycle: {}", chain[0].1, names.join(" → "));
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config {name}"))?;
    let mut own: toml::Table = toml::from_str(&text).with_context(|| format!("parsing config {name}"))?;
    let base = match own.remove(EXTENDS) {
        None => None,
        Some(toml::Value::String(b)) => Some(path.parent().unwrap_or(Path::new("")).join(b)),
        Some(v) => bail!(
            "config {name}: key `{EXTENDS}`: expected the path of a config file, got a {}",
            v.type_str()
        ),
    };
    Config::from_table_unchecked(own.clone(), &name)?;
    let Some(base) = base else { return Ok(own) };
    chain.push((canon, name));
    let mut table = read_extended(&base, chain)?;
    chain.pop();
    let mut value = toml::Value::Table(std::mem::take(&mut table));
    merge(&mut value, toml::Value::Table(own));
    match value {
        toml::Value::Table(t) => Ok(t),
        _ => unreachable!("a table merged over a table is a table"),
    }
}

/// The field names serde knows for struct `T` (its `deserialize_struct` call lists them).
fn struct_fields<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
    use serde::de::{value::Error, Error as _, Visitor};
    struct Grab<'a>(&'a mut &'static [&'static str]);
    impl<'de> serde::Deserializer<'de> for Grab<'_> {
        type Error = Error;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Error> {
            Err(Error::custom("not a struct"))
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Error> {
            *self.0 = fields;
            Err(Error::custom("fields read"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
            option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
            ignored_any
        }
    }
    let mut fields: &'static [&'static str] = &[];
    let _ = T::deserialize(Grab(&mut fields));
    fields
}

/// `[model.decoder]` and `[model.vit]` mirror HF `config.json`, whose reader ignores unknown keys
/// (HF files carry many); in a config file an unknown key there is a typo, so name it.
fn check_backbone_keys(table: &toml::Table) -> Result<()> {
    fn sub<'a>(t: Option<&'a toml::Table>, k: &str) -> Option<&'a toml::Table> {
        t.and_then(|t| t.get(k)).and_then(toml::Value::as_table)
    }
    let model = sub(Some(table), "model");
    let decoder = sub(model, "decoder");
    let sections = [
        ("model.decoder", decoder, struct_fields::<Qwen3Config>()),
        ("model.decoder.rope_parameters", sub(decoder, "rope_parameters"), struct_fields::<RopeParameters>()),
        ("model.vit", sub(model, "vit"), struct_fields::<Dinov2Config>()),
    ];
    for (name, t, fields) in sections {
        if let Some(k) = t.into_iter().flat_map(|t| t.keys()).find(|k| !fields.contains(&k.as_str())) {
            bail!("key `{name}.{k}`: unknown field `{k}`, expected one of {}", fields.join(", "));
        }
    }
    Ok(())
}

/// Overlay `over` on `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Apply one `a.b.c=value` override. The value is read as TOML (numbers, booleans, arrays,
/// quoted strings) and falls back to a bare string.
pub fn apply_set(table: &mut toml::Table, set: &str) -> Result<()> {
    let (key, raw) = set.split_once('=').with_context(|| format!("--set `{set}`: expected KEY=VALUE"))?;
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("--set `{set}`: empty key segment");
    }
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("parsed key"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let mut cur = table;
    for p in &parts[..parts.len() - 1] {
        let entry = cur.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = entry.as_table_mut().with_context(|| format!("--set `{set}`: `{p}` is not a table"))?;
    }
    cur.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests;
