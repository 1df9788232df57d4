//! Qwen3-style decoder: RMSNorm, q/k RMSNorm, grouped-query attention with RoPE, SwiGLU MLP,
//! optional tied embeddings. It runs over arbitrary input embeddings (`forward_embeds`), so the
//! VLA can interleave continuous and discrete tokens; parameter names are the HF
//! `Qwen3ForCausalLM` names, so released checkpoints load and saved ones open in transformers.
use candle_core::{bail, DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::kv_cache::KvCache;
use super::sampling::Sampler;
use crate::config::Qwen3Config;
use crate::nn::{self, Linear};

/// RMSNorm with a learned scale (differentiable fused op).
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?, eps })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        nn::rms_norm(x, &self.weight, self.eps)
    }
}

/// cos/sin tables for every position up to `max_position_embeddings`, built once; `cs` holds
/// both as rows `[cos | sin]` for the packed attention op.
#[derive(Debug, Clone)]
struct RopeTable {
    cos: Tensor,
    sin: Tensor,
    cs: Tensor,
}

impl RopeTable {
    fn new(cfg: &Qwen3Config, dtype: DType, dev: &Device) -> Result<Self> {
        let hd = cfg.head_dim();
        let half = hd / 2;
        let theta = cfg.rope_theta();
        // As HF: inv_freq in f32, angle = pos · inv_freq in f32.
        let inv: Vec<f32> =
            (0..half).map(|i| (1.0 / theta.powf(2.0 * i as f64 / hd as f64)) as f32).collect();
        let n = cfg.max_position_embeddings;
        let mut cos = Vec::with_capacity(n * half);
        let mut sin = Vec::with_capacity(n * half);
        for p in 0..n {
            for &f in &inv {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        let cos = Tensor::from_vec(cos, (n, half), dev)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, (n, half), dev)?.to_dtype(dtype)?;
        let cs = Tensor::cat(&[&cos, &sin], 1)?;
        Ok(Self { cos, sin, cs })
    }

    fn at(&self, offset: usize, len: usize) -> Result<Rope> {
        let n = self.cos.dim(0)?;
        if offset + len > n {
            bail!("positions {offset}..{} exceed max_position_embeddings = {n}", offset + len);
        }
        Ok(Rope {
            cos: self.cos.narrow(0, offset, len)?,
            sin: self.sin.narrow(0, offset, len)?,
            cs: self.cs.narrow(0, offset, len)?,
        })
    }
}

/// The RoPE tables of one forward's positions.
struct Rope {
    cos: Tensor,
    sin: Tensor,
    cs: Tensor,
}

#[derive(Debug, Clone)]
struct SelfAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl SelfAttention {
    fn new(cfg: &Qwen3Config, vb: VarBuilder) -> Result<Self> {
        let (d, hd) = (cfg.hidden_size, cfg.head_dim());
        let (h, kvh) = (cfg.num_attention_heads, cfg.num_key_value_heads);
        let std = cfg.initializer_range;
        let b = cfg.attention_bias;
        Ok(Self {
            q_proj: Linear::new(vb.pp("q_proj"), d, h * hd, b, std)?,
            k_proj: Linear::new(vb.pp("k_proj"), d, kvh * hd, b, std)?,
            v_proj: Linear::new(vb.pp("v_proj"), d, kvh * hd, b, std)?,
            o_proj: Linear::new(vb.pp("o_proj"), h * hd, d, b, std)?,
            q_norm: RmsNorm::new(vb.pp("q_norm"), hd, cfg.rms_norm_eps)?,
            k_norm: RmsNorm::new(vb.pp("k_norm"), hd, cfg.rms_norm_eps)?,
            heads: h,
            kv_heads: kvh,
            head_dim: hd,
        })
    }

