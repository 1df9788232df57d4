//! Differentiable building blocks of the LWM (no fused candle ops: those drop gradients).
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::nn::{self, Linear};

/// Small-normal init for embeddings, queries and positional tables (candle's default is N(0, 1)).
pub const EMB_INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// LayerNorm with gain and bias (the fused `nn` op: candle's own fused one has no backward).
#[derive(Debug, Clone)]
pub struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    pub fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", Init::Const(0.0))?,
        })
    }
}

impl Module for Norm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        nn::layer_norm(x, &self.weight, &self.bias, 1e-5)
    }
}

/// Pre-norm feed-forward `fc2(relu(fc1(norm(x))))` (the residual is added by the caller). ReLU:
/// candle's CPU `gelu` cost 14× a ReLU here and dominated the encoder.
#[derive(Debug, Clone)]
pub struct Mlp {
    norm: Norm,
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(d: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: Norm::new(d, vb.pp("norm"))?,
            fc1: Linear::kaiming(vb.pp("fc1"), d, hidden, true)?,
            fc2: Linear::kaiming(vb.pp("fc2"), hidden, d, true)?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&nn::relu(&self.fc1.forward(&self.norm.forward(x)?)?)?)
    }
}

/// Multi-head cross-attention with an additive key mask.
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl CrossAttention {
    pub fn new(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: Linear::kaiming(vb.pp("q"), d, d, true)?,
            // No key bias: it shifts every score of a query equally, so softmax cancels it and it
            // could never receive a gradient.
            k: Linear::kaiming(vb.pp("k"), d, d, false)?,
            v: Linear::kaiming(vb.pp("v"), d, d, true)?,
            o: Linear::kaiming(vb.pp("o"), d, d, true)?,
            heads,
        })
    }

    /// `query [B, Lq, d]` attends to `kv [B, Lk, d]`; `key_valid [B, Lk]` (1 keep, 0 mask). One
    /// fused node (`nn::attention_masked`): the heads-last layout needs no transposes.
    pub fn forward(&self, query: &Tensor, kv: &Tensor, key_valid: &Tensor) -> Result<Tensor> {
        let (b, lq, d) = query.dims3()?;
        let lk = kv.dim(1)?;
        let (h, dh) = (self.heads, d / self.heads);
        let q = self.q.forward(query)?.reshape((b, lq, h, dh))?;
        let k = self.k.forward(kv)?.reshape((b, lk, h, dh))?;
        let v = self.v.forward(kv)?.reshape((b, lk, h, dh))?;
        let out =
            nn::attention_masked(&q, &k, &v, key_valid, 1.0 / (dh as f64).sqrt())?.reshape((b, lq, d))?;
        self.o.forward(&out)
    }
}
