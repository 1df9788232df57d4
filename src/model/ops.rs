//! Differentiable fused ops: RMSNorm, LayerNorm, RoPE, SwiGLU and (masked) attention.
//!
//! candle's own fused versions (`ops::rms_norm`, `softmax_last_dim`, `rotary_emb::rope`, CPU
//! `flash_attn`) have no backward and drop gradients silently. Each op here is a `CustomOp` with
//! a fused CPU f32 kernel and an analytic backward; on other devices or dtypes the same function
//! falls back to a composition of differentiable candle ops (`*_reference`, also what the tests
//! compare the kernels against).
//!
//! Layouts: activations are `(B, T, H, D)` ("heads last") so that projections reshape into heads
//! without transposes; attention reads K/V with any batch stride so a KV-cache view (a narrow of
//! a preallocated buffer) is used in place.
use std::cell::RefCell;

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor, D};
use gemm::Parallelism;
use rayon::prelude::*;

/// Work below this many elements runs on the calling thread (rayon's fork/join costs µs).
const PAR_MIN: usize = 1 << 15;
/// Query rows per attention block; causal blocks stop at their last visible key.
const Q_BLOCK: usize = 64;

fn fused(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(&v[l.start_offset()..]),
        _ => bail!("{what}: expected f32 storage"),
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    if !l.is_contiguous() {
        bail!("{what}: expected a contiguous input");
    }
    Ok(&f32_slice(s, l, what)?[..l.shape().elem_count()])
}

/// Run `f` on the f32 data of a CPU tensor made contiguous.
fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(c) => f(contiguous_f32(c, l, "fused op")?),
        _ => bail!("fused op: expected a CPU tensor"),
    }
}

fn cpu_tensor(v: Vec<f32>, shape: impl Into<Shape>) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu)
}

/// Uninitialised-free allocation without touching every page twice: callers overwrite all.
fn alloc(n: usize) -> Vec<f32> {
    vec![0f32; n]
}

#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}
#[derive(Clone, Copy)]
struct SyncConstPtr(*const f32);
unsafe impl Send for SyncConstPtr {}
unsafe impl Sync for SyncConstPtr {}

/// Apply `f(row_in..., row_out)` over rows of length `d`, in parallel when large.
fn rows_map(out: &mut [f32], d: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if out.len() >= PAR_MIN {
        out.par_chunks_mut(d).enumerate().for_each(|(i, o)| f(i, o));
    } else {
        out.chunks_mut(d).enumerate().for_each(|(i, o)| f(i, o));
    }
}

// ---------------------------------------------------------------------------------------------
// RMSNorm

