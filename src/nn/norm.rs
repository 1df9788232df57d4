//! RMSNorm and LayerNorm over the last axis, fused forward and analytic backward.
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::kernel::*;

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

/// Normalised in f32 whatever the input's dtype (as HF's Qwen3RMSNorm), then cast back and
/// scaled by the weight in the input's dtype.
pub fn rms_norm_reference(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    let dt = x.dtype();
    let x = x.to_dtype(DType::F32)?;
    let r = (x.sqr()?.mean_keepdim(D::Minus1)? + eps)?.sqrt()?.recip()?;
    x.broadcast_mul(&r)?.to_dtype(dt)?.broadcast_mul(&w.to_dtype(dt)?)
}

// ---------------------------------------------------------------------------------------------
// LayerNorm (the ViT's and the LWM's)

struct LayerNorm {
    eps: f32,
    /// Each row's (mean, 1/σ) from the forward pass, read by backward.
    saved: std::sync::Mutex<Option<Vec<(f32, f32)>>>,
}

pub(super) fn ln_stats(xr: &[f32], eps: f32) -> (f32, f32) {
    let d = xr.len() as f32;
    let mean = xr.iter().sum::<f32>() / d;
    let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    (mean, 1.0 / (var + eps).sqrt())
}

/// [`ln_stats`] of `R` rows at once: each row's sums stay serial and in order (the same values),
/// but `R` independent chains keep the adder busy — one row's serial sum waits on each add's
/// latency (LayerNorm's forward was 6 % of a ViT training step's samples).
fn ln_stats_rows<const R: usize>(x: &[f32], d: usize, eps: f32, out: &mut [(f32, f32)]) {
    // `Sum for f32` folds from −0.0.
    let mut s = [-0.0f32; R];
    for j in 0..d {
        for r in 0..R {
            s[r] += x[r * d + j];
        }
    }
    let mean: [f32; R] = std::array::from_fn(|r| s[r] / d as f32);
    let mut v = [-0.0f32; R];
    for j in 0..d {
        for r in 0..R {
            let t = x[r * d + j] - mean[r];
            v[r] += t * t;
        }
    }
    for r in 0..R {
        out[r] = (mean[r], 1.0 / (v[r] / d as f32 + eps).sqrt());
    }
}

/// Every row's (mean, 1/σ) into `out`, as [`ln_stats`] gives them.
pub(super) fn ln_stats_into(x: &[f32], d: usize, eps: f32, out: &mut [(f32, f32)]) {
    const R: usize = 8;
    let full = out.len() / R * R;
    for (xb, ob) in x[..full * d].chunks_exact(R * d).zip(out[..full].chunks_exact_mut(R)) {
        ln_stats_rows::<R>(xb, d, eps, ob);
    }
    for (xr, o) in x[full * d..].chunks_exact(d).zip(&mut out[full..]) {
        *o = ln_stats(xr, eps);
    }
}

fn ln_all_stats(x: &[f32], d: usize, eps: f32) -> Vec<(f32, f32)> {
    let mut stats = vec![(0f32, 0f32); x.len() / d.max(1)];
    ln_stats_into(x, d, eps, &mut stats);
    stats
}

simd_fn! {
    /// One row of LayerNorm's backward: `dx` for the row, its `g · x̂` and `g` added to `dw`, `db`.
    /// The two row sums run in 8 lanes (a serial float sum does not vectorise).
    fn ln_bwd_row(xr: &[f32], gr: &[f32], w: &[f32], stats: (f32, f32), dxr: &mut [f32], dw: &mut [f32], db: &mut [f32]) {
        const L: usize = 8;
        let (mean, r) = stats;
        let d = xr.len();
        let (mut s1, mut s2) = ([0f32; L], [0f32; L]);
        let (xc, gc, wc) = (xr.chunks_exact(L), gr.chunks_exact(L), w.chunks_exact(L));
        let (xt, gt, wt) = (xc.remainder(), gc.remainder(), wc.remainder());
        for ((xs, gs), ws) in xc.zip(gc).zip(wc) {
            for l in 0..L {
                let gw = gs[l] * ws[l];
                s1[l] += gw;
                s2[l] += gw * ((xs[l] - mean) * r);
            }
        }
        let (mut t1, mut t2) = (s1.iter().sum::<f32>(), s2.iter().sum::<f32>());
        for ((&xv, &gv), &wv) in xt.iter().zip(gt).zip(wt) {
            let gw = gv * wv;
            t1 += gw;
            t2 += gw * ((xv - mean) * r);
        }
        let (m1, m2) = (t1 / d as f32, t2 / d as f32);
        let rows = dxr.iter_mut().zip(xr).zip(gr).zip(w).zip(dw.iter_mut()).zip(db.iter_mut());
        for (((((dx, &xv), &gv), &wv), dw), db) in rows {
            let xh = (xv - mean) * r;
            *dw += gv * xh;
            *db += gv;
            *dx = r * (gv * wv - m1 - xh * m2);
        }
    }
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
        let mut stats = vec![(0f32, 0f32); x.len() / d.max(1)];
        // Blocks of rows: the statistics of a block, then its outputs.
        const BLOCK: usize = 64;
        let block = |i0: usize, o: &mut [f32], st: &mut [(f32, f32)]| {
            let xb = &x[i0 * d..i0 * d + o.len()];
            ln_stats_into(xb, d, self.eps, st);
            for ((xr, o), &(mean, r)) in xb.chunks_exact(d).zip(o.chunks_exact_mut(d)).zip(st.iter()) {
                for j in 0..d {
                    o[j] = (xr[j] - mean) * r * w[j] + b[j];
                }
            }
        };
        if d > 0 && out.len() >= PAR_MIN {
            out.par_chunks_mut(BLOCK * d)
                .zip(stats.par_chunks_mut(BLOCK))
                .enumerate()
                .for_each(|(c, (o, st))| block(c * BLOCK, o, st));
        } else if d > 0 {
            out.chunks_mut(BLOCK * d)
                .zip(stats.chunks_mut(BLOCK))
                .enumerate()
                .for_each(|(c, (o, st))| block(c * BLOCK, o, st));
        }
        *self.saved.lock().expect("layer_norm state") = Some(stats);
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
                    let mut saved = self.saved.lock().expect("layer_norm state");
                    let stats = saved.get_or_insert_with(|| ln_all_stats(x, d, self.eps));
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
                                let (xr, gr) = (&x[i * d..(i + 1) * d], &g[i * d..(i + 1) * d]);
                                ln_bwd_row(xr, gr, w, stats[i], dxr, &mut dw, &mut db);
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
        x.contiguous()?.apply_op3(w, b, LayerNorm { eps: eps as f32, saved: std::sync::Mutex::new(None) })
    } else {
        layer_norm_reference(x, w, b, eps)
    }
}

/// Computed in f32 whatever the input's dtype (as autocast runs LayerNorm), then cast back.
pub fn layer_norm_reference(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let dt = x.dtype();
    let x = x.to_dtype(DType::F32)?;
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let r = (xc.sqr()?.mean_keepdim(D::Minus1)? + eps)?.sqrt()?.recip()?;
    let (w, b) = (w.to_dtype(DType::F32)?, b.to_dtype(DType::F32)?);
    xc.broadcast_mul(&r)?.broadcast_mul(&w)?.broadcast_add(&b)?.to_dtype(dt)
}

// ---------------------------------------------------------------------------------------------
// RoPE (rotate-half convention, as HF Llama/Qwen)
