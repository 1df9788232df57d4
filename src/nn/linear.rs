//! `y = x Wᵀ (+ b)` as one graph node, and [`Linear`], the one linear layer of the backbones and
//! the LWM.
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use candle_core::Module;
use candle_nn::{Init, VarBuilder};

use super::broadcast::{add_row_to_rows, sum_rows};
use super::kernel::*;

// ---------------------------------------------------------------------------------------------
// Linear: y = x Wᵀ (+ b) as one graph node

/// `x Wᵀ` for `x: (…, in)`, `w: (out, in)`, and the output's shape.
fn forward(s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(Vec<f32>, Shape)> {
    let x = contiguous_f32(s1, l1, "linear x")?;
    let w = contiguous_f32(s2, l2, "linear weight")?;
    let (n_out, n_in) = l2.shape().dims2()?;
    let dims = l1.shape().dims();
    if dims.last() != Some(&n_in) {
        bail!("linear: input {:?} does not end in the weight's {n_in} inputs", l1.shape());
    }
    let rows = x.len() / n_in;
    let mut y = alloc(rows * n_out);
    // y (rows × out) = x (rows × in) · Wᵀ, Wᵀ read through strides: no transposed copy.
    unsafe {
        gemm_into(
            rows,
            n_out,
            n_in,
            Dst { ptr: y.as_mut_ptr(), rs: n_out },
            false,
            Src { ptr: x.as_ptr(), rs: n_in, cs: 1 },
            Src { ptr: w.as_ptr(), rs: 1, cs: n_in },
        )
    };
    let mut out = dims.to_vec();
    *out.last_mut().expect("rank ≥ 1") = n_out;
    Ok((y, Shape::from(out)))
}

/// `(dx, dW)` of `y = x Wᵀ`, and with `bias` also `db` (the column sums of `g`).
fn backward(x: &Tensor, w: &Tensor, g: &Tensor, bias: bool) -> Result<(Tensor, Tensor, Option<Vec<f32>>)> {
    let (n_out, n_in) = w.dims2()?;
    let rows = x.elem_count() / n_in;
    let (dx, dw, db) = with_data(x, |x| {
        with_data(w, |w| {
            with_data(g, |g| {
                let mut dx = alloc(rows * n_in);
                let mut dw = alloc(n_out * n_in);
                unsafe {
                    // dx = g W; dW = gᵀ x (gᵀ through strides).
                    gemm_into(
                        rows,
                        n_in,
                        n_out,
                        Dst { ptr: dx.as_mut_ptr(), rs: n_in },
                        false,
                        Src { ptr: g.as_ptr(), rs: n_out, cs: 1 },
                        Src { ptr: w.as_ptr(), rs: n_in, cs: 1 },
                    );
                    gemm_sum_into(
                        n_out,
                        n_in,
                        rows,
                        Dst { ptr: dw.as_mut_ptr(), rs: n_in },
                        false,
                        Src { ptr: g.as_ptr(), rs: 1, cs: n_out },
                        Src { ptr: x.as_ptr(), rs: n_in, cs: 1 },
                    );
                }
                Ok((dx, dw, bias.then(|| sum_rows(g, n_out))))
            })
        })
    })?;
    Ok((cpu_tensor(dx, x.shape())?, cpu_tensor(dw, w.shape())?, db))
}

struct LinearOp;

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "lcdrive-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, shape) = forward(s1, l1, s2, l2)?;
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = backward(x, w, g, false)?;
        Ok((Some(dx), Some(dw)))
    }
}

/// With the bias in the same node: a separate bias add costs backward a gradient buffer (and
/// a pass over it) for the product.
struct LinearBiasOp;

impl CustomOp3 for LinearBiasOp {
    fn name(&self) -> &'static str {
        "lcdrive-linear-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (mut y, shape) = forward(s1, l1, s2, l2)?;
        let b = contiguous_f32(s3, l3, "linear bias")?;
        if b.len() != l2.shape().dims2()?.0 {
            bail!("linear: bias {:?} does not match the weight {:?}", l3.shape(), l2.shape());
        }
        // After the product, as the separate add did: the same rounding.
        add_row_to_rows(&mut y, b);
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = backward(x, w, g, true)?;
        let db = cpu_tensor(db.expect("asked for the bias gradient"), b.shape())?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// `x Wᵀ` over the last dimension of `x: (…, in)` for `w: (out, in)`: one graph node (no reshape
/// or transpose nodes, whose gradients candle would each accumulate into fresh buffers).
pub fn linear(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if fused(x) && fused(w) {
        x.contiguous()?.apply_op2(&w.contiguous()?, LinearOp)
    } else {
        linear_reference(x, w)
    }
}

/// The weight is cast to the input's dtype (a no-op in f32): f32 master weights serve bf16
/// activations, and the cast's backward hands the gradient back in f32.
pub fn linear_reference(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let w = w.to_dtype(x.dtype())?;
    let dims = x.dims().to_vec();
    let n_in = dims[dims.len() - 1];
    let y = x.reshape((x.elem_count() / n_in, n_in))?.matmul(&w.t()?)?;
    let mut out = dims;
    *out.last_mut().expect("rank ≥ 1") = w.dim(0)?;
    y.reshape(out)
}

/// `x Wᵀ + b` (`b: (out)`) as one graph node.
pub fn linear_bias(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    if fused(x) && fused(w) && fused(b) {
        x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, LinearBiasOp)
    } else {
        linear_bias_reference(x, w, b)
    }
}

pub fn linear_bias_reference(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    linear_reference(x, w)?.broadcast_add(&b.to_dtype(x.dtype())?)
}

/// `y = x Wᵀ (+ b)` over the last dimension, for `(…, in)` inputs.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Weights `N(0, std²)` and zero bias: the HF transformers initialisation of the backbones.
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool, std: f64) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Randn { mean: 0.0, stdev: std })?;
        let bias = if bias { Some(vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?) } else { None };
        Ok(Self { weight, bias })
    }

    /// PyTorch's `nn.Linear` initialisation (candle's `linear`): Kaiming-normal weights and a
    /// uniform bias in ±1/√in.
    pub fn kaiming(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let weight =
            vb.get_with_hints((out_dim, in_dim), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let bound = 1. / (in_dim as f64).sqrt();
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", Init::Uniform { lo: -bound, up: bound })?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// Near-zero weights and zero bias: an output layer that starts as (almost) no correction,
    /// yet passes gradient upstream from the first step.
    pub fn small(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        Self::new(vb, in_dim, out_dim, true, 1e-3)
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Linear {
    /// Several projections of the same input as one matmul: weights (and biases) stacked along
    /// the outputs, so the result is `[a | b | …]` along the last dimension.
    pub fn forward_stacked(parts: &[&Linear], x: &Tensor) -> Result<Tensor> {
        let w = Tensor::cat(&parts.iter().map(|l| &l.weight).collect::<Vec<_>>(), 0)?;
        match parts.iter().map(|l| l.bias.as_ref()).collect::<Option<Vec<_>>>() {
            Some(b) if !b.is_empty() => linear_bias(x, &w, &Tensor::cat(&b, 0)?),
            _ => linear(x, &w),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.bias {
            Some(b) => linear_bias(x, &self.weight, b),
            None => linear(x, &self.weight),
        }
    }
}
