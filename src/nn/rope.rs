//! Rotary position embedding (the HF rotate-half form) on `(B, T, H, D)`.
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::kernel::*;

struct Rope {
    /// Backward rotates by the negative angle.
    inverse: bool,
}

fn rope_kernel(x: &[f32], cos: &[f32], sin: &[f32], t_len: usize, h: usize, d: usize, inv: bool) -> Vec<f32> {
    let half = d / 2;
    let mut out = alloc(x.len());
    let sgn = if inv { -1.0 } else { 1.0 };
    // One row = all heads of one (b, t).
    rows_map(&mut out, h * d, |row, o| {
        let t = row % t_len;
        let c = &cos[t * half..(t + 1) * half];
        let s = &sin[t * half..(t + 1) * half];
        let xr = &x[row * h * d..(row + 1) * h * d];
        for hh in 0..h {
            let xi = &xr[hh * d..(hh + 1) * d];
            let oi = &mut o[hh * d..(hh + 1) * d];
            for i in 0..half {
                let (x1, x2) = (xi[i], xi[i + half]);
                let (cc, ss) = (c[i], sgn * s[i]);
                oi[i] = x1 * cc - x2 * ss;
                oi[i + half] = x2 * cc + x1 * ss;
            }
        }
    });
    out
}

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        "lcdrive-rope"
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
        let (_b, t, h, d) = l1.shape().dims4()?;
        let x = contiguous_f32(s1, l1, "rope x")?;
        let cos = contiguous_f32(s2, l2, "rope cos")?;
        let sin = contiguous_f32(s3, l3, "rope sin")?;
        if cos.len() != t * d / 2 || sin.len() != t * d / 2 {
            bail!("rope: tables hold {} values, expected T·D/2 = {}", cos.len(), t * d / 2);
        }
        let out = rope_kernel(x, cos, sin, t, h, d, self.inverse);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = g.apply_op3_no_bwd(cos, sin, &Rope { inverse: !self.inverse })?;
        Ok((Some(dx), None, None))
    }
}

/// Rotary embedding of `x: (B, T, H, D)` with tables `cos, sin: (T, D/2)` (rows = positions).
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if fused(x) && fused(cos) {
        x.contiguous()?.apply_op3(&cos.contiguous()?, &sin.contiguous()?, Rope { inverse: false })
    } else {
        rope_reference(x, cos, sin)
    }
}

pub fn rope_reference(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (_b, t, _h, d) = x.dims4()?;
    let half = d / 2;
    // Tables computed in f32 are cast to the input's dtype (as HF).
    let c = cos.reshape((1, t, 1, half))?.to_dtype(x.dtype())?;
    let s = sin.reshape((1, t, 1, half))?.to_dtype(x.dtype())?;
    let x1 = x.narrow(3, 0, half)?;
    let x2 = x.narrow(3, half, half)?;
    let o1 = (x1.broadcast_mul(&c)? - x2.broadcast_mul(&s)?)?;
    let o2 = (x2.broadcast_mul(&c)? + x1.broadcast_mul(&s)?)?;
    Tensor::cat(&[o1, o2], 3)
}

// ---------------------------------------------------------------------------------------------
// SwiGLU: silu(gate) * up
