//! Differentiable fused ops: RMSNorm, LayerNorm, RoPE, SwiGLU and (masked) attention, plus the
//! one-node ops of the decoder's training path (linear, packed q/k/v attention, whole SwiGLU
//! MLP, cross-entropy): candle's backward allocates and adds a gradient buffer for every edge
//! of the graph, so fewer, larger nodes train faster.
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

/// An output buffer that the caller overwrites in full before anything reads it: left
/// unwritten (as candle's own kernels do), since a memset of every buffer costs a pass over it.
#[allow(clippy::uninit_vec)]
fn alloc(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: f32 has no invalid bit patterns, and every caller writes all `n` values first.
    unsafe { v.set_len(n) };
    v
}

/// Keep freed memory in the process instead of returning it to the kernel: a training step
/// frees and reallocates hundreds of MB of activations and gradients, and glibc's defaults
/// (large blocks via `mmap`, heap trimmed on free) made each reuse a fresh page fault — 7× the
/// page faults and ~10 % of a decoder step. Call once at start-up (the CLI and benches do).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        // The largest mmap threshold glibc accepts (32 MiB on 64-bit); never trim the heap.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

// ---------------------------------------------------------------------------------------------
// Vectorised exp for softmax and SiLU. glibc's `expf` is scalar and was ~10 % of a training
// step; this is Cephes' expf (relative error < 2e-7 on its clamped range), written so that
// LLVM vectorises the loops, compiled for AVX-512 / AVX2 when the CPU has them.

#[inline(always)]
fn exp_cephes(x: f32) -> f32 {
    // Below −87 the result (< 2e-38) is flushed to exp(−87): callers only add or scale it.
    let x = x.clamp(-87.0, 88.0);
    let fx = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let x = x - fx * 0.693_359_4 + fx * 2.121_944_4e-4;
    let z = x * x;
    let y = ((((1.987_569_1e-4 * x + 1.398_199_9e-3) * x + 8.333_452e-3) * x + 4.166_579_6e-2) * x
        + 1.666_666_5e-1)
        * x
        + 5.000_000_1e-1;
    let y = y * z + x + 1.0;
    // SAFETY: the clamp keeps fx + 127 in 2..=254 (an `as` cast would not vectorise).
    let e: i32 = unsafe { (fx + 127.0).to_int_unchecked() };
    y * f32::from_bits((e as u32) << 23)
}

#[inline(always)]
fn sigmoid_fast(x: f32) -> f32 {
    1.0 / (1.0 + exp_cephes(-x))
}