struct RmsNorm {
    eps: f32,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "lcdrive-rms-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "rms_norm x")?;
        let w = contiguous_f32(s2, l2, "rms_norm weight")?;
        let d = w.len();
        let mut out = alloc(x.len());
        rows_map(&mut out, d, |i, o| {
            let xr = &x[i * d..(i + 1) * d];
            let ms = xr.iter().map(|v| v * v).sum::<f32>() / d as f32;
            let r = 1.0 / (ms + self.eps).sqrt();
            for ((o, &xv), &wv) in o.iter_mut().zip(xr).zip(w) {
                *o = xv * r * wv;
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let d = w.elem_count();
        let (dx, dw) = with_data(x, |x| {
            with_data(w, |w| {
                with_data(g, |g| {
                    let rows = x.len() / d;
                    let mut dx = alloc(x.len());
                    // Per-row dw contributions are summed per chunk of rows to stay parallel.
                    let chunk = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
                    let partial: Vec<Vec<f32>> = dx
                        .par_chunks_mut(chunk * d)
                        .enumerate()
                        .map(|(c, dxc)| {
                            let mut dw = vec![0f32; d];
                            for (k, dxr) in dxc.chunks_mut(d).enumerate() {
                                let i = c * chunk + k;
                                let xr = &x[i * d..(i + 1) * d];
                                let gr = &g[i * d..(i + 1) * d];
                                let ms = xr.iter().map(|v| v * v).sum::<f32>() / d as f32;
                                let r = 1.0 / (ms + self.eps).sqrt();
                                let mut dot = 0f32;
                                for j in 0..d {
                                    let xh = xr[j] * r;
                                    dw[j] += gr[j] * xh;
                                    dot += gr[j] * w[j] * xh;
                                }
                                let mean = dot / d as f32;
                                for j in 0..d {
                                    dxr[j] = r * (gr[j] * w[j] - xr[j] * r * mean);
                                }
                            }
                            dw
                        })
                        .collect();
                    let mut dw = vec![0f32; d];
                    for p in partial {
                        for (a, b) in dw.iter_mut().zip(p) {
                            *a += b;
                        }
                    }
                    Ok((dx, dw))
                })
            })
        })?;
        Ok((Some(cpu_tensor(dx, x.shape())?), Some(cpu_tensor(dw, w.shape())?)))
    }
}

/// RMSNorm over the last dimension: `x / sqrt(mean(x²) + eps) * w`.
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    if fused(x) && fused(w) {
        x.contiguous()?.apply_op2(w, RmsNorm { eps: eps as f32 })
    } else {
        rms_norm_reference(x, w, eps)
    }
}

pub fn rms_norm_reference(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    let r = (x.sqr()?.mean_keepdim(D::Minus1)? + eps)?.sqrt()?.recip()?;
    x.broadcast_mul(&r)?.broadcast_mul(w)
}

// ---------------------------------------------------------------------------------------------
// LayerNorm (the ViT's)

struct LayerNorm {
    eps: f32,
}

fn ln_stats(xr: &[f32], eps: f32) -> (f32, f32) {
    let d = xr.len() as f32;
    let mean = xr.iter().sum::<f32>() / d;
    let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "lcdrive-layer-norm"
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
        let x = contiguous_f32(s1, l1, "layer_norm x")?;
        let w = contiguous_f32(s2, l2, "layer_norm weight")?;
        let b = contiguous_f32(s3, l3, "layer_norm bias")?;
        let d = w.len();
        let mut out = alloc(x.len());
        rows_map(&mut out, d, |i, o| {
            let xr = &x[i * d..(i + 1) * d];
            let (mean, r) = ln_stats(xr, self.eps);
            for j in 0..d {
                o[j] = (xr[j] - mean) * r * w[j] + b[j];
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = w.elem_count();
        let (dx, dw, db) = with_data(x, |x| {
            with_data(w, |w| {
                with_data(g, |g| {
                    let rows = x.len() / d;
                    let mut dx = alloc(x.len());
                    let chunk = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
                    let partial: Vec<(Vec<f32>, Vec<f32>)> = dx
                        .par_chunks_mut(chunk * d)
                        .enumerate()
                        .map(|(c, dxc)| {
                            let mut dw = vec![0f32; d];
                            let mut db = vec![0f32; d];
                            for (k, dxr) in dxc.chunks_mut(d).enumerate() {
                                let i = c * chunk + k;
                                let xr = &x[i * d..(i + 1) * d];
                                let gr = &g[i * d..(i + 1) * d];
                                let (mean, r) = ln_stats(xr, self.eps);
                                let (mut s1, mut s2) = (0f32, 0f32);
                                for j in 0..d {
                                    let xh = (xr[j] - mean) * r;
                                    let gw = gr[j] * w[j];
                                    dw[j] += gr[j] * xh;
                                    db[j] += gr[j];
                                    s1 += gw;
                                    s2 += gw * xh;
                                }
                                let (m1, m2) = (s1 / d as f32, s2 / d as f32);
                                for j in 0..d {
                                    let xh = (xr[j] - mean) * r;
                                    dxr[j] = r * (gr[j] * w[j] - m1 - xh * m2);
                                }
                            }
                            (dw, db)
                        })
                        .collect();
                    let (mut dw, mut db) = (vec![0f32; d], vec![0f32; d]);
                    for (pw, pb) in partial {
                        for j in 0..d {
                            dw[j] += pw[j];
                            db[j] += pb[j];
                        }
                    }
                    Ok((dx, dw, db))
                })
            })
        })?;
        Ok((
            Some(cpu_tensor(dx, x.shape())?),
            Some(cpu_tensor(dw, w.shape())?),
            Some(cpu_tensor(db, b.shape())?),
        ))
    }
}

/// LayerNorm over the last dimension with weight and bias.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if fused(x) && fused(w) && fused(b) {
        x.contiguous()?.apply_op3(w, b, LayerNorm { eps: eps as f32 })
    } else {
        layer_norm_reference(x, w, b, eps)
    }
}

pub fn layer_norm_reference(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let r = (xc.sqr()?.mean_keepdim(D::Minus1)? + eps)?.sqrt()?.recip()?;
    xc.broadcast_mul(&r)?.broadcast_mul(w)?.broadcast_add(b)
}

// ---------------------------------------------------------------------------------------------
// RoPE (rotate-half convention, as HF Llama/Qwen)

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
    let c = cos.reshape((1, t, 1, half))?;
    let s = sin.reshape((1, t, 1, half))?;
    let x1 = x.narrow(3, 0, half)?;
    let x2 = x.narrow(3, half, half)?;
    let o1 = (x1.broadcast_mul(&c)? - x2.broadcast_mul(&s)?)?;
    let o2 = (x2.broadcast_mul(&c)? + x1.broadcast_mul(&s)?)?;
    Tensor::cat(&[o1, o2], 3)
}

