//! Attention as one graph node: masked (causal, grouped-query) attention over `(B, T, H, D)` with
//! K/V read through any batch stride (KV-cache views), and the decoder's packed q/k/v attention
//! (q/k RMSNorm, RoPE, softmax, output projection) with its analytic backward.
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use std::cell::RefCell;

use super::kernel::*;
use super::linear::linear_reference;
use super::norm::rms_norm_reference;
use super::rope::rope_reference;
use super::simd::*;

// ---------------------------------------------------------------------------------------------
// Attention

struct Attention {
    causal: bool,
    scale: f32,
    /// `(B, Tk)` row-major, nonzero where a key may be attended to (a constant: no gradient).
    key_valid: Option<Vec<f32>>,
    /// The forward's probabilities, for the backward ([`kept_p`]).
    kept: std::sync::Mutex<Option<Vec<f32>>>,
}

impl Attention {
    fn new(causal: bool, scale: f64, key_valid: Option<Vec<f32>>) -> Self {
        Self { causal, scale: scale as f32, key_valid, kept: Default::default() }
    }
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

/// Masked softmax of the rows of `s` (row stride `rs`), rows `i0..`, `nk` computed columns;
/// `keys` is the batch row's key mask, if any.
fn softmax_rows(s: &mut [f32], rs: usize, i0: usize, rows: usize, nk: usize, g: &Geom, keys: Option<&[f32]>) {
    for r in 0..rows {
        let valid = g.keys_for_row(i0 + r).min(nk);
        let row = &mut s[r * rs..r * rs + nk];
        match keys {
            None => softmax_inplace(&mut row[..valid]),
            Some(m) => key_masked_softmax(&mut row[..valid], &m[..valid]),
        }
        row[valid..].fill(0.0);
    }
}

/// Softmax over the keys with a nonzero mask; masked keys get exactly 0. A row with no valid
/// key is uniform over all of them, as an additive −1e9 mask gives in f32 (every score rounds to
/// the same value), which is what [`attention_masked_reference`] computes.
fn key_masked_softmax(row: &mut [f32], mask: &[f32]) {
    let mx =
        row.iter().zip(mask).filter(|(_, &m)| m != 0.0).map(|(&x, _)| x).fold(f32::NEG_INFINITY, f32::max);
    if mx == f32::NEG_INFINITY {
        row.fill(1.0 / row.len() as f32);
        return;
    }
    let mut sum = 0.0;
    for (x, &m) in row.iter_mut().zip(mask) {
        *x = if m != 0.0 { exp_cephes(*x - mx) } else { 0.0 };
        sum += *x;
    }
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|x| *x *= inv);
}

/// Attention probabilities kept from the forward for the backward (which otherwise recomputes
/// them: a product and a softmax per block) when they take at most this many values.
const KEEP_P_MAX: usize = 1 << 23;

/// The probabilities of every (batch row, query head) as `(B, Hq, Tq, Tk)`, when [`KEEP_P_MAX`]
/// allows; a causal block's columns past its last visible key stay unwritten (never read).
fn kept_p(g: &Geom) -> Option<Vec<f32>> {
    let n = g.b * g.hq * g.tq * g.tk;
    (n <= KEEP_P_MAX).then(|| alloc(n))
}

/// Offset of query row `i` of head `h` of batch row `bi` in [`kept_p`]'s buffer.
fn p_offset(g: &Geom, bi: usize, h: usize, i: usize) -> usize {
    ((bi * g.hq + h) * g.tq + i) * g.tk
}