/// Defines `$name` running `$body` compiled for AVX-512, AVX2+FMA or the baseline, picked once
/// per call from the CPU's features.
macro_rules! simd_fn {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),*) $(-> $r:ty)? $body:block) => {
        $(#[$m])*
        fn $name($($a: $t),*) $(-> $r)? {
            #[inline(always)]
            fn imp($($a: $t),*) $(-> $r)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn v4($($a: $t),*) $(-> $r)? { imp($($a),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($a: $t),*) $(-> $r)? { imp($($a),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    return unsafe { v4($($a),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    return unsafe { v3($($a),*) };
                }
            }
            imp($($a),*)
        }
    };
}

simd_fn! {
    /// In-place softmax of a row.
    fn softmax_inplace(row: &mut [f32]) {
        const L: usize = 16;
        let mut mx = [f32::NEG_INFINITY; L];
        let chunks = row.chunks_exact(L);
        let rem = chunks.remainder();
        for c in chunks {
            for j in 0..L {
                mx[j] = if c[j] > mx[j] { c[j] } else { mx[j] };
            }
        }
        let mx = mx.iter().chain(rem).copied().fold(f32::NEG_INFINITY, f32::max);
        let mut acc = [0f32; L];
        let mut chunks = row.chunks_exact_mut(L);
        for c in &mut chunks {
            for j in 0..L {
                c[j] = exp_cephes(c[j] - mx);
                acc[j] += c[j];
            }
        }
        let mut sum = acc.iter().sum::<f32>();
        for v in chunks.into_remainder() {
            *v = exp_cephes(*v - mx);
            sum += *v;
        }
        let inv = 1.0 / sum;
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

simd_fn! {
    /// `o = silu(g) · u`.
    fn silu_mul_row(g: &[f32], u: &[f32], o: &mut [f32]) {
        for ((o, &g), &u) in o.iter_mut().zip(g).zip(u) {
            *o = g * sigmoid_fast(g) * u;
        }
    }
}

simd_fn! {
    /// Backward of [`silu_mul_row`] for the output gradient `gr`.
    fn silu_mul_bwd_row(g: &[f32], u: &[f32], gr: &[f32], dg: &mut [f32], du: &mut [f32]) {
        let n = g.len().min(u.len()).min(gr.len()).min(dg.len()).min(du.len());
        for j in 0..n {
            let s = sigmoid_fast(g[j]);
            du[j] = gr[j] * g[j] * s;
            dg[j] = gr[j] * u[j] * s * (1.0 + g[j] * (1.0 - s));
        }
    }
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
        rows_map(&mut out, d, |i, o| silu_mul_row(&g[i * d..(i + 1) * d], &u[i * d..(i + 1) * d], o));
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
                    const CH: usize = 4096;
                    let body = |(c, (a, b)): (usize, (&mut [f32], &mut [f32]))| {
                        let r = c * CH..(c * CH + a.len());
                        silu_mul_bwd_row(&gt[r.clone()], &u[r.clone()], &gr[r], a, b);
                    };
                    if n >= PAR_MIN {
                        dg.par_chunks_mut(CH).zip(du.par_chunks_mut(CH)).enumerate().for_each(body);
                    } else {
                        dg.chunks_mut(CH).zip(du.chunks_mut(CH)).enumerate().for_each(body);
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
// Linear: y = x Wᵀ as one graph node

/// gemm's thread split for a whole-tensor product (the callers of [`mm`] parallelise themselves).
fn gemm_par(m: usize, n: usize, k: usize) -> Parallelism {
    let threads = rayon::current_num_threads();
    if threads > 1 && m * n * k >= PAR_MIN * 64 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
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
                y.as_mut_ptr(),
                n_out,
                false,
                x.as_ptr(),
                n_in,
                1,
                w.as_ptr(),
                1,
                n_in,
            )
        };
        let mut out = dims.to_vec();
        *out.last_mut().expect("rank ≥ 1") = n_out;
        Ok((CpuStorage::F32(y), Shape::from(out)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n_out, n_in) = w.dims2()?;
        let rows = x.elem_count() / n_in;
        let (dx, dw) = with_data(x, |x| {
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
                            dx.as_mut_ptr(),
                            n_in,
                            false,
                            g.as_ptr(),
                            n_out,
                            1,
                            w.as_ptr(),
                            n_in,
                            1,
                        );
                        gemm_into(
                            n_out,
                            n_in,
                            rows,
                            dw.as_mut_ptr(),
                            n_in,
                            false,
                            g.as_ptr(),
                            1,
                            n_out,
                            x.as_ptr(),
                            n_in,
                            1,
                        );
                    }
                    Ok((dx, dw))
                })
            })
        })?;
        Ok((Some(cpu_tensor(dx, x.shape())?), Some(cpu_tensor(dw, w.shape())?)))
    }
}

/// `dst (m×n) = [dst +] lhs (m×k) · rhs (k×n)` with gemm's own threading.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_into(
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
) {
    gemm_raw(m, n, k, dst, dst_rs, acc, lhs, lhs_rs, lhs_cs, rhs, rhs_rs, rhs_cs, 1.0, gemm_par(m, n, k))
}

/// `dst (m×n) = [dst +] beta · lhs (m×k) · rhs (k×n)` (strided, row-major `dst`) through gemm.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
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
    par: Parallelism,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // An empty product: the (unzeroed) output rows are zero.
        if !acc {
            for i in 0..m {
                std::slice::from_raw_parts_mut(dst.add(i * dst_rs), n).fill(0.0);
            }
        }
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
        par,
    )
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

pub fn linear_reference(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let n_in = dims[dims.len() - 1];
    let y = x.reshape((x.elem_count() / n_in, n_in))?.matmul(&w.t()?)?;
    let mut out = dims;
    *out.last_mut().expect("rank ≥ 1") = w.dim(0)?;
    y.reshape(out)
}

// ---------------------------------------------------------------------------------------------
// The whole SwiGLU MLP as one node: `down(silu(x Wgᵀ) · x Wuᵀ)` with `[gate | up]` stacked.
// Its two intermediates (12 and 25 MB per layer at the training batch) stay inside the
// op for backward, instead of being graph tensors whose gradients candle would each
// accumulate into fresh zero-filled buffers.

struct SwiGluMlp {
    /// `(x [Wg | Wu]ᵀ, silu(gate) · up)` of the forward pass, read by backward.
    saved: std::sync::Mutex<Option<(Vec<f32>, Vec<f32>)>>,
}