// ---------------------------------------------------------------------------------------------
// SwiGLU: silu(gate) * up

struct SiluMul;

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl CustomOp2 for SiluMul {
    fn name(&self) -> &'static str {
        "lcdrive-silu-mul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s1, l1, "silu_mul gate")?;
        let u = contiguous_f32(s2, l2, "silu_mul up")?;
        if g.len() != u.len() {
            bail!("silu_mul: gate and up differ in size");
        }
        let mut out = alloc(g.len());
        let d = l1.shape().dims().last().copied().unwrap_or(1).max(1);
        rows_map(&mut out, d, |i, o| {
            for j in 0..o.len() {
                let gv = g[i * d + j];
                o[j] = gv * sigmoid(gv) * u[i * d + j];
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dg, du) = with_data(gate, |gt| {
            with_data(up, |u| {
                with_data(g, |gr| {
                    let n = gt.len();
                    let mut dg = alloc(n);
                    let mut du = alloc(n);
                    let body = |(i, (a, b)): (usize, (&mut f32, &mut f32))| {
                        let x = gt[i];
                        let s = sigmoid(x);
                        *b = gr[i] * x * s;
                        *a = gr[i] * u[i] * s * (1.0 + x * (1.0 - s));
                    };
                    if n >= PAR_MIN {
                        dg.par_iter_mut().zip(du.par_iter_mut()).enumerate().for_each(body);
                    } else {
                        dg.iter_mut().zip(du.iter_mut()).enumerate().for_each(body);
                    }
                    Ok((dg, du))
                })
            })
        })?;
        Ok((Some(cpu_tensor(dg, gate.shape())?), Some(cpu_tensor(du, up.shape())?)))
    }
}

/// `silu(gate) * up`, the SwiGLU MLP's gate.
pub fn silu_mul(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if fused(gate) && fused(up) {
        gate.contiguous()?.apply_op2(&up.contiguous()?, SiluMul)
    } else {
        silu_mul_reference(gate, up)
    }
}

pub fn silu_mul_reference(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    gate.silu()? * up
}

// ---------------------------------------------------------------------------------------------
// GELU (exact, erf form — HF "gelu")

struct Gelu;

/// erf with |error| < 1.2e-7 (Numerical Recipes' erfc Chebyshev fit); candle's CPU erf is
/// several times slower per element.
fn erf(x: f32) -> f32 {
    let z = (x as f64).abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.26551223
            + t * (1.00002368
                + t * (0.37409196
                    + t * (0.09678418
                        + t * (-0.18628806
                            + t * (0.27886807
                                + t * (-1.13520398
                                    + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277)))))))))
            .exp();
    let v = 1.0 - r;
    (if x >= 0.0 { v } else { -v }) as f32
}

