//! The backbones' configs, mirroring the HF `config.json` fields that shape each model, so a
//! released checkpoint's file deserialises as it is and a saved one opens in transformers.
use serde::{Deserialize, Serialize};

/// Mirrors the fields of HF `Qwen3Config` (`config.json`) that shape the model. Unknown keys in
/// `config.json` are ignored (HF files carry many).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Qwen3Config {
    /// Rows of the token embedding (and output head); must hold every token the layout uses.
    pub vocab_size: usize,
    /// Width of the residual stream (d_model).
    pub hidden_size: usize,
    /// Width of each SwiGLU feed-forward block.
    pub intermediate_size: usize,
    /// Decoder layers.
    pub num_hidden_layers: usize,
    /// Query heads per layer.
    pub num_attention_heads: usize,
    /// Key/value heads per layer (grouped-query attention; divides the query heads).
    pub num_key_value_heads: usize,
    /// Width of one attention head (unset: `hidden_size / num_attention_heads`).
    #[serde(default)]
    pub head_dim: Option<usize>,
    /// Longest sequence the RoPE tables cover (tokens).
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: usize,
    /// ε of every RMSNorm.
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
    /// RoPE base frequency θ; transformers < 5 writes it here at the top level …
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_theta: Option<f64>,
    /// … transformers ≥ 5 inside `rope_parameters` (which then takes precedence).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<RopeParameters>,
    /// The output head reuses the token embedding matrix.
    #[serde(default)]
    pub tie_word_embeddings: bool,
    /// Biases on the q/k/v/o projections.
    #[serde(default)]
    pub attention_bias: bool,
    /// Feed-forward activation (only `silu`).
    #[serde(default = "default_act")]
    pub hidden_act: String,
    /// Std of the seeded normal initialisation of the weights.
    #[serde(default = "default_init_range")]
    pub initializer_range: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RopeParameters {
    /// RoPE base frequency θ.
    pub rope_theta: f64,
    /// RoPE scaling (only `default`: none).
    #[serde(default = "default_rope_type")]
    pub rope_type: String,
}

fn default_max_pos() -> usize {
    4096
}
fn default_rms_eps() -> f64 {
    1e-6
}
fn default_act() -> String {
    "silu".into()
}
fn default_init_range() -> f64 {
    0.02
}
fn default_rope_type() -> String {
    "default".into()
}

impl Qwen3Config {
    pub fn head_dim(&self) -> usize {
        self.head_dim.unwrap_or(self.hidden_size / self.num_attention_heads)
    }

    pub fn rope_theta(&self) -> f64 {
        self.rope_parameters.as_ref().map(|p| p.rope_theta).or(self.rope_theta).unwrap_or(10_000.0)
    }

    /// Shape checks, each naming the field.
    pub fn validate(&self) -> anyhow::Result<()> {
        let c =
            |ok: bool, what: &str| if ok { Ok(()) } else { Err(anyhow::anyhow!("decoder config: {what}")) };
        c(self.vocab_size > 0, "`vocab_size` must be > 0")?;
        c(self.num_hidden_layers > 0, "`num_hidden_layers` must be > 0")?;
        c(self.num_attention_heads > 0 && self.num_key_value_heads > 0, "heads must be > 0")?;
        c(
            self.num_attention_heads % self.num_key_value_heads == 0,
            "`num_attention_heads` must be a multiple of `num_key_value_heads`",
        )?;
        c(self.head_dim() % 2 == 0, "`head_dim` must be even (RoPE)")?;
        c(self.hidden_act == "silu", "only `hidden_act = \"silu\"` is supported")?;
        if let Some(p) = &self.rope_parameters {
            c(p.rope_type == "default", "only `rope_parameters.rope_type = \"default\"` is supported")?;
        }
        Ok(())
    }