impl SwiGluMlp {
    fn dims(lx: &Layout, lgu: &Layout, ld: &Layout) -> Result<(usize, usize, usize)> {
        let (i2, d) = lgu.shape().dims2()?;
        let (d2, i) = ld.shape().dims2()?;
        if lx.shape().dims().last() != Some(&d) || d2 != d || i2 != 2 * i {
            bail!(
                "swiglu_mlp: x {:?}, gate_up {:?}, down {:?} do not match",
                lx.shape(),
                lgu.shape(),
                ld.shape()
            );
        }
        Ok((lx.shape().elem_count() / d.max(1), d, i))
    }

    fn hidden(x: &[f32], wgu: &[f32], rows: usize, d: usize, i: usize) -> (Vec<f32>, Vec<f32>) {
        let mut gu = alloc(rows * 2 * i);
        unsafe {
            gemm_into(rows, 2 * i, d, gu.as_mut_ptr(), 2 * i, false, x.as_ptr(), d, 1, wgu.as_ptr(), 1, d)
        };
        let mut h = alloc(rows * i);
        rows_map(&mut h, i.max(1), |r, o| {
            let (g, u) = gu[r * 2 * i..(r + 1) * 2 * i].split_at(i);
            silu_mul_row(g, u, o);
        });
        (gu, h)
    }
}

impl CustomOp3 for SwiGluMlp {
    fn name(&self) -> &'static str {
        "lcdrive-swiglu-mlp"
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
        let (rows, d, i) = Self::dims(l1, l2, l3)?;
        let x = contiguous_f32(s1, l1, "swiglu_mlp x")?;
        let wgu = contiguous_f32(s2, l2, "swiglu_mlp gate_up")?;
        let wd = contiguous_f32(s3, l3, "swiglu_mlp down")?;
        let (gu, h) = Self::hidden(x, wgu, rows, d, i);
        let mut y = alloc(rows * d);
        unsafe { gemm_into(rows, d, i, y.as_mut_ptr(), d, false, h.as_ptr(), i, 1, wd.as_ptr(), 1, i) };
        *self.saved.lock().expect("swiglu_mlp state") = Some((gu, h));
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wgu: &Tensor,
        wd: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, d, i) = Self::dims(x.layout(), wgu.layout(), wd.layout())?;
        let (dx, dwgu, dwd) = with_data(x, |x| {
            with_data(wgu, |wgu| {
                with_data(wd, |wd| {
                    with_data(g, |g| {
                        let mut saved = self.saved.lock().expect("swiglu_mlp state");
                        let (gu, h) = saved.get_or_insert_with(|| Self::hidden(x, wgu, rows, d, i));
                        let mut dwd = alloc(d * i);
                        let mut dh = alloc(rows * i);
                        let mut dgu = alloc(rows * 2 * i);
                        let mut dwgu = alloc(2 * i * d);
                        let mut dx = alloc(rows * d);
                        unsafe {
                            // dWd = gᵀ h, dh = g Wd
                            gemm_into(
                                d,
                                i,
                                rows,
                                dwd.as_mut_ptr(),
                                i,
                                false,
                                g.as_ptr(),
                                1,
                                d,
                                h.as_ptr(),
                                i,
                                1,
                            );
                            gemm_into(
                                rows,
                                i,
                                d,
                                dh.as_mut_ptr(),
                                i,
                                false,
                                g.as_ptr(),
                                d,
                                1,
                                wd.as_ptr(),
                                i,
                                1,
                            );
                        }
                        rows_map(&mut dgu, (2 * i).max(1), |r, o| {
                            let (gt, up) = gu[r * 2 * i..(r + 1) * 2 * i].split_at(i);
                            let (dg, du) = o.split_at_mut(i);
                            silu_mul_bwd_row(gt, up, &dh[r * i..(r + 1) * i], dg, du);
                        });
                        drop(dh);
                        unsafe {
                            // d[Wg | Wu] = dguᵀ x, dx = dgu [Wg | Wu]
                            gemm_into(
                                2 * i,
                                d,
                                rows,
                                dwgu.as_mut_ptr(),
                                d,
                                false,
                                dgu.as_ptr(),
                                1,
                                2 * i,
                                x.as_ptr(),
                                d,
                                1,
                            );
                            gemm_into(
                                rows,
                                d,
                                2 * i,
                                dx.as_mut_ptr(),
                                d,
                                false,
                                dgu.as_ptr(),
                                2 * i,
                                1,
                                wgu.as_ptr(),
                                d,
                                1,
                            );
                        }
                        Ok((dx, dwgu, dwd))
                    })
                })
            })
        })?;
        Ok((
            Some(cpu_tensor(dx, x.shape())?),
            Some(cpu_tensor(dwgu, wgu.shape())?),
            Some(cpu_tensor(dwd, wd.shape())?),
        ))
    }
}