impl candle_core::CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "lcdrive-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "gelu x")?;
        let mut out = alloc(x.len());
        let f = |(o, &v): (&mut f32, &f32)| *o = 0.5 * v * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
        if x.len() >= PAR_MIN {
            out.par_iter_mut().zip(x.par_iter()).for_each(f);
        } else {
            out.iter_mut().zip(x.iter()).for_each(f);
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let dx = with_data(x, |x| {
            with_data(g, |g| {
                let mut dx = alloc(x.len());
                let inv_sqrt_2pi = 0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2;
                let f = |(i, d): (usize, &mut f32)| {
                    let v = x[i];
                    let cdf = 0.5 * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
                    *d = g[i] * (cdf + v * inv_sqrt_2pi * (-0.5 * v * v).exp());
                };
                if x.len() >= PAR_MIN {
                    dx.par_iter_mut().enumerate().for_each(f);
                } else {
                    dx.iter_mut().enumerate().for_each(f);
                }
                Ok(dx)
            })
        })?;
        Ok(Some(cpu_tensor(dx, x.shape())?))
    }
}

/// Exact (erf) GELU, as HF's `"gelu"`.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if fused(x) {
        x.contiguous()?.apply_op1(Gelu)
    } else {
        x.gelu_erf()
    }
}

// ---------------------------------------------------------------------------------------------
// Attention

struct Attention {
    causal: bool,
    scale: f32,
}

/// Geometry of one attention call. Q: (B, Tq, Hq, D); K, V: (B, Tk, Hkv, D); each with an
/// arbitrary batch stride and contiguous (T, H, D) inside. Causal rows see keys up to
/// `i + (Tk - Tq)` (the cached prefix plus themselves).
#[derive(Clone, Copy)]
struct Geom {
    b: usize,
    tq: usize,
    tk: usize,
    hq: usize,
    hkv: usize,
    d: usize,
    q_bs: usize,
    k_bs: usize,
    v_bs: usize,
    causal: bool,
    scale: f32,
}

impl Geom {
    fn new(lq: &Layout, lk: &Layout, lv: &Layout, causal: bool, scale: f32) -> Result<Self> {
        let (b, tq, hq, d) = lq.shape().dims4()?;
        let (bk, tk, hkv, dk) = lk.shape().dims4()?;
        if lv.shape() != lk.shape() || bk != b || dk != d {
            bail!("attention: q {:?}, k {:?}, v {:?} do not match", lq.shape(), lk.shape(), lv.shape());
        }
        if hkv == 0 || hq % hkv != 0 {
            bail!("attention: {hq} query heads are not a multiple of {hkv} kv heads");
        }
        if causal && tk < tq {
            bail!("attention: causal with fewer keys ({tk}) than queries ({tq})");
        }
        let inner = |l: &Layout, h: usize, what: &str| -> Result<usize> {
            let s = l.stride();
            if s[3] != 1 || s[2] != d || s[1] != h * d {
                bail!("attention: {what} must be contiguous inside each batch row (strides {s:?})");
            }
            Ok(s[0])
        };
        Ok(Self {
            b,
            tq,
            tk,
            hq,
            hkv,
            d,
            q_bs: inner(lq, hq, "q")?,
            k_bs: inner(lk, hkv, "k")?,
            v_bs: inner(lv, hkv, "v")?,
            causal,
            scale,
        })
    }

    /// Keys visible to query rows `i0..i1` (exclusive end), and to row `i`.
    fn keys_for_block(&self, i1: usize) -> usize {
        if self.causal {
            (i1 + self.tk - self.tq).min(self.tk)
        } else {
            self.tk
        }
    }
    fn keys_for_row(&self, i: usize) -> usize {
        if self.causal {
            i + 1 + self.tk - self.tq
        } else {
            self.tk
        }
    }
}

