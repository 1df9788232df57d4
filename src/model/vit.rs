//! DINOv2-style ViT image encoder: patch embedding, CLS (+ optional register) tokens, learned
//! position embeddings resampled (bicubic, as HF) to the input's patch grid, pre-norm blocks with
//! LayerScale and a GELU MLP, final LayerNorm. Parameter names follow HF `Dinov2Model`.
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::Dinov2Config;
use crate::nn;
use crate::nn::Linear;

#[derive(Debug, Clone)]
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    fn new(vb: VarBuilder, d: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", Init::Const(0.0))?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        nn::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    query: Linear,
    key: Linear,
    value: Linear,
    dense: Linear,
    scale1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    scale2: Tensor,
    heads: usize,
}

impl Block {
    fn new(cfg: &Dinov2Config, vb: VarBuilder) -> Result<Self> {
        let (d, std) = (cfg.hidden_size, cfg.initializer_range);
        let a = vb.pp("attention");
        let ls = Init::Const(cfg.layerscale_value);
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), d, cfg.layer_norm_eps)?,
            query: Linear::new(a.pp("attention").pp("query"), d, d, cfg.qkv_bias, std)?,
            key: Linear::new(a.pp("attention").pp("key"), d, d, cfg.qkv_bias, std)?,
            value: Linear::new(a.pp("attention").pp("value"), d, d, cfg.qkv_bias, std)?,
            dense: Linear::new(a.pp("output").pp("dense"), d, d, true, std)?,
            scale1: vb.pp("layer_scale1").get_with_hints(d, "lambda1", ls)?,
            norm2: LayerNorm::new(vb.pp("norm2"), d, cfg.layer_norm_eps)?,
            fc1: Linear::new(vb.pp("mlp").pp("fc1"), d, d * cfg.mlp_ratio, true, std)?,
            fc2: Linear::new(vb.pp("mlp").pp("fc2"), d * cfg.mlp_ratio, d, true, std)?,
            scale2: vb.pp("layer_scale2").get_with_hints(d, "lambda1", ls)?,
            heads: cfg.num_attention_heads,
        })
    }
}

impl Module for Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.heads;
        let h = self.norm1.forward(x)?;
        let split = |l: &Linear| l.forward(&h)?.reshape((b, t, self.heads, hd));
        let a = nn::attention(
            &split(&self.query)?,
            &split(&self.key)?,
            &split(&self.value)?,
            false,
            1.0 / (hd as f64).sqrt(),
        )?;
        let a = self.dense.forward(&a.reshape((b, t, d))?)?;
        let x = (x + nn::broadcast_mul(&a, &self.scale1)?)?;
        let h = self.fc2.forward(&nn::gelu(&self.fc1.forward(&self.norm2.forward(&x)?)?)?)?;
        x + nn::broadcast_mul(&h, &self.scale2)?
    }
}

/// Row-stochastic `(out, in)` matrix of PyTorch's bicubic resampling (A = −0.75,
/// `align_corners=False`, no antialias), so position embeddings resample exactly as in HF.
pub fn bicubic_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    const A: f64 = -0.75;
    let c1 = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = n_in as f64 / n_out as f64;
    let mut m = vec![0f32; n_out * n_in];
    for i in 0..n_out {
        let x = scale * (i as f64 + 0.5) - 0.5;
        let x0 = x.floor();
        let t = x - x0;
        let w = [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)];
        for (k, wk) in w.iter().enumerate() {
            let j = (x0 as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
            m[i * n_in + j] += *wk as f32;
        }
    }
    m
}

/// The ViT (`Dinov2Model`): `embeddings.*`, `encoder.layer.N.*`, `layernorm.*`.
#[derive(Debug, Clone)]
pub struct Vit {
    patch_w: Tensor,
    patch_b: Tensor,
    cls_token: Tensor,
    register_tokens: Option<Tensor>,
    position_embeddings: Tensor,
    blocks: Vec<Block>,
    layernorm: LayerNorm,
    cfg: Dinov2Config,
    /// Activation dtype (the parameters keep theirs and are cast at use).
    dtype: DType,
}