/// The SwiGLU MLP `down(silu(gate(x)) · up(x))` for `gate_up = [Wg | Wu]` stacked along the
/// outputs (`(2I, D)`) and `down: (D, I)`, as one graph node.
pub fn swiglu_mlp(x: &Tensor, gate_up: &Tensor, down: &Tensor) -> Result<Tensor> {
    if fused(x) && fused(gate_up) && fused(down) {
        let op = SwiGluMlp { saved: std::sync::Mutex::new(None) };
        x.contiguous()?.apply_op3(&gate_up.contiguous()?, &down.contiguous()?, op)
    } else {
        swiglu_mlp_reference(x, gate_up, down)
    }
}

pub fn swiglu_mlp_reference(x: &Tensor, gate_up: &Tensor, down: &Tensor) -> Result<Tensor> {
    let gu = linear_reference(x, gate_up)?;
    let i = gu.dim(D::Minus1)? / 2;
    linear_reference(&silu_mul_reference(&gu.narrow(D::Minus1, 0, i)?, &gu.narrow(D::Minus1, i, i)?)?, down)
}

// ---------------------------------------------------------------------------------------------
// Cross-entropy as one node (candle's log_softmax + gather + mean is ~8 nodes over the logits)

struct CrossEntropy;

fn targets_u32(s: &CpuStorage, l: &Layout) -> Result<Vec<u32>> {
    if !l.is_contiguous() {
        bail!("cross_entropy: expected contiguous targets");
    }
    let r = l.start_offset()..l.start_offset() + l.shape().elem_count();
    Ok(match s {
        CpuStorage::U32(v) => v[r].to_vec(),
        CpuStorage::U8(v) => v[r].iter().map(|&t| t as u32).collect(),
        CpuStorage::I64(v) => v[r].iter().map(|&t| t.max(0) as u32).collect(),
        _ => bail!("cross_entropy: targets must be u32, u8 or i64"),
    })
}

simd_fn! {
    /// `log Σ exp(row)`.
    fn logsumexp(row: &[f32]) -> f32 {
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        const L: usize = 16;
        let mut acc = [0f32; L];
        let chunks = row.chunks_exact(L);
        let rem = chunks.remainder();
        for c in chunks {
            for j in 0..L {
                acc[j] += exp_cephes(c[j] - mx);
            }
        }
        let sum = acc.iter().sum::<f32>() + rem.iter().map(|&v| exp_cephes(v - mx)).sum::<f32>();
        mx + sum.ln()
    }
}

impl CustomOp2 for CrossEntropy {
    fn name(&self) -> &'static str {
        "lcdrive-cross-entropy"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, v) = l1.shape().dims2()?;
        let x = contiguous_f32(s1, l1, "cross_entropy logits")?;
        let t = targets_u32(s2, l2)?;
        if t.len() != n {
            bail!("cross_entropy: {} targets for {n} rows", t.len());
        }
        if let Some(&bad) = t.iter().find(|&&t| t as usize >= v) {
            bail!("cross_entropy: target {bad} outside the {v} classes");
        }
        let nll: Vec<f32> = if n * v >= PAR_MIN {
            (0..n)
                .into_par_iter()
                .map(|i| logsumexp(&x[i * v..(i + 1) * v]) - x[i * v + t[i] as usize])
                .collect()
        } else {
            (0..n).map(|i| logsumexp(&x[i * v..(i + 1) * v]) - x[i * v + t[i] as usize]).collect()
        };
        // Summed in row order: the same value for any thread count.
        let mean = (nll.iter().map(|&l| l as f64).sum::<f64>() / n.max(1) as f64) as f32;
        Ok((CpuStorage::F32(vec![mean]), Shape::from(())))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        targets: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, v) = logits.dims2()?;
        let scale = g.to_dtype(DType::F32)?.to_scalar::<f32>()? / n.max(1) as f32;
        let t = targets.to_dtype(DType::U32)?.to_vec1::<u32>()?;
        let dx = with_data(logits, |x| {
            let mut dx = alloc(x.len());
            rows_map(&mut dx, v.max(1), |i, o| {
                o.copy_from_slice(&x[i * v..(i + 1) * v]);
                softmax_inplace(o);
                o[t[i] as usize] -= 1.0;
                for e in o.iter_mut() {
                    *e *= scale;
                }
            });
            Ok(dx)
        })?;
        Ok((Some(cpu_tensor(dx, logits.shape())?), None))
    }
}