thread_local! {
    static SCRATCH: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// `dst (m×n) = [dst +] beta · lhs (m×k) · rhs (k×n)`, single-threaded (callers parallelise).
#[allow(clippy::too_many_arguments)]
unsafe fn mm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    acc: bool,
    lhs: *const f32,
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: *const f32,
    rhs_rs: usize,
    rhs_cs: usize,
    beta: f32,
) {
    if m == 0 || n == 0 {
        return;
    }
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        acc,
        lhs,
        lhs_cs as isize,
        lhs_rs as isize,
        rhs,
        rhs_cs as isize,
        rhs_rs as isize,
        1.0,
        beta,
        false,
        false,
        false,
        Parallelism::None,
    )
}

/// Masked softmax of the rows of `s` (row stride `rs`), rows `i0..`, `nk` computed columns.
fn softmax_rows(s: &mut [f32], rs: usize, i0: usize, rows: usize, nk: usize, g: &Geom) {
    for r in 0..rows {
        let valid = g.keys_for_row(i0 + r).min(nk);
        let row = &mut s[r * rs..r * rs + nk];
        let mx = row[..valid].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for v in row[..valid].iter_mut() {
            *v = (*v - mx).exp();
            sum += *v;
        }
        let inv = 1.0 / sum;
        for v in row[..valid].iter_mut() {
            *v *= inv;
        }
        row[valid..].fill(0.0);
    }
}