    fn forward(&self, x: &Tensor, rope: &Rope, cache: Option<(&mut KvCache, usize)>) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let hd = self.head_dim;
        let scale = 1.0 / (hd as f64).sqrt();
        let Some(cache) = cache else {
            // Without a cache (training, scoring): one projection matmul and one attention node
            // (the decode loop below keeps q/k/v apart: stacking copies the weights per call).
            let qkv = Linear::forward_stacked(&[&self.q_proj, &self.k_proj, &self.v_proj], x)?;
            let nw = Tensor::cat(&[&self.q_norm.weight, &self.k_norm.weight], 0)?;
            let eps = self.q_norm.eps;
            let wo = self.o_proj.weight();
            let y = nn::qkv_attention(&qkv, &nw, &rope.cs, wo, self.heads, self.kv_heads, eps, scale)?;
            return match self.o_proj.bias() {
                Some(bias) => nn::broadcast_add(&y, bias),
                None => Ok(y),
            };
        };
        let (cos, sin) = (&rope.cos, &rope.sin);
        let q = self.q_proj.forward(x)?.reshape((b, t, self.heads, hd))?;
        let k = self.k_proj.forward(x)?.reshape((b, t, self.kv_heads, hd))?;
        let v = self.v_proj.forward(x)?.reshape((b, t, self.kv_heads, hd))?;
        let q = nn::rope(&self.q_norm.forward(&q)?, cos, sin)?;
        let k = nn::rope(&self.k_norm.forward(&k)?, cos, sin)?;
        let (c, layer) = cache;
        let (k, v) = c.append(layer, &k, &v)?;
        let a = nn::attention(&q, &k, &v, true, scale)?;
        self.o_proj.forward(&a.reshape((b, t, self.heads * hd))?)
    }
}

#[derive(Debug, Clone)]
struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    fn new(cfg: &Qwen3Config, vb: VarBuilder) -> Result<Self> {
        let (d, i, std) = (cfg.hidden_size, cfg.intermediate_size, cfg.initializer_range);
        Ok(Self {
            gate_proj: Linear::new(vb.pp("gate_proj"), d, i, false, std)?,
            up_proj: Linear::new(vb.pp("up_proj"), d, i, false, std)?,
            down_proj: Linear::new(vb.pp("down_proj"), i, d, false, std)?,
        })
    }
}

impl Mlp {
    /// `stacked`: the whole MLP as one graph node with gate and up as one matmul (training);
    /// the decode loop keeps them apart, as stacking copies the weights on every call.
    fn forward(&self, x: &Tensor, stacked: bool) -> Result<Tensor> {
        if stacked {
            let gate_up = Tensor::cat(&[self.gate_proj.weight(), self.up_proj.weight()], 0)?;
            return nn::swiglu_mlp(x, &gate_up, self.down_proj.weight());
        }
        let h = nn::silu_mul(&self.gate_proj.forward(x)?, &self.up_proj.forward(x)?)?;
        self.down_proj.forward(&h)
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    self_attn: SelfAttention,
    mlp: Mlp,
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
}

impl DecoderLayer {
    fn new(cfg: &Qwen3Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: SelfAttention::new(cfg, vb.pp("self_attn"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
            input_layernorm: RmsNorm::new(vb.pp("input_layernorm"), cfg.hidden_size, cfg.rms_norm_eps)?,
            post_attention_layernorm: RmsNorm::new(
                vb.pp("post_attention_layernorm"),
                cfg.hidden_size,
                cfg.rms_norm_eps,
            )?,
        })
    }