/// Mean cross-entropy of `logits: (N, V)` against class ids `targets: (N,)`.
pub fn cross_entropy(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    if fused(logits) && targets.device().is_cpu() {
        logits.contiguous()?.apply_op2(&targets.contiguous()?, CrossEntropy)
    } else {
        cross_entropy_reference(logits, targets)
    }
}

pub fn cross_entropy_reference(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let lsm = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    lsm.gather(&targets.unsqueeze(1)?, 1)?.mean_all()?.neg()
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
    gemm_raw(m, n, k, dst, dst_rs, acc, lhs, lhs_rs, lhs_cs, rhs, rhs_rs, rhs_cs, beta, Parallelism::None)
}

/// Masked softmax of the rows of `s` (row stride `rs`), rows `i0..`, `nk` computed columns.
fn softmax_rows(s: &mut [f32], rs: usize, i0: usize, rows: usize, nk: usize, g: &Geom) {
    for r in 0..rows {
        let valid = g.keys_for_row(i0 + r).min(nk);
        let row = &mut s[r * rs..r * rs + nk];
        softmax_inplace(&mut row[..valid]);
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
    // Accumulated over query blocks.
    let mut dk = vec![0f32; g.b * g.tk * hkv * d];
    let mut dv = vec![0f32; g.b * g.tk * hkv * d];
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

// ---------------------------------------------------------------------------------------------
// Qwen3 self-attention over a packed `[q | k | v]` projection: q/k RMSNorm, RoPE, causal
// attention and the output projection in one graph node. The normalised, rotated q/k, v and
// the attention output stay inside the op for backward (no graph tensors, hence no gradient
// buffers, for them).

/// q, k, v (heads-last) and the attention output of a forward pass.
type AttnSaved = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);

struct QkvAttention {
    hq: usize,
    hkv: usize,
    eps: f32,
    scale: f32,
    /// `(T, D)` rows `[cos | sin]` of the positions (a constant: no gradient).
    rope_cs: Tensor,
    saved: std::sync::Mutex<Option<AttnSaved>>,
}

impl QkvAttention {
    /// `(rows, model width, packed width, geometry)`.
    fn geom(&self, l: &Layout, lw: &Layout, lo: &Layout) -> Result<(usize, usize, usize, Geom)> {
        let (b, t, w) = l.shape().dims3()?;
        let (hq, hkv) = (self.hq, self.hkv);
        if hkv == 0 || hq % hkv != 0 || w % (hq + 2 * hkv) != 0 {
            bail!("qkv_attention: width {w} does not split into {hq} q + 2 × {hkv} kv heads");
        }
        let d = w / (hq + 2 * hkv);
        if d % 2 != 0 {
            bail!("qkv_attention: head size {d} must be even (RoPE)");
        }
        let (dm, od) = lo.shape().dims2()?;
        if self.rope_cs.dims() != [t, d] || lw.shape().dims() != [2 * d] || od != hq * d {
            bail!(
                "qkv_attention: rope table {:?} (expected [{t}, {d}]), norm weights {:?} (expected [{}]), \
                 o_proj {:?} (expected [_, {}])",
                self.rope_cs.dims(),
                lw.shape(),
                2 * d,
                lo.shape(),
                hq * d
            );
        }
        let g = Geom {
            b,
            tq: t,
            tk: t,
            hq,
            hkv,
            d,
            q_bs: t * hq * d,
            k_bs: t * hkv * d,
            v_bs: t * hkv * d,
            causal: true,
            scale: self.scale,
        };
        Ok((b * t, dm, w, g))
    }

    /// Split packed rows into normalised + rotated q, k and plain v (heads-last layouts).
    fn unpack(&self, x: &[f32], nw: &[f32], tab: &[f32], g: &Geom) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (d, hq, hkv) = (g.d, g.hq, g.hkv);
        let w = (hq + 2 * hkv) * d;
        let mut q = alloc(g.b * g.tq * hq * d);
        let mut k = alloc(g.b * g.tq * hkv * d);
        let mut v = alloc(g.b * g.tq * hkv * d);
        let body = |(row, ((qr, kr), vr)): (usize, ((&mut [f32], &mut [f32]), &mut [f32]))| {
            let xr = &x[row * w..(row + 1) * w];
            let cs = &tab[(row % g.tq) * d..(row % g.tq + 1) * d];
            for (h, o) in qr.chunks_mut(d).enumerate() {
                norm_rope_row(&xr[h * d..(h + 1) * d], &nw[..d], cs, self.eps, o);
            }
            for (h, o) in kr.chunks_mut(d).enumerate() {
                norm_rope_row(&xr[(hq + h) * d..(hq + h + 1) * d], &nw[d..], cs, self.eps, o);
            }
            vr.copy_from_slice(&xr[(hq + hkv) * d..]);
        };
        let it = q.chunks_mut(hq * d).zip(k.chunks_mut(hkv * d)).zip(v.chunks_mut(hkv * d));
        if x.len() >= PAR_MIN {
            let it = q.par_chunks_mut(hq * d).zip(k.par_chunks_mut(hkv * d)).zip(v.par_chunks_mut(hkv * d));
            it.enumerate().for_each(body);
        } else {
            it.enumerate().for_each(body);
        }
        (q, k, v)
    }

    fn attend(&self, x: &[f32], nw: &[f32], g: Geom) -> Result<AttnSaved> {
        with_data(&self.rope_cs, |tab| {
            let (q, k, v) = self.unpack(x, nw, tab, &g);
            let a = attention_fwd(&q, &k, &v, g);
            Ok((q, k, v, a))
        })
    }
}

