//! `[model]`: the backbone (decoder and ViT, inline or from HF directories), where it runs and
//! in which dtype.
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::backbone::{Dinov2Config, Qwen3Config};

/// Where the model runs: `cpu`, `cuda:N` (`cuda` is `cuda:0`) or `auto` (CUDA if available,
/// else CPU). Parsed once, from the config or the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
    Auto,
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || format!("device `{s}`: expected cpu, cuda:N or auto");
        match s {
            "cpu" => Ok(DeviceSpec::Cpu),
            "auto" => Ok(DeviceSpec::Auto),
            "cuda" => Ok(DeviceSpec::Cuda(0)),
            s => match s.strip_prefix("cuda:") {
                Some(i) => i.parse().map(DeviceSpec::Cuda).map_err(|_| bad()),
                None => Err(bad()),
            },
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = String;

    fn try_from(s: String) -> std::result::Result<Self, String> {
        s.parse()
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(i) => write!(f, "cuda:{i}"),
            DeviceSpec::Auto => write!(f, "auto"),
        }
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl DeviceSpec {
    pub fn open(self) -> candle_core::Result<candle_core::Device> {
        match self {
            DeviceSpec::Cpu => Ok(candle_core::Device::Cpu),
            DeviceSpec::Cuda(i) => candle_core::Device::new_cuda(i),
            DeviceSpec::Auto => candle_core::Device::cuda_if_available(0),
        }
    }
}

/// The VLA's activation dtype (`model.dtype`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelDtype {
    /// Everything in f32: on the CPU the fused kernels, bit-identical to a run without the key.
    #[default]
    F32,
    /// bf16 activations over f32 master weights (the composite ops; meant for a GPU).
    Bf16,
}

impl ModelDtype {
    pub fn is_f32(&self) -> bool {
        *self == ModelDtype::F32
    }

    pub fn dtype(self) -> candle_core::DType {
        match self {
            ModelDtype::F32 => candle_core::DType::F32,
            ModelDtype::Bf16 => candle_core::DType::BF16,
        }
    }
}

/// The backbone (paper §4.1 "Implementation"): a DINOv2-style ViT and a Qwen3-style decoder.
/// Each part is given inline with the keys of its HF `config.json` (`[model.decoder]`,
/// `[model.vit]`), or read, with its weights, from an HF directory (`decoder_hf_dir`,
/// `vit_hf_dir`, which then take precedence). Inline parts start from a seeded initialisation.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// `cpu`, `cuda:N`, or `auto` (CUDA when built with `--features cuda` and available).
    pub device: DeviceSpec,
    /// Activation dtype of the VLA (ViT and decoder): `f32`, or `bf16` for GPU training. With
    /// bf16 the parameters and the optimiser state stay f32 (master weights, cast at use), and
    /// norms, softmax, the logits and every loss are computed in f32. The LWM stays f32.
    /// Left out of the stored config when f32, so runs from before the key resume unchanged.
    #[serde(skip_serializing_if = "ModelDtype::is_f32")]
    pub dtype: ModelDtype,
    /// HF directory (config.json + model.safetensors) of a released decoder, e.g. Qwen3-0.6B:
    /// its shape and weights replace `[model.decoder]` (unset: inline, seeded init).
    pub decoder_hf_dir: Option<std::path::PathBuf>,
    /// HF directory of a released ViT, e.g. dinov2-small: its shape and weights replace
    /// `[model.vit]` (unset: inline, seeded init).
    pub vit_hf_dir: Option<std::path::PathBuf>,
    /// The Qwen3-style decoder, in the keys of its HF `config.json`.
    pub decoder: Qwen3Config,
    /// The DINOv2-style ViT, in the keys of its HF `config.json`.
    pub vit: Dinov2Config,
}

impl Default for ModelConfig {
    fn default() -> Self {
        // The decoder of the benchmarks in BENCHMARKS.md; a small ViT for the 64×40 cameras.
        let decoder = serde_json::from_value(serde_json::json!({
            "vocab_size": 1152, "hidden_size": 192, "intermediate_size": 512, "num_hidden_layers": 4,
            "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 48,
            "max_position_embeddings": 4096, "rope_theta": 10000.0, "tie_word_embeddings": true
        }))
        .expect("default decoder config");
        let vit = serde_json::from_value(serde_json::json!({
            "hidden_size": 192, "num_hidden_layers": 4, "num_attention_heads": 3, "mlp_ratio": 4,
            "image_size": 64, "patch_size": 8
        }))
        .expect("default vit config");
        Self {
            device: DeviceSpec::Cpu,
            dtype: ModelDtype::F32,
            decoder_hf_dir: None,
            vit_hf_dir: None,
            decoder,
            vit,
        }
    }
}

impl ModelConfig {
    pub(super) fn validate(&self) -> Result<()> {
        self.decoder.validate().context("key `model.decoder`")?;
        self.vit.validate().context("key `model.vit`")
    }
}