    fn forward(&self, x: &Tensor, rope: &Rope, cache: Option<(&mut KvCache, usize)>) -> Result<Tensor> {
        let stacked = cache.is_none();
        let h = self.self_attn.forward(&self.input_layernorm.forward(x)?, rope, cache)?;
        let x = (x + h)?;
        let h = self.mlp.forward(&self.post_attention_layernorm.forward(&x)?, stacked)?;
        x + h
    }
}

/// The decoder (`Qwen3ForCausalLM`): `model.embed_tokens`, `model.layers.N.*`, `model.norm`,
/// `lm_head` (absent when tied).
#[derive(Debug, Clone)]
pub struct Decoder {
    embed_tokens: Tensor,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Tensor,
    rope: RopeTable,
    cfg: Qwen3Config,
    /// Activation dtype (the parameters keep theirs and are cast at use).
    dtype: DType,
}

impl Decoder {
    /// Build under HF names from `vb` (a `VarMap` for training, safetensors for loading).
    pub fn new(cfg: &Qwen3Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        let m = vb.pp("model");
        let d = cfg.hidden_size;
        let embed_tokens = m.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, d),
            "weight",
            Init::Randn { mean: 0.0, stdev: cfg.initializer_range },
        )?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, m.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(m.pp("norm"), d, cfg.rms_norm_eps)?;
        let lm_head = if cfg.tie_word_embeddings {
            embed_tokens.clone()
        } else {
            vb.pp("lm_head").get_with_hints(
                (cfg.vocab_size, d),
                "weight",
                Init::Randn { mean: 0.0, stdev: cfg.initializer_range },
            )?
        };
        let rope = RopeTable::new(cfg, vb.dtype(), vb.device())?;
        Ok(Self { embed_tokens, layers, norm, lm_head, rope, cfg: cfg.clone(), dtype: vb.dtype() })
    }

    /// Run the activations (embeddings, hidden states, KV cache, RoPE tables) in `dtype`; the
    /// parameters stay as built (f32 master weights under bf16) and logits come out in f32.
    pub fn with_dtype(mut self, dtype: DType) -> Result<Self> {
        if dtype != self.dtype {
            self.rope = RopeTable::new(&self.cfg, dtype, self.device())?;
            self.dtype = dtype;
        }
        Ok(self)
    }

    pub fn config(&self) -> &Qwen3Config {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        self.embed_tokens.device()
    }

    /// The activation dtype (see [`Decoder::with_dtype`]).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Token embeddings of `ids: (B, T)` → `(B, T, hidden)`, in the activation dtype (the rows
    /// are cast after the lookup, not the whole table).
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, t) = ids.dims2()?;
        let rows = self.embed_tokens.index_select(&ids.flatten_all()?, 0)?.to_dtype(self.dtype)?;
        rows.reshape((b, t, self.cfg.hidden_size))
    }

    /// An empty KV cache for `batch` rows with room for `capacity` positions.
    pub fn new_cache(&self, batch: usize, capacity: usize) -> Result<KvCache> {
        KvCache::new(
            self.layers.len(),
            batch,
            capacity,
            self.cfg.num_key_value_heads,
            self.cfg.head_dim(),
            self.dtype(),
            self.device(),
        )
    }

    /// Final hidden states `(B, T, hidden)` (after `model.norm`, like HF `last_hidden_state`) for
    /// input embeddings `(B, T, hidden)` at positions `offset .. offset+T`, causal. With a cache,
    /// `offset` must equal `cache.len()`; the new keys/values are appended.
    pub fn forward_embeds(
        &self,
        x: &Tensor,
        offset: usize,
        mut cache: Option<&mut KvCache>,
    ) -> Result<Tensor> {
        let (_, t, _) = x.dims3()?;
        if let Some(c) = cache.as_deref() {
            if c.len() != offset {
                bail!("forward_embeds: offset {offset} but the cache holds {} positions", c.len());
            }
        }
        let rope = self.rope.at(offset, t)?;
        let mut h = x.to_dtype(self.dtype)?;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h, &rope, cache.as_deref_mut().map(|c| (c, i)))?;
        }
        if let Some(c) = cache {
            c.advance(t);
        }
        self.norm.forward(&h)
    }

    /// [`Decoder::forward_embeds`] over token ids `(B, T)`.
    pub fn forward_ids(&self, ids: &Tensor, offset: usize, cache: Option<&mut KvCache>) -> Result<Tensor> {
        self.forward_embeds(&self.embed(ids)?, offset, cache)
    }

    /// Logits over the vocabulary for hidden states `(…, hidden)`, in f32 whatever the
    /// activation dtype: every softmax, loss and sampler reads them.
    pub fn logits(&self, h: &Tensor) -> Result<Tensor> {
        nn::linear(h, &self.lm_head)?.to_dtype(DType::F32)
    }

    /// Autoregressive sampling of `max_new` tokens after `prompt: (B, T)` ids, with a fresh cache.
    /// Returns per-row tokens and their log-probabilities (see [`Sampler`]).
    pub fn generate(
        &self,
        prompt: &Tensor,
        max_new: usize,
        sampler: &mut Sampler,
    ) -> Result<(Vec<Vec<u32>>, Vec<Vec<f32>>)> {
        let (b, t) = prompt.dims2()?;
        let mut cache = self.new_cache(b, t + max_new)?;
        let h = self.forward_ids(prompt, 0, Some(&mut cache))?;
        let mut last = h.narrow(1, t - 1, 1)?;
        let mut toks = vec![Vec::with_capacity(max_new); b];
        let mut lps = vec![Vec::with_capacity(max_new); b];
        for step in 0..max_new {
            let logits = self.logits(&last)?.squeeze(1)?;
            let (next, lp) = sampler.sample(&logits)?;
            for r in 0..b {
                toks[r].push(next[r]);
                lps[r].push(lp[r]);
            }
            if step + 1 == max_new {
                break;
            }
            let ids = Tensor::from_vec(next, (b, 1), self.device())?;
            last = self.forward_ids(&ids, cache.len(), Some(&mut cache))?;
        }
        Ok((toks, lps))
    }
}

/// Mean token cross-entropy of `logits: (N, V)` against `targets: (N,)` (differentiable).
pub use crate::nn::cross_entropy;