/// `o = rope(rms_norm(x) · w)` for one head row; `cs = [cos | sin]` of its position.
fn norm_rope_row(x: &[f32], w: &[f32], cs: &[f32], eps: f32, o: &mut [f32]) {
    let d = x.len();
    let half = d / 2;
    let r = 1.0 / (x.iter().map(|v| v * v).sum::<f32>() / d as f32 + eps).sqrt();
    let (c, s) = cs.split_at(half);
    for i in 0..half {
        let x1 = x[i] * r * w[i];
        let x2 = x[i + half] * r * w[i + half];
        o[i] = x1 * c[i] - x2 * s[i];
        o[i + half] = x2 * c[i] + x1 * s[i];
    }
}

/// Backward of [`norm_rope_row`]: `dx` written, `dw` accumulated.
fn norm_rope_row_bwd(x: &[f32], w: &[f32], cs: &[f32], eps: f32, g: &[f32], dx: &mut [f32], dw: &mut [f32]) {
    let d = x.len();
    let half = d / 2;
    let r = 1.0 / (x.iter().map(|v| v * v).sum::<f32>() / d as f32 + eps).sqrt();
    let (c, s) = cs.split_at(half);
    // Gradient w.r.t. the normalised row: the transposed rotation, kept in `dx` for now.
    for i in 0..half {
        let (g1, g2) = (g[i], g[i + half]);
        dx[i] = g1 * c[i] + g2 * s[i];
        dx[i + half] = g2 * c[i] - g1 * s[i];
    }
    let mut dot = 0f32;
    for j in 0..d {
        let xh = x[j] * r;
        dw[j] += dx[j] * xh;
        dot += dx[j] * w[j] * xh;
    }
    let mean = dot / d as f32;
    for j in 0..d {
        dx[j] = r * (dx[j] * w[j] - x[j] * r * mean);
    }
}