    /// Trainable parameters (tied embeddings counted once).
    pub fn num_parameters(&self) -> usize {
        let (d, hd) = (self.hidden_size, self.head_dim());
        let (q, kv) = (self.num_attention_heads * hd, self.num_key_value_heads * hd);
        let bias = if self.attention_bias { q + 2 * kv + d } else { 0 };
        let layer = d * (q + 2 * kv) + q * d + bias + 2 * hd + 3 * d * self.intermediate_size + 2 * d;
        let head = if self.tie_word_embeddings { 0 } else { self.vocab_size * d };
        self.vocab_size * d + self.num_hidden_layers * layer + d + head
    }
}

/// Mirrors HF `Dinov2Config` (and `Dinov2WithRegistersConfig`'s `num_register_tokens`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Dinov2Config {
    /// Width of the patch tokens.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// Transformer layers.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads per layer.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// Feed-forward width as a multiple of `hidden_size`.
    #[serde(default = "d_mlp_ratio")]
    pub mlp_ratio: usize,
    /// Feed-forward activation (only `gelu`).
    #[serde(default = "d_act")]
    pub hidden_act: String,
    /// Std of the seeded normal initialisation of the weights.
    #[serde(default = "d_init")]
    pub initializer_range: f64,
    /// ε of every LayerNorm.
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// Side of the square grid the position embeddings were trained for (pixels).
    #[serde(default = "d_image")]
    pub image_size: usize,
    /// Side of a square patch (pixels).
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    /// Input channels (3: RGB).
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    /// Biases on the q/k/v projections.
    #[serde(default = "d_true")]
    pub qkv_bias: bool,
    /// Initial LayerScale factor on each residual branch.
    #[serde(default = "d_one")]
    pub layerscale_value: f64,
    /// SwiGLU feed-forward (not supported: must be `false`).
    #[serde(default)]
    pub use_swiglu_ffn: bool,
    /// Register tokens appended to the patch tokens (DINOv2 with registers).
    #[serde(default)]
    pub num_register_tokens: usize,
    /// Not used here (masked image modelling); written `false` so HF expects no `mask_token`.
    #[serde(default)]
    pub use_mask_token: bool,
}

fn d_hidden() -> usize {
    768
}
fn d_layers() -> usize {
    12
}
fn d_heads() -> usize {
    12
}
fn d_mlp_ratio() -> usize {
    4
}
fn d_act() -> String {
    "gelu".into()
}
fn d_init() -> f64 {
    0.02
}
fn d_eps() -> f64 {
    1e-6
}
fn d_image() -> usize {
    224
}
fn d_patch() -> usize {
    14
}
fn d_channels() -> usize {
    3
}
fn d_true() -> bool {
    true
}
fn d_one() -> f64 {
    1.0
}

impl Dinov2Config {
    pub fn validate(&self) -> anyhow::Result<()> {
        let c = |ok: bool, what: &str| if ok { Ok(()) } else { Err(anyhow::anyhow!("vit config: {what}")) };
        c(self.hidden_size % self.num_attention_heads.max(1) == 0, "`hidden_size` must divide by heads")?;
        c(self.patch_size > 0 && self.image_size >= self.patch_size, "`image_size` must be ≥ `patch_size`")?;
        c(self.hidden_act == "gelu", "only `hidden_act = \"gelu\"` is supported")?;
        c(!self.use_swiglu_ffn, "`use_swiglu_ffn` is not supported")?;
        Ok(())
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn num_parameters(&self) -> usize {
        let d = self.hidden_size;
        let m = d * self.mlp_ratio;
        let p = self.num_channels * self.patch_size * self.patch_size;
        let b = if self.qkv_bias { 3 * d } else { 0 };
        let layer = 3 * d * d + b + d * d + d + m * d + m + d * m + d + 4 * d + 2 * d;
        let emb = d * p + d + d + (1 + self.grid() * self.grid()) * d + self.num_register_tokens * d;
        emb + self.num_hidden_layers * layer + 2 * d
    }
}
