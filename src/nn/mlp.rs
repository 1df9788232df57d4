//! MLP pieces: the SiLU gate `silu(g) · u`, the whole SwiGLU MLP as one node (its intermediates
//! stay inside the op for backward), and exact (erf) GELU.
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::kernel::*;
use super::linear::linear_reference;
use super::simd::*;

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
// The whole SwiGLU MLP as one node: `down(silu(x Wgᵀ) · x Wuᵀ)` with `[gate | up]` stacked.
// Its two intermediates (12 and 25 MB per layer at the training batch of `benches/backbone.rs`,
// 16 × 384 tokens with intermediate size 512) stay inside the op for backward, instead of being
// graph tensors whose gradients candle would each accumulate into fresh zero-filled buffers.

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
            gemm_into(
                rows,
                2 * i,
                d,
                Dst { ptr: gu.as_mut_ptr(), rs: 2 * i },
                false,
                Src { ptr: x.as_ptr(), rs: d, cs: 1 },
                Src { ptr: wgu.as_ptr(), rs: 1, cs: d },
            )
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
        unsafe {
            gemm_into(
                rows,
                d,
                i,
                Dst { ptr: y.as_mut_ptr(), rs: d },
                false,
                Src { ptr: h.as_ptr(), rs: i, cs: 1 },
                Src { ptr: wd.as_ptr(), rs: 1, cs: i },
            )
        };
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
                            gemm_sum_into(
                                d,
                                i,
                                rows,
                                Dst { ptr: dwd.as_mut_ptr(), rs: i },
                                false,
                                Src { ptr: g.as_ptr(), rs: 1, cs: d },
                                Src { ptr: h.as_ptr(), rs: i, cs: 1 },
                            );
                            gemm_into(
                                rows,
                                i,
                                d,
                                Dst { ptr: dh.as_mut_ptr(), rs: i },
                                false,
                                Src { ptr: g.as_ptr(), rs: d, cs: 1 },
                                Src { ptr: wd.as_ptr(), rs: i, cs: 1 },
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
                            gemm_sum_into(
                                2 * i,
                                d,
                                rows,
                                Dst { ptr: dwgu.as_mut_ptr(), rs: d },
                                false,
                                Src { ptr: dgu.as_ptr(), rs: 1, cs: 2 * i },
                                Src { ptr: x.as_ptr(), rs: d, cs: 1 },
                            );
                            gemm_into(
                                rows,
                                d,
                                2 * i,
                                Dst { ptr: dx.as_mut_ptr(), rs: d },
                                false,
                                Src { ptr: dgu.as_ptr(), rs: 2 * i, cs: 1 },
                                Src { ptr: wgu.as_ptr(), rs: d, cs: 1 },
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
// GELU (exact, erf form — HF "gelu")

/// Keeps `1 + erf(x/√2)` from its forward for the backward, which then needs only the density's
/// exp: the erf was two thirds of the backward's arithmetic.
#[derive(Default)]
struct Gelu {
    one_plus_erf: std::sync::Mutex<Vec<f32>>,
}

/// erf with |error| < 1.2e-7 in exact arithmetic (Numerical Recipes' erfc Chebyshev fit), in
/// f32 with the vectorised exp so that LLVM vectorises the loops over it (in f64 with the scalar
/// exp it was a fifth of the ViT's step; f32 rounding adds a few 1e-8).
#[inline(always)]
pub(super) fn erf(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = -1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let v = 1.0 - t * exp_cephes(p - z * z);
    if x >= 0.0 {
        v
    } else {
        -v
    }
}

/// [`erf`] of `L` values, step by step over the lanes (see [`exp_cephes_lanes`]): the same values.
#[inline(always)]
fn erf_lanes<const L: usize>(x: &[f32; L]) -> [f32; L] {
    const C: [f32; 9] = [
        -0.822_152_23,
        1.488_515_87,
        -1.135_203_98,
        0.278_868_07,
        -0.186_288_06,
        0.096_784_18,
        0.374_091_96,
        1.000_023_7,
        -1.265_512_2,
    ];
    let mut z = [0f32; L];
    let mut t = [0f32; L];
    for l in 0..L {
        z[l] = x[l].abs();
        t[l] = 1.0 / (1.0 + 0.5 * z[l]);
    }
    let mut p = [0.170_872_77f32; L];
    for c in C {
        for l in 0..L {
            p[l] = c + t[l] * p[l];
        }
    }
    for l in 0..L {
        p[l] -= z[l] * z[l];
    }
    let ex = exp_cephes_lanes(&p);
    let mut out = [0f32; L];
    for l in 0..L {
        let v = 1.0 - t[l] * ex[l];
        out[l] = if x[l] >= 0.0 { v } else { -v };
    }
    out
}

/// Lanes per step of the GELU loops: four AVX2 vectors (two AVX-512).
const GELU_LANES: usize = 32;

simd_fn! {
    /// `o = gelu(x)`, exact (erf) form; `e = 1 + erf(x/√2)`.
    fn gelu_row(x: &[f32], o: &mut [f32], e: &mut [f32]) {
        const L: usize = GELU_LANES;
        let full = x.len().min(o.len()).min(e.len()) / L * L;
        for c in (0..full).step_by(L) {
            let xs: &[f32; L] = x[c..c + L].try_into().expect("L values");
            let mut u = [0f32; L];
            for l in 0..L {
                u[l] = xs[l] * std::f32::consts::FRAC_1_SQRT_2;
            }
            let er = erf_lanes(&u);
            for l in 0..L {
                e[c + l] = 1.0 + er[l];
                o[c + l] = 0.5 * xs[l] * e[c + l];
            }
        }
        for ((o, e), &v) in o[full..].iter_mut().zip(e[full..].iter_mut()).zip(&x[full..]) {
            *e = 1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2);
            *o = 0.5 * v * *e;
        }
    }
}

simd_fn! {
    /// Backward of [`gelu_row`] for the output gradient `g`, from its `e`.
    fn gelu_bwd_row(x: &[f32], e: &[f32], g: &[f32], dx: &mut [f32]) {
        const L: usize = GELU_LANES;
        let inv_sqrt_2pi = 0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2;
        let full = x.len().min(e.len()).min(g.len()).min(dx.len()) / L * L;
        for c in (0..full).step_by(L) {
            let mut w = [0f32; L];
            for l in 0..L {
                w[l] = -0.5 * x[c + l] * x[c + l];
            }
            let ex = exp_cephes_lanes(&w);
            for l in 0..L {
                let cdf = 0.5 * e[c + l];
                dx[c + l] = g[c + l] * (cdf + x[c + l] * inv_sqrt_2pi * ex[l]);
            }
        }
        for (((d, &v), &e), &g) in dx[full..].iter_mut().zip(&x[full..]).zip(&e[full..]).zip(&g[full..]) {
            let cdf = 0.5 * e;
            *d = g * (cdf + v * inv_sqrt_2pi * exp_cephes(-0.5 * v * v));
        }
    }
}

/// Elementwise work in chunks: in parallel when large, the same values either way.
const ELEM_CHUNK: usize = 4096;

impl candle_core::CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "lcdrive-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "gelu x")?;
        let mut out = alloc(x.len());
        let mut e = alloc(x.len());
        if x.len() >= PAR_MIN {
            out.par_chunks_mut(ELEM_CHUNK)
                .zip(e.par_chunks_mut(ELEM_CHUNK))
                .zip(x.par_chunks(ELEM_CHUNK))
                .for_each(|((o, e), x)| gelu_row(x, o, e));
        } else {
            gelu_row(x, &mut out, &mut e);
        }
        *self.one_plus_erf.lock().expect("gelu: poisoned") = e;
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let e = self.one_plus_erf.lock().expect("gelu: poisoned");
        let dx = with_data(x, |x| {
            with_data(g, |g| {
                if e.len() != x.len() {
                    bail!("gelu backward: {} saved values for {} inputs", e.len(), x.len());
                }
                let mut dx = alloc(x.len());
                if x.len() >= PAR_MIN {
                    dx.par_chunks_mut(ELEM_CHUNK)
                        .zip(
                            x.par_chunks(ELEM_CHUNK)
                                .zip(e.par_chunks(ELEM_CHUNK))
                                .zip(g.par_chunks(ELEM_CHUNK)),
                        )
                        .for_each(|(d, ((x, e), g))| gelu_bwd_row(x, e, g, d));
                } else {
                    gelu_bwd_row(x, &e, g, &mut dx);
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
        x.contiguous()?.apply_op1(Gelu::default())
    } else {
        x.gelu_erf()
    }
}

// ---------------------------------------------------------------------------------------------
// ReLU (the LWM's MLPs): candle's backward of `relu` is four passes over the input (zeros, `ge`,
// a dtype cast, a multiply); this is one.

struct Relu;

impl candle_core::CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "lcdrive-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "relu x")?;
        let mut out = alloc(x.len());
        for (o, &v) in out.iter_mut().zip(x) {
            *o = v.max(0.0);
        }
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let dx = with_data(x, |x| {
            with_data(g, |g| {
                // Gradient 1 where x ≥ 0, as candle's (x = 0 included).
                Ok(x.iter().zip(g).map(|(&v, &g)| if v >= 0.0 { g } else { 0.0 }).collect::<Vec<f32>>())
            })
        })?;
        Ok(Some(cpu_tensor(dx, x.shape())?))
    }
}

/// `max(x, 0)`.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if fused(x) {
        x.contiguous()?.apply_op1(Relu)
    } else {
        x.relu()
    }
}