impl CustomOp3 for QkvAttention {
    fn name(&self) -> &'static str {
        "lcdrive-qkv-attention"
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
        let (rows, dm, _, g) = self.geom(l1, l2, l3)?;
        let x = contiguous_f32(s1, l1, "qkv_attention qkv")?;
        let nw = contiguous_f32(s2, l2, "qkv_attention norm weights")?;
        let wo = contiguous_f32(s3, l3, "qkv_attention o_proj")?;
        let saved = self.attend(x, nw, g)?;
        let od = self.hq * g.d;
        let mut y = alloc(rows * dm);
        unsafe {
            gemm_into(rows, dm, od, y.as_mut_ptr(), dm, false, saved.3.as_ptr(), od, 1, wo.as_ptr(), 1, od)
        };
        *self.saved.lock().expect("qkv_attention state") = Some(saved);
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.tq, dm))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        nw: &Tensor,
        wo: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (x, nw, wo) = (x.contiguous()?, nw.contiguous()?, wo.contiguous()?);
        let (rows, dm, w, g) = self.geom(x.layout(), nw.layout(), wo.layout())?;
        let (d, hq, hkv) = (g.d, g.hq, g.hkv);
        let od = hq * d;
        let (dx, dnw, dwo) = with_data(&x, |xd| {
            with_data(&nw, |nwd| {
                with_data(&wo, |wod| {
                    with_data(grad, |gd| {
                        let mut saved = self.saved.lock().expect("qkv_attention state");
                        if saved.is_none() {
                            *saved = Some(self.attend(xd, nwd, g)?);
                        }
                        let (q, k, v, a) = saved.as_ref().expect("set above");
                        // dWo = gᵀ a, da = g Wo
                        let mut dwo = alloc(dm * od);
                        let mut da = alloc(rows * od);
                        unsafe {
                            gemm_into(
                                dm,
                                od,
                                rows,
                                dwo.as_mut_ptr(),
                                od,
                                false,
                                gd.as_ptr(),
                                1,
                                dm,
                                a.as_ptr(),
                                od,
                                1,
                            );
                            gemm_into(
                                rows,
                                od,
                                dm,
                                da.as_mut_ptr(),
                                od,
                                false,
                                gd.as_ptr(),
                                dm,
                                1,
                                wod.as_ptr(),
                                od,
                                1,
                            );
                        }
                        let (dq, dk, dv) = attention_bwd(q, k, v, a, &da, g);
                        drop(da);
                        let tab_t = self.rope_cs.clone();
                        let (dx, dnw) = with_data(&tab_t, |td| {
                            let mut dx = alloc(rows * w);
                            let chunk = rows.div_ceil(rayon::current_num_threads().max(1)).max(1);
                            let partial: Vec<Vec<f32>> = dx
                                .par_chunks_mut(chunk * w)
                                .enumerate()
                                .map(|(c, dxc)| {
                                    let mut dnw = vec![0f32; 2 * d];
                                    let (dwq, dwk) = dnw.split_at_mut(d);
                                    for (kk, dxr) in dxc.chunks_mut(w).enumerate() {
                                        let row = c * chunk + kk;
                                        let xr = &xd[row * w..(row + 1) * w];
                                        let cs = &td[(row % g.tq) * d..(row % g.tq + 1) * d];
                                        let (dxq, rest) = dxr.split_at_mut(hq * d);
                                        let (dxk, dxv) = rest.split_at_mut(hkv * d);
                                        let gq = &dq[row * hq * d..(row + 1) * hq * d];
                                        for (h, o) in dxq.chunks_mut(d).enumerate() {
                                            let xh = &xr[h * d..(h + 1) * d];
                                            norm_rope_row_bwd(
                                                xh,
                                                &nwd[..d],
                                                cs,
                                                self.eps,
                                                &gq[h * d..(h + 1) * d],
                                                o,
                                                dwq,
                                            );
                                        }
                                        let gk = &dk[row * hkv * d..(row + 1) * hkv * d];
                                        for (h, o) in dxk.chunks_mut(d).enumerate() {
                                            let xh = &xr[(hq + h) * d..(hq + h + 1) * d];
                                            norm_rope_row_bwd(
                                                xh,
                                                &nwd[d..],
                                                cs,
                                                self.eps,
                                                &gk[h * d..(h + 1) * d],
                                                o,
                                                dwk,
                                            );
                                        }
                                        dxv.copy_from_slice(&dv[row * hkv * d..(row + 1) * hkv * d]);
                                    }
                                    dnw
                                })
                                .collect();
                            let mut dnw = vec![0f32; 2 * d];
                            for p in partial {
                                for (a, b) in dnw.iter_mut().zip(p) {
                                    *a += b;
                                }
                            }
                            Ok((dx, dnw))
                        })?;
                        Ok((dx, dnw, dwo))
                    })
                })
            })
        })?;
        Ok((
            Some(cpu_tensor(dx, x.shape())?),
            Some(cpu_tensor(dnw, nw.shape())?),
            Some(cpu_tensor(dwo, wo.shape())?),
        ))
    }
}

/// Qwen3 causal self-attention on a packed projection `qkv: (B, T, (Hq + 2·Hkv)·D)` (q heads,
/// then k, then v): RMSNorm of each q / k head with `norm_w = [q_norm | k_norm]` (`2·D`), RoPE
/// with `rope_cs: (T, D)` rows `[cos | sin]` of the positions, scaled causal attention, then the
/// output projection `o_proj: (M, Hq·D)`. Returns `(B, T, M)`.
#[allow(clippy::too_many_arguments)]
pub fn qkv_attention(
    qkv: &Tensor,
    norm_w: &Tensor,
    rope_cs: &Tensor,
    o_proj: &Tensor,
    hq: usize,
    hkv: usize,
    eps: f64,
    scale: f64,
) -> Result<Tensor> {
    if fused(qkv) && fused(norm_w) && fused(rope_cs) && fused(o_proj) {
        let op = QkvAttention {
            hq,
            hkv,
            eps: eps as f32,
            scale: scale as f32,
            rope_cs: rope_cs.contiguous()?.detach(),
            saved: std::sync::Mutex::new(None),
        };
        qkv.contiguous()?.apply_op3(&norm_w.contiguous()?, &o_proj.contiguous()?, op)
    } else {
        qkv_attention_reference(qkv, norm_w, rope_cs, o_proj, hq, hkv, eps, scale)
    }
}