fn attention_fwd(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    g: Geom,
    mask: Option<&[f32]>,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let (d, hq, hkv) = (g.d, g.hq, g.hkv);
    let rep = hq / hkv;
    let mut out = alloc(g.b * g.tq * hq * d);
    // With a key mask the backward recomputes the probabilities with the plain product (the
    // forward's is batch-invariant): keeping them would change its last bits.
    let mut kept = if mask.is_none() { kept_p(&g) } else { None };
    let kept_ptr = kept.as_mut().map(|p| SyncPtr(p.as_mut_ptr()));
    let out_p = SyncPtr(out.as_mut_ptr());
    let (qp, kp, vp) = (SyncConstPtr(q.as_ptr()), SyncConstPtr(k.as_ptr()), SyncConstPtr(v.as_ptr()));
    // A key mask pads the keys to the batch's longest row: its products must not depend on
    // how many padded keys there are.
    let prod: unsafe fn(usize, usize, usize, Dst, bool, Src, Src, f32) =
        if mask.is_some() { mm_rows } else { mm };
    let task = |idx: usize| {
        let (out_p, qp, kp, vp, kept_ptr) = (out_p, qp, kp, vp, kept_ptr);
        let (bi, kh) = (idx / hkv, idx % hkv);
        let keys = mask.map(|m| &m[bi * g.tk..(bi + 1) * g.tk]);
        SCRATCH.with(|sc| {
            let mut sc = sc.borrow_mut();
            let need = Q_BLOCK.min(g.tq) * g.tk;
            if sc.0.len() < need {
                sc.0.resize(need, 0.0);
            }
            let scratch = &mut sc.0;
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
                        // The block's scores and probabilities: in the kept buffer, else scratch.
                        let sp = match kept_ptr {
                            Some(p) => p.0.add(p_offset(&g, bi, h, i0)),
                            None => scratch.as_mut_ptr(),
                        };
                        prod(
                            rows,
                            nk,
                            d,
                            Dst { ptr: sp, rs: g.tk },
                            false,
                            Src { ptr: qb.add(i0 * hq * d), rs: hq * d, cs: 1 },
                            Src { ptr: kb, rs: 1, cs: hkv * d },
                            g.scale,
                        );
                        let s = std::slice::from_raw_parts_mut(sp, (rows - 1) * g.tk + nk);
                        softmax_rows(s, g.tk, i0, rows, nk, &g, keys);
                        prod(
                            rows,
                            d,
                            nk,
                            Dst { ptr: ob.add(i0 * hq * d), rs: hq * d },
                            false,
                            Src { ptr: sp, rs: g.tk, cs: 1 },
                            Src { ptr: vb, rs: hkv * d, cs: 1 },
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
    (out, kept)
}

#[allow(clippy::too_many_arguments)]
fn attention_bwd(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    o: &[f32],
    go: &[f32],
    g: Geom,
    mask: Option<&[f32]>,
    kept: Option<&[f32]>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let kept = kept.filter(|p| p.len() == g.b * g.hq * g.tq * g.tk).map(|p| SyncConstPtr(p.as_ptr()));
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
        let (dqp, dkp, dvp, qp, kp, vp, op, gop, kept) = (dqp, dkp, dvp, qp, kp, vp, op, gop, kept);
        let (bi, kh) = (idx / hkv, idx % hkv);
        let keys = mask.map(|m| &m[bi * g.tk..(bi + 1) * g.tk]);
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
                        // The probabilities as the forward kept them, else recomputed (with the
                        // plain product: a masked forward used the batch-invariant one).
                        let pp: *const f32 = match kept {
                            Some(kp0) => kp0.0.add(p_offset(&g, bi, h, i0)),
                            None => {
                                mm(
                                    rows,
                                    nk,
                                    d,
                                    Dst { ptr: p.as_mut_ptr(), rs: g.tk },
                                    false,
                                    Src { ptr: qi, rs: hq * d, cs: 1 },
                                    Src { ptr: kb, rs: 1, cs: hkv * d },
                                    g.scale,
                                );
                                softmax_rows(p, g.tk, i0, rows, nk, &g, keys);
                                p.as_ptr()
                            }
                        };
                        mm(
                            rows,
                            nk,
                            d,
                            Dst { ptr: dp.as_mut_ptr(), rs: g.tk },
                            false,
                            Src { ptr: goi, rs: hq * d, cs: 1 },
                            Src { ptr: vb, rs: 1, cs: hkv * d },
                            1.0,
                        );
                        for r in 0..rows {
                            let orow = std::slice::from_raw_parts(ob.add((i0 + r) * hq * d), d);
                            let grow = std::slice::from_raw_parts(goi.add(r * hq * d), d);
                            di[r] = orow.iter().zip(grow).map(|(a, b)| a * b).sum();
                        }
                        for r in 0..rows {
                            let pr = std::slice::from_raw_parts(pp.add(r * g.tk), nk);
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
                            Dst { ptr: dqb.add(i0 * hq * d), rs: hq * d },
                            false,
                            Src { ptr: dp.as_ptr(), rs: g.tk, cs: 1 },
                            Src { ptr: kb, rs: hkv * d, cs: 1 },
                            1.0,
                        );
                        mm(
                            nk,
                            d,
                            rows,
                            Dst { ptr: dkb, rs: hkv * d },
                            true,
                            Src { ptr: dp.as_ptr(), rs: 1, cs: g.tk },
                            Src { ptr: qi, rs: hq * d, cs: 1 },
                            1.0,
                        );
                        mm(
                            nk,
                            d,
                            rows,
                            Dst { ptr: dvb, rs: hkv * d },
                            true,
                            Src { ptr: pp, rs: 1, cs: g.tk },
                            Src { ptr: goi, rs: hq * d, cs: 1 },
                            1.0,
                        );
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

impl Attention {
    fn check_mask(&self, g: &Geom) -> Result<()> {
        match &self.key_valid {
            Some(m) if m.len() != g.b * g.tk => {
                bail!("attention: key mask of {} values for {} batch rows × {} keys", m.len(), g.b, g.tk)
            }
            _ => Ok(()),
        }
    }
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
        self.check_mask(&g)?;
        let (out, kept) = attention_fwd(
            f32_slice(s1, l1, "attention q")?,
            f32_slice(s2, l2, "attention k")?,
            f32_slice(s3, l3, "attention v")?,
            g,
            self.key_valid.as_deref(),
        );
        *self.kept.lock().expect("attention state") = kept;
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
        let mask = self.key_valid.as_deref();
        let kept = self.kept.lock().expect("attention state");
        let (dq, dk, dv) = with_data(&q, |qd| {
            with_data(&k, |kd| {
                with_data(&v, |vd| {
                    with_data(res, |od| {
                        with_data(grad, |gd| Ok(attention_bwd(qd, kd, vd, od, gd, g, mask, kept.as_deref())))
                    })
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

/// q, k, v (heads-last), the attention output and (when kept) probabilities of a forward pass.
type AttnSaved = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Option<Vec<f32>>);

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
            let (a, p) = attention_fwd(&q, &k, &v, g, None);
            Ok((q, k, v, a, p))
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
            gemm_into(
                rows,
                dm,
                od,
                Dst { ptr: y.as_mut_ptr(), rs: dm },
                false,
                Src { ptr: saved.3.as_ptr(), rs: od, cs: 1 },
                Src { ptr: wo.as_ptr(), rs: 1, cs: od },
            )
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
                        let (q, k, v, a, p) = saved.as_ref().expect("set above");
                        // dWo = gᵀ a, da = g Wo
                        let mut dwo = alloc(dm * od);
                        let mut da = alloc(rows * od);
                        unsafe {
                            gemm_sum_into(
                                dm,
                                od,
                                rows,
                                Dst { ptr: dwo.as_mut_ptr(), rs: od },
                                false,
                                Src { ptr: gd.as_ptr(), rs: 1, cs: dm },
                                Src { ptr: a.as_ptr(), rs: od, cs: 1 },
                            );
                            gemm_into(
                                rows,
                                od,
                                dm,
                                Dst { ptr: da.as_mut_ptr(), rs: od },
                                false,
                                Src { ptr: gd.as_ptr(), rs: dm, cs: 1 },
                                Src { ptr: wod.as_ptr(), rs: od, cs: 1 },
                            );
                        }
                        let (dq, dk, dv) = attention_bwd(q, k, v, a, &da, g, None, p.as_deref());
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
        q.apply_op3(&prep(k)?, &prep(v)?, Attention::new(causal, scale, None))
    } else {
        attention_reference(q, k, v, causal, scale)
    }
}

/// Non-causal attention with a key mask: `q: (B, Tq, H, D)`, `k, v: (B, Tk, H, D)`, `key_valid:
/// (B, Tk)` (nonzero: may be attended to). Masked keys get weight 0; a row without a valid key
/// attends uniformly to all (as an additive −1e9 mask does in f32). Returns `(B, Tq, H, D)`.
pub fn attention_masked(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_valid: &Tensor,
    scale: f64,
) -> Result<Tensor> {
    if fused(q) && fused(k) && fused(v) && key_valid.dtype() == DType::F32 {
        let mask = key_valid.flatten_all()?.to_vec1::<f32>()?;
        let op = Attention::new(false, scale, Some(mask));
        q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
    } else {
        attention_masked_reference(q, k, v, key_valid, scale)
    }
}

/// [`attention_masked`] as candle ops: an additive −1e9 on the masked keys' scores.
pub fn attention_masked_reference(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    key_valid: &Tensor,
    scale: f64,
) -> Result<Tensor> {
    const MASKED: f64 = -1e9;
    let (b, _, _, _) = q.dims4()?;
    let tk = k.dim(1)?;
    let (qh, kh, vh) = (
        q.transpose(1, 2)?.contiguous()?,
        k.transpose(1, 2)?.contiguous()?,
        v.transpose(1, 2)?.contiguous()?,
    );
    let s = (qh.matmul(&kh.t()?)? * scale)?;
    let bias = key_valid.to_dtype(s.dtype())?.affine(-MASKED, MASKED)?.reshape((b, 1, 1, tk))?;
    let p = candle_nn::ops::softmax(&s.broadcast_add(&bias)?, D::Minus1)?;
    p.matmul(&vh)?.transpose(1, 2)?.contiguous()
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
    // Scores, mask and softmax in f32 whatever the inputs' dtype; the probabilities go back to
    // it for the product with V.
    let mut s = (qh.matmul(&kh.t()?)?.to_dtype(DType::F32)? * scale)?;
    if causal {
        let off = tk - tq;
        let mask: Vec<f32> = (0..tq)
            .flat_map(|i| (0..tk).map(move |j| if j <= i + off { 0.0 } else { f32::NEG_INFINITY }))
            .collect();
        let mask = Tensor::from_vec(mask, (tq, tk), q.device())?.to_dtype(s.dtype())?;
        s = s.broadcast_add(&mask)?;
    }
    let p = candle_nn::ops::softmax(&s, D::Minus1)?.to_dtype(q.dtype())?;
    p.matmul(&vh)?.transpose(1, 2)?.contiguous()
}