impl Vit {
    pub fn new(cfg: &Dinov2Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        let (d, p, std) = (cfg.hidden_size, cfg.patch_size, cfg.initializer_range);
        let e = vb.pp("embeddings");
        let randn = Init::Randn { mean: 0.0, stdev: std };
        let proj = e.pp("patch_embeddings").pp("projection");
        let patch_w = proj.get_with_hints((d, cfg.num_channels, p, p), "weight", randn)?;
        let patch_b = proj.get_with_hints(d, "bias", Init::Const(0.0))?;
        let cls_token = e.get_with_hints((1, 1, d), "cls_token", randn)?;
        let register_tokens = if cfg.num_register_tokens > 0 {
            Some(e.get_with_hints((1, cfg.num_register_tokens, d), "register_tokens", randn)?)
        } else {
            None
        };
        let g = cfg.grid();
        let position_embeddings = e.get_with_hints((1, 1 + g * g, d), "position_embeddings", randn)?;
        let blocks = (0..cfg.num_hidden_layers)
            .map(|i| Block::new(cfg, vb.pp("encoder").pp("layer").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let layernorm = LayerNorm::new(vb.pp("layernorm"), d, cfg.layer_norm_eps)?;
        Ok(Self {
            patch_w,
            patch_b,
            cls_token,
            register_tokens,
            position_embeddings,
            blocks,
            layernorm,
            cfg: cfg.clone(),
            dtype: vb.dtype(),
        })
    }

    /// Run the activations in `dtype` (pixels are cast on entry); the parameters stay as built.
    pub fn with_dtype(mut self, dtype: DType) -> Self {
        self.dtype = dtype;
        self
    }

    pub fn config(&self) -> &Dinov2Config {
        &self.cfg
    }

    /// Tokens per image for an `h × w` input: CLS + registers + patches.
    pub fn num_tokens(&self, h: usize, w: usize) -> usize {
        let p = self.cfg.patch_size;
        1 + self.cfg.num_register_tokens + (h / p) * (w / p)
    }

    /// Position embeddings for a `gh × gw` patch grid: `(1, 1 + gh·gw, hidden)`.
    fn positions(&self, gh: usize, gw: usize) -> Result<Tensor> {
        let g = self.cfg.grid();
        let d = self.cfg.hidden_size;
        let cls = self.position_embeddings.narrow(1, 0, 1)?;
        let grid = self.position_embeddings.narrow(1, 1, g * g)?;
        if gh == g && gw == g {
            return Ok(self.position_embeddings.clone());
        }
        let dev = grid.device();
        let dt = grid.dtype();
        let wh = Tensor::from_vec(bicubic_matrix(g, gh), (gh, g), dev)?.to_dtype(dt)?;
        let ww = Tensor::from_vec(bicubic_matrix(g, gw), (gw, g), dev)?.to_dtype(dt)?;
        // Separable: rows first (gh, g·d), then columns per row.
        let t = wh.matmul(&grid.reshape((g, g * d))?)?.reshape((gh, g, d))?;
        let t = ww.unsqueeze(0)?.broadcast_as((gh, gw, g))?.contiguous()?.matmul(&t)?;
        Tensor::cat(&[cls, t.reshape((1, gh * gw, d))?], 1)
    }

    /// `pixel_values: (B, C, H, W)` → final hidden states `(B, 1 + registers + patches, hidden)`
    /// (HF `last_hidden_state`). Pixels beyond a multiple of the patch size are ignored (as the
    /// strided convolution does).
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = pixel_values.dims4()?;
        let p = self.cfg.patch_size;
        let (gh, gw) = (h / p, w / p);
        let d = self.cfg.hidden_size;
        if c != self.cfg.num_channels || gh == 0 || gw == 0 {
            candle_core::bail!(
                "vit: input {:?} does not fit {} channels and patch {p}",
                pixel_values.dims(),
                c
            );
        }
        // Patchify as a matmul: (B·gh·gw, C·p·p) × (C·p·p, d) — the conv with stride = kernel.
        let dt = self.dtype;
        let x = pixel_values.to_dtype(dt)?.narrow(2, 0, gh * p)?.narrow(3, 0, gw * p)?;
        let x = x.reshape((b, c, gh, p, gw, p))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?;
        let x = x.reshape((b * gh * gw, c * p * p))?;
        let wt = self.patch_w.reshape((d, c * p * p))?.to_dtype(dt)?;
        let x = nn::broadcast_add(&x.matmul(&wt.t()?)?, &self.patch_b)?.reshape((b, gh * gw, d))?;
        let cls = self.cls_token.to_dtype(dt)?.broadcast_as((b, 1, d))?;
        let x = nn::broadcast_add(&Tensor::cat(&[cls, x], 1)?, &self.positions(gh, gw)?)?;
        let mut x = match &self.register_tokens {
            // Registers go after CLS and carry no position embedding (as HF with-registers).
            Some(r) => {
                let r = r.to_dtype(dt)?.broadcast_as((b, self.cfg.num_register_tokens, d))?;
                Tensor::cat(&[x.narrow(1, 0, 1)?, r, x.narrow(1, 1, gh * gw)?], 1)?
            }
            None => x,
        };
        for blk in &self.blocks {
            x = blk.forward(&x)?;
        }
        self.layernorm.forward(&x)
    }

    /// The activation dtype (see [`Vit::with_dtype`]).
    pub fn dtype(&self) -> DType {
        self.dtype
    }
}