#[allow(clippy::too_many_arguments)]
pub fn qkv_attention_reference(
    qkv: &Tensor,
    norm_w: &Tensor,
    rope_cs: &Tensor,
    o_proj: &Tensor,
    hq: usize,
    hkv: usize,
    eps: f64,
    scale: f64,
) -> Result<Tensor> {
    let (b, t, w) = qkv.dims3()?;
    let d = w / (hq + 2 * hkv);
    let heads = |start: usize, n: usize| qkv.narrow(2, start * d, n * d)?.reshape((b, t, n, d));
    let (cos, sin) = (rope_cs.narrow(1, 0, d / 2)?, rope_cs.narrow(1, d / 2, d / 2)?);
    let q = rope_reference(&rms_norm_reference(&heads(0, hq)?, &norm_w.narrow(0, 0, d)?, eps)?, &cos, &sin)?;
    let k =
        rope_reference(&rms_norm_reference(&heads(hq, hkv)?, &norm_w.narrow(0, d, d)?, eps)?, &cos, &sin)?;
    let v = heads(hq + hkv, hkv)?;
    let a = attention_reference(&q, &k, &v, true, scale)?.reshape((b, t, hq * d))?;
    linear_reference(&a, o_proj)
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
    fn fast_exp_and_softmax_match_std() {
        let xs: Vec<f32> = (0..20001).map(|i| -86.0 + i as f32 * (174.0 / 20000.0)).collect();
        for &x in &xs {
            let (a, b) = (exp_cephes(x), x.exp());
            assert!(((a - b) / b).abs() < 5e-7, "exp({x}) = {a}, std {b}");
        }
        assert!(exp_cephes(-1e4) < 1e-37 && exp_cephes(f32::NEG_INFINITY) < 1e-37);
        // Lengths around the 16-lane split.
        for n in [1usize, 15, 16, 17, 70] {
            let mut row: Vec<f32> = (0..n).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
            let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let sum: f32 = row.iter().map(|v| (v - mx).exp()).sum();
            let want: Vec<f32> = row.iter().map(|v| (v - mx).exp() / sum).collect();
            softmax_inplace(&mut row);
            for (a, b) in row.iter().zip(&want) {
                assert!((a - b).abs() < 1e-6, "softmax over {n}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn cross_entropy_matches_reference() {
        let x = (randn(&[37, 70], 56) * 4.0).unwrap();
        let t = Tensor::from_vec((0..37u32).map(|i| (i * 13) % 70).collect::<Vec<_>>(), 37, &Device::Cpu)
            .unwrap();
        let t2 = t.clone();
        check(
            &[x],
            move |a| (cross_entropy(&a[0], &t).unwrap() * 3.0).unwrap(),
            move |a| (cross_entropy_reference(&a[0], &t2).unwrap() * 3.0).unwrap(),
        );
    }

    #[test]
    fn swiglu_mlp_matches_reference() {
        let x = randn(&[2, 5, 16], 57);
        let wgu = (randn(&[24, 16], 58) * 0.5).unwrap();
        let wd = (randn(&[16, 12], 59) * 0.5).unwrap();
        check(
            &[x, wgu, wd],
            |t| swiglu_mlp(&t[0], &t[1], &t[2]).unwrap(),
            |t| swiglu_mlp_reference(&t[0], &t[1], &t[2]).unwrap(),
        );
    }

    #[test]
    fn linear_matches_reference() {
        let x = randn(&[3, 5, 16], 50);
        let w = randn(&[7, 16], 51);
        check(&[x, w], |t| linear(&t[0], &t[1]).unwrap(), |t| linear_reference(&t[0], &t[1]).unwrap());
    }

    #[test]
    fn qkv_attention_matches_reference() {
        // T > Q_BLOCK (causal block split), 4 q heads over 2 kv heads of 8.
        let (t, hq, hkv, d) = (70usize, 4usize, 2usize, 8usize);
        let qkv = randn(&[2, t, (hq + 2 * hkv) * d], 53);
        let nw = (randn(&[2 * d], 54) + 1.0).unwrap();
        let ang = (randn(&[t, d / 2], 55) * 3.0).unwrap();
        let tab = Tensor::cat(&[ang.cos().unwrap(), ang.sin().unwrap()], 1).unwrap();
        let tab2 = tab.clone();
        let wo = (randn(&[12, hq * d], 60) * 0.5).unwrap();
        check(
            &[qkv, nw, wo],
            move |x| qkv_attention(&x[0], &x[1], &tab, &x[2], hq, hkv, 1e-6, 0.3).unwrap(),
            move |x| qkv_attention_reference(&x[0], &x[1], &tab2, &x[2], hq, hkv, 1e-6, 0.3).unwrap(),
        );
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
