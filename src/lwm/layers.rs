//! Differentiable building blocks of the LWM (no fused candle ops: those drop gradients).
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, Linear, VarBuilder};

/// Small-normal init for embeddings, queries and positional tables (candle's default is N(0, 1)).
pub const EMB_INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// Large negative additive bias for masked keys: exp underflows to exactly 0 next to any unmasked
/// key, and stays finite (no NaN) when a row is fully masked.
const MASKED: f64 = -1e9;

/// A linear layer applied to the last axis of any-rank input as ONE 2-D matmul (candle's
/// `Linear` runs rank-3/4 input as batched matmuls against a broadcast weight: 1.3× slower
/// forward + backward on the [B, N, T, d] agent features, BENCHMARKS.md).
#[derive(Debug, Clone)]
pub struct Dense(Linear);

impl Dense {
    pub fn new(i: usize, o: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self(candle_nn::linear(i, o, vb)?))
    }

    /// Near-zero weights and zero bias: an output layer that starts as (almost) the identity
    /// correction, yet passes gradient upstream from the first step.
    pub fn new_small(i: usize, o: usize, vb: VarBuilder) -> Result<Self> {
        let w = vb.get_with_hints((o, i), "weight", Init::Randn { mean: 0.0, stdev: 1e-3 })?;
        let b = vb.get_with_hints(o, "bias", Init::Const(0.0))?;
        Ok(Self(Linear::new(w, Some(b))))
    }

    pub fn new_no_bias(i: usize, o: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self(candle_nn::linear_no_bias(i, o, vb)?))
    }
}

impl Module for Dense {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let i = dims[dims.len() - 1];
        let rows = x.elem_count() / i.max(1);
        let y = self.0.forward(&x.reshape((rows, i))?)?;
        let mut out = dims.to_vec();
        *out.last_mut().expect("rank ≥ 1") = y.dim(1)?;
        y.reshape(out)
    }
}

/// LayerNorm through `layer_norm_slow` (the fused `LayerNorm::forward` has no backward).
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
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, 1e-5)
    }
}

/// Pre-norm feed-forward `fc2(relu(fc1(norm(x))))` (the residual is added by the caller). ReLU:
/// candle's CPU `gelu` cost 14× a ReLU here and dominated the encoder.
#[derive(Debug, Clone)]
pub struct Mlp {
    norm: Norm,
    fc1: Dense,
    fc2: Dense,
}

impl Mlp {
    pub fn new(d: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: Norm::new(d, vb.pp("norm"))?,
            fc1: Dense::new(d, hidden, vb.pp("fc1"))?,
            fc2: Dense::new(hidden, d, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(&self.norm.forward(x)?)?.relu()?)
    }
}

/// Multi-head cross-attention with an additive key mask.
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Dense,
    k: Dense,
    v: Dense,
    o: Dense,
    heads: usize,
}

impl CrossAttention {
    pub fn new(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: Dense::new(d, d, vb.pp("q"))?,
            // No key bias: it shifts every score of a query equally, so softmax cancels it and it
            // could never receive a gradient.
            k: Dense::new_no_bias(d, d, vb.pp("k"))?,
            v: Dense::new(d, d, vb.pp("v"))?,
            o: Dense::new(d, d, vb.pp("o"))?,
            heads,
        })
    }

    /// `query [B, Lq, d]` attends to `kv [B, Lk, d]`; `key_valid [B, Lk]` (1 keep, 0 mask).
    pub fn forward(&self, query: &Tensor, kv: &Tensor, key_valid: &Tensor) -> Result<Tensor> {
        let (b, lq, d) = query.dims3()?;
        let lk = kv.dim(1)?;
        let (h, dh) = (self.heads, d / self.heads);
        let split = |x: Tensor, l: usize| x.reshape((b, l, h, dh))?.transpose(1, 2)?.contiguous();
        let q = split(self.q.forward(query)?, lq)?;
        let k = split(self.k.forward(kv)?, lk)?;
        let v = split(self.v.forward(kv)?, lk)?;
        let scores = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (dh as f64).sqrt())?;
        let bias = key_valid.affine(-MASKED, MASKED)?.reshape((b, 1, 1, lk))?;
        let attn = candle_nn::ops::softmax(&scores.broadcast_add(&bias)?, D::Minus1)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, lq, d))?;
        self.o.forward(&out)
    }
}