fn attention_fwd(q: &[f32], k: &[f32], v: &[f32], g: Geom) -> Vec<f32> {
    let (d, hq, hkv) = (g.d, g.hq, g.hkv);
    let rep = hq / hkv;
    let mut out = alloc(g.b * g.tq * hq * d);
    let out_p = SyncPtr(out.as_mut_ptr());
    let (qp, kp, vp) = (SyncConstPtr(q.as_ptr()), SyncConstPtr(k.as_ptr()), SyncConstPtr(v.as_ptr()));
    let task = |idx: usize| {
        let (out_p, qp, kp, vp) = (out_p, qp, kp, vp);
        let (bi, kh) = (idx / hkv, idx % hkv);
        SCRATCH.with(|sc| {
            let mut sc = sc.borrow_mut();
            let need = Q_BLOCK.min(g.tq) * g.tk;
            if sc.0.len() < need {
                sc.0.resize(need, 0.0);
            }
            let s = &mut sc.0;
            for h in kh * rep..(kh + 1) * rep {
                unsafe {
                    let qb = qp.0.add(bi * g.q_bs + h * d);
                    let kb = kp.0.add(bi * g.k_bs + kh * d);
                    let vb = vp.0.add(bi * g.v_bs + kh * d);
                    let ob = out_p.0.add(bi * g.tq * hq * d + h * d);
                    let mut i0 = 0;
                    while i0 < g.tq {
                        let rows = Q_BLOCK.min(g.tq - i0);
                        let nk = g.keys_for_block(i0 + rows);
                        let sp = s.as_mut_ptr();
                        mm(
                            rows,
                            nk,
                            d,
                            sp,
                            g.tk,
                            false,
                            qb.add(i0 * hq * d),
                            hq * d,
                            1,
                            kb,
                            1,
                            hkv * d,
                            g.scale,
                        );
                        softmax_rows(s, g.tk, i0, rows, nk, &g);
                        mm(
                            rows,
                            d,
                            nk,
                            ob.add(i0 * hq * d),
                            hq * d,
                            false,
                            s.as_ptr(),
                            g.tk,
                            1,
                            vb,
                            hkv * d,
                            1,
                            1.0,
                        );
                        i0 += rows;
                    }
                }
            }
        });
    };
    let work = g.b * g.tq * g.tk * hq * d;
    if work >= PAR_MIN * 8 && g.b * hkv > 1 {
        (0..g.b * hkv).into_par_iter().for_each(task);
    } else {
        (0..g.b * hkv).for_each(task);
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn attention_bwd(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    o: &[f32],
    go: &[f32],
    g: Geom,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (d, hq, hkv) = (g.d, g.hq, g.hkv);
    let rep = hq / hkv;
    let mut dq = alloc(g.b * g.tq * hq * d);
    let mut dk = alloc(g.b * g.tk * hkv * d);
    let mut dv = alloc(g.b * g.tk * hkv * d);
    let (dqp, dkp, dvp) = (SyncPtr(dq.as_mut_ptr()), SyncPtr(dk.as_mut_ptr()), SyncPtr(dv.as_mut_ptr()));
    let (qp, kp, vp) = (SyncConstPtr(q.as_ptr()), SyncConstPtr(k.as_ptr()), SyncConstPtr(v.as_ptr()));
    let (op, gop) = (SyncConstPtr(o.as_ptr()), SyncConstPtr(go.as_ptr()));
    let task = |idx: usize| {
        let (dqp, dkp, dvp, qp, kp, vp, op, gop) = (dqp, dkp, dvp, qp, kp, vp, op, gop);
        let (bi, kh) = (idx / hkv, idx % hkv);
        SCRATCH.with(|sc| {
            let mut sc = sc.borrow_mut();
            let need = Q_BLOCK.min(g.tq) * g.tk;
            if sc.0.len() < need {
                sc.0.resize(need, 0.0);
            }
            if sc.1.len() < need {
                sc.1.resize(need, 0.0);
            }
            let (p, dp) = &mut *sc;
            let mut di = vec![0f32; Q_BLOCK];
            for h in kh * rep..(kh + 1) * rep {
                unsafe {
                    let qb = qp.0.add(bi * g.q_bs + h * d);
                    let kb = kp.0.add(bi * g.k_bs + kh * d);
                    let vb = vp.0.add(bi * g.v_bs + kh * d);
                    let row_q = bi * g.tq * hq * d + h * d;
                    let ob = op.0.add(row_q);
                    let gob = gop.0.add(row_q);
                    let dqb = dqp.0.add(row_q);
                    let dkb = dkp.0.add(bi * g.tk * hkv * d + kh * d);
                    let dvb = dvp.0.add(bi * g.tk * hkv * d + kh * d);
                    let mut i0 = 0;
                    while i0 < g.tq {
                        let rows = Q_BLOCK.min(g.tq - i0);
                        let nk = g.keys_for_block(i0 + rows);
                        let qi = qb.add(i0 * hq * d);
                        let goi = gob.add(i0 * hq * d);
                        mm(rows, nk, d, p.as_mut_ptr(), g.tk, false, qi, hq * d, 1, kb, 1, hkv * d, g.scale);
                        softmax_rows(p, g.tk, i0, rows, nk, &g);
                        mm(rows, nk, d, dp.as_mut_ptr(), g.tk, false, goi, hq * d, 1, vb, 1, hkv * d, 1.0);
                        for r in 0..rows {
                            let orow = std::slice::from_raw_parts(ob.add((i0 + r) * hq * d), d);
                            let grow = std::slice::from_raw_parts(goi.add(r * hq * d), d);
                            di[r] = orow.iter().zip(grow).map(|(a, b)| a * b).sum();
                        }
                        for r in 0..rows {
                            let pr = &p[r * g.tk..r * g.tk + nk];
                            let dr = &mut dp[r * g.tk..r * g.tk + nk];
                            for (x, &pv) in dr.iter_mut().zip(pr) {
                                *x = pv * (*x - di[r]) * g.scale;
                            }
                        }
                        // dQ = dS K, dK += dSᵀ Q, dV += Pᵀ dO
                        mm(
                            rows,
                            d,
                            nk,
                            dqb.add(i0 * hq * d),
                            hq * d,
                            false,
                            dp.as_ptr(),
                            g.tk,
                            1,
                            kb,
                            hkv * d,
                            1,
                            1.0,
                        );
                        mm(nk, d, rows, dkb, hkv * d, true, dp.as_ptr(), 1, g.tk, qi, hq * d, 1, 1.0);
                        mm(nk, d, rows, dvb, hkv * d, true, p.as_ptr(), 1, g.tk, goi, hq * d, 1, 1.0);
                        i0 += rows;
                    }
                }
            }
        });
    };
    if g.b * hkv > 1 {
        (0..g.b * hkv).into_par_iter().for_each(task);
    } else {
        (0..g.b * hkv).for_each(task);
    }
    (dq, dk, dv)
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "lcdrive-attention"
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
        let g = Geom::new(l1, l2, l3, self.causal, self.scale)?;
        let out = attention_fwd(
            f32_slice(s1, l1, "attention q")?,
            f32_slice(s2, l2, "attention k")?,
            f32_slice(s3, l3, "attention v")?,
            g,
        );
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
        let g = Geom::new(q.layout(), k.layout(), v.layout(), self.causal, self.scale)?;
        let (dq, dk, dv) = with_data(&q, |qd| {
            with_data(&k, |kd| {
                with_data(&v, |vd| {
                    with_data(res, |od| with_data(grad, |gd| Ok(attention_bwd(qd, kd, vd, od, gd, g))))
                })
            })
        })?;
        Ok((
            Some(cpu_tensor(dq, q.shape())?),
            Some(cpu_tensor(dk, k.shape())?),
            Some(cpu_tensor(dv, v.shape())?),
        ))
    }
}

/// Scaled dot-product attention, `q: (B, Tq, Hq, D)`, `k, v: (B, Tk, Hkv, D)` with `Hq` a multiple
/// of `Hkv` (grouped-query attention). With `causal`, query `i` sees keys `0 ..= i + Tk − Tq`
/// (a cached prefix plus the causal part). Returns `(B, Tq, Hq, D)`. No mask tensor is built.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool, scale: f64) -> Result<Tensor> {
    if fused(q) && fused(k) && fused(v) {
        let q = q.contiguous()?;
        let prep = |t: &Tensor| -> Result<Tensor> {
            let s = t.stride();
            let (_, _, h, d) = t.dims4()?;
            if s[3] == 1 && s[2] == d && s[1] == h * d {
                Ok(t.clone())
            } else {
                t.contiguous()
            }
        };
        q.apply_op3(&prep(k)?, &prep(v)?, Attention { causal, scale: scale as f32 })
    } else {
        attention_reference(q, k, v, causal, scale)
    }
}

pub fn attention_reference(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool, scale: f64) -> Result<Tensor> {
    let (b, tq, hq, d) = q.dims4()?;
    let (_, tk, hkv, _) = k.dims4()?;
    let rep = hq / hkv;
    let expand = |t: &Tensor| -> Result<Tensor> {
        // (B, Tk, Hkv, D) -> (B, Hq, Tk, D), each kv head serving `rep` query heads.
        let t = t.transpose(1, 2)?;
        let t = t.unsqueeze(2)?.broadcast_as((b, hkv, rep, tk, d))?;
        t.reshape((b, hq, tk, d))
    };
    let qh = q.transpose(1, 2)?.contiguous()?;
    let kh = expand(k)?.contiguous()?;
    let vh = expand(v)?.contiguous()?;
    let mut s = (qh.matmul(&kh.t()?)? * scale)?;
    if causal {
        let off = tk - tq;
        let mask: Vec<f32> = (0..tq)
            .flat_map(|i| (0..tk).map(move |j| if j <= i + off { 0.0 } else { f32::NEG_INFINITY }))
            .collect();
        let mask = Tensor::from_vec(mask, (tq, tk), q.device())?.to_dtype(s.dtype())?;
        s = s.broadcast_add(&mask)?;
    }
    let p = candle_nn::ops::softmax(&s, D::Minus1)?;
    p.matmul(&vh)?.transpose(1, 2)?.contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        use rand::Rng;
        let mut r = crate::rng::rng_for(seed, "ops-test", 0);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// Compare the fused op and its reference in value and in the gradient of a random
    /// projection of the output w.r.t. every input.
    fn check(inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Tensor, r: impl Fn(&[Tensor]) -> Tensor) {
        let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let yf = f(&ts);
        let yr = r(&ts);
        assert!(max_diff(&yf, &yr) < 1e-5, "forward differs by {}", max_diff(&yf, &yr));
        let proj = randn(yf.dims(), 99);
        let gf = (yf * &proj).unwrap().sum_all().unwrap().backward().unwrap();
        let gr = (yr * &proj).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, t) in ts.iter().enumerate() {
            let a = gf.get(t).expect("fused op gives a gradient");
            let b = gr.get(t).expect("reference gives a gradient");
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(scale > 0.0, "input {i}: zero reference gradient");
            assert!(max_diff(a, b) < 1e-4 * scale.max(1.0), "input {i}: grad differs by {}", max_diff(a, b));
        }
    }

    #[test]
    fn rms_norm_matches_reference() {
        let x = randn(&[3, 5, 16], 1);
        let w = (randn(&[16], 2) + 1.0).unwrap();
        check(
            &[x, w],
            |t| rms_norm(&t[0], &t[1], 1e-6).unwrap(),
            |t| rms_norm_reference(&t[0], &t[1], 1e-6).unwrap(),
        );
    }

    #[test]
    fn layer_norm_matches_reference() {
        let x = randn(&[4, 7, 24], 3);
        let w = (randn(&[24], 4) + 1.0).unwrap();
        let b = randn(&[24], 5);
        check(
            &[x, w, b],
            |t| layer_norm(&t[0], &t[1], &t[2], 1e-6).unwrap(),
            |t| layer_norm_reference(&t[0], &t[1], &t[2], 1e-6).unwrap(),
        );
    }

    #[test]
    fn rope_matches_reference() {
        let x = randn(&[2, 6, 3, 8], 6);
        let ang = randn(&[6, 4], 7);
        let (c, s) = (ang.cos().unwrap(), ang.sin().unwrap());
        let (c2, s2) = (c.clone(), s.clone());
        check(&[x], move |t| rope(&t[0], &c, &s).unwrap(), move |t| rope_reference(&t[0], &c2, &s2).unwrap());
    }

    #[test]
    fn gelu_matches_candle_erf_gelu() {
        let x = (randn(&[6, 50], 12) * 4.0).unwrap();
        check(&[x], |t| gelu(&t[0]).unwrap(), |t| t[0].gelu_erf().unwrap());
    }

    #[test]
    fn silu_mul_matches_reference() {
        let g = (randn(&[5, 40], 8) * 3.0).unwrap();
        let u = randn(&[5, 40], 9);
        check(&[g, u], |t| silu_mul(&t[0], &t[1]).unwrap(), |t| silu_mul_reference(&t[0], &t[1]).unwrap());
    }

    #[test]
    fn attention_matches_reference_causal_gqa_and_blocks() {
        // Tq > Q_BLOCK exercises the causal block split; 4 q heads over 2 kv heads.
        for &(tq, tk, causal) in &[(70usize, 70usize, true), (3, 9, true), (5, 11, false), (1, 6, true)] {
            let q = randn(&[2, tq, 4, 8], 10 + tq as u64);
            let k = randn(&[2, tk, 2, 8], 20 + tk as u64);
            let v = randn(&[2, tk, 2, 8], 30);
            check(
                &[q, k, v],
                |t| attention(&t[0], &t[1], &t[2], causal, 0.3).unwrap(),
                |t| attention_reference(&t[0], &t[1], &t[2], causal, 0.3).unwrap(),
            );
        }
    }

    #[test]
    fn attention_reads_strided_cache_views() {
        let q = randn(&[2, 2, 4, 8], 40);
        let buf = randn(&[2, 10, 2, 8], 41);
        let k = buf.narrow(1, 0, 7).unwrap();
        let v = (buf.narrow(1, 0, 7).unwrap() * 0.5).unwrap();
        let a = attention(&q, &k, &v, true, 0.35).unwrap();
        let b = attention_reference(&q, &k.contiguous().unwrap(), &v, true, 0.35).unwrap();
        assert!(max_diff(&a, &b) < 1e-5);
    }
}
