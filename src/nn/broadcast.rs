//! `x + y` and `x · y` where `y` repeats over some of `x`'s dims (a bias, a layer scale, a
//! position, time or type embedding). The forward is candle's elementwise op; the backward sums
//! the gradient over the repeated dims a contiguous row at a time. candle's own backward of a
//! broadcast does that sum on its strided path, with an integer divmod per dim and element: a
//! bias gradient over 25 600 rows of 32 took 9.6 ms there and 0.1 ms as a row sum, and these sums
//! were about a third of a Stage 0/1 step.
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::kernel::*;

/// `x`'s dims (those of size 1 dropped) merged into runs that `y` repeats over or follows; the
/// innermost run that `y` follows is the row.
struct Pattern {
    /// The runs outside the row, outermost first: (size, `y` repeats over it).
    outer: Vec<(usize, bool)>,
    /// Row length (1 when `y` repeats over `x`'s last dims).
    d: usize,
}

impl Pattern {
    /// `None` unless `y` broadcasts to `x`'s shape (right-aligned, each dim 1 or `x`'s).
    fn new(x: &[usize], y: &[usize]) -> Option<Self> {
        let pad = x.len().checked_sub(y.len())?;
        let mut outer: Vec<(usize, bool)> = Vec::new();
        for (i, &n) in x.iter().enumerate() {
            let m = if i < pad { 1 } else { y[i - pad] };
            if n == 1 {
                if m != 1 {
                    return None;
                }
                continue;
            }
            let repeated = match m {
                1 => true,
                m if m == n => false,
                _ => return None,
            };
            match outer.last_mut() {
                Some((s, r)) if *r == repeated => *s *= n,
                _ => outer.push((n, repeated)),
            }
        }
        let d = match outer.last() {
            Some(&(n, false)) => {
                outer.pop();
                n
            }
            _ => 1,
        };
        Some(Self { outer, d })
    }

    /// `y`'s rows (the product of the runs it follows).
    fn y_rows(&self) -> usize {
        self.outer.iter().filter(|r| !r.1).map(|r| r.0).product()
    }

    /// Rows of `x` per row of `y`.
    fn terms(&self) -> usize {
        self.outer.iter().filter(|r| r.1).map(|r| r.0).product()
    }

    /// The row of `y` that row `r` of `x` reads.
    fn y_row(&self, mut r: usize) -> usize {
        let (mut yr, mut stride) = (0, 1);
        for &(n, repeated) in self.outer.iter().rev() {
            let i = r % n;
            r /= n;
            if !repeated {
                yr += i * stride;
                stride *= n;
            }
        }
        yr
    }

    /// The row of `x` that is term `c` of `y`'s row `p`.
    fn x_row(&self, mut p: usize, mut c: usize) -> usize {
        let (mut r, mut stride) = (0, 1);
        for &(n, repeated) in self.outer.iter().rev() {
            let k = if repeated { &mut c } else { &mut p };
            r += (*k % n) * stride;
            *k /= n;
            stride *= n;
        }
        r
    }
}

simd_fn! {
    fn add_rows(o: &mut [f32], a: &[f32], b: &[f32]) {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = a + b;
        }
    }
}

simd_fn! {
    fn mul_rows(o: &mut [f32], a: &[f32], b: &[f32]) {
        for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
            *o = a * b;
        }
    }
}

simd_fn! {
    fn acc_row(acc: &mut [f32], g: &[f32]) {
        for (a, &g) in acc.iter_mut().zip(g) {
            *a += g;
        }
    }
}

simd_fn! {
    fn acc_prod_row(acc: &mut [f32], g: &[f32], w: &[f32]) {
        for ((a, &g), &w) in acc.iter_mut().zip(g).zip(w) {
            *a += g * w;
        }
    }
}

/// `x ∘ y` with `y` repeated as `p` says.
fn apply(x: &[f32], y: &[f32], p: &Pattern, mul: bool) -> Vec<f32> {
    let d = p.d;
    let mut out = alloc(x.len());
    rows_map(&mut out, d, |r, o| {
        let (xr, yr) = (&x[r * d..(r + 1) * d], &y[p.y_row(r) * d..][..d]);
        if mul {
            mul_rows(o, xr, yr)
        } else {
            add_rows(o, xr, yr)
        }
    });
    out
}

/// Rows summed apart before their partial sums are added in order: the result does not depend
/// on the thread count, and long sums (a bias over 25 600 rows) round like a blocked sum.
const BLOCK: usize = 128;

/// `Σ g (· w)` over the dims `y` repeats over, in `y`'s shape.
fn sum_repeated(g: &[f32], w: Option<&[f32]>, p: &Pattern) -> Vec<f32> {
    let d = p.d;
    let (y_rows, terms) = (p.y_rows(), p.terms());
    let nb = terms.div_ceil(BLOCK);
    let mut part = vec![0f32; y_rows * nb * d];
    let body = |(k, acc): (usize, &mut [f32])| {
        let (yr, b) = (k / nb, k % nb);
        for c in b * BLOCK..((b + 1) * BLOCK).min(terms) {
            let r = p.x_row(yr, c) * d;
            match w {
                Some(w) => acc_prod_row(acc, &g[r..r + d], &w[r..r + d]),
                None => acc_row(acc, &g[r..r + d]),
            }
        }
    };
    if g.len() >= PAR_MIN {
        part.par_chunks_mut(d).enumerate().for_each(body);
    } else {
        part.chunks_mut(d).enumerate().for_each(body);
    }
    if nb == 1 {
        return part;
    }
    let mut out = vec![0f32; y_rows * d];
    for (yr, o) in out.chunks_mut(d).enumerate() {
        for b in 0..nb {
            acc_row(o, &part[(yr * nb + b) * d..][..d]);
        }
    }
    out
}

/// `b` added to every row of `y` (a bias add, in place).
pub(crate) fn add_row_to_rows(y: &mut [f32], b: &[f32]) {
    if y.len() >= PAR_MIN {
        y.par_chunks_mut(b.len()).for_each(|r| acc_row(r, b));
    } else {
        y.chunks_mut(b.len()).for_each(|r| acc_row(r, b));
    }
}

/// The column sums of `g: (rows, d)` (a bias gradient), summed as the broadcast backward does.
pub(crate) fn sum_rows(g: &[f32], d: usize) -> Vec<f32> {
    let rows = g.len() / d.max(1);
    if rows == 0 {
        return vec![0.0; d];
    }
    sum_repeated(g, None, &Pattern { outer: if rows > 1 { vec![(rows, true)] } else { vec![] }, d })
}

struct Broadcast {
    mul: bool,
}

impl CustomOp2 for Broadcast {
    fn name(&self) -> &'static str {
        if self.mul {
            "lcdrive-broadcast-mul"
        } else {
            "lcdrive-broadcast-add"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Some(p) = Pattern::new(l1.dims(), l2.dims()) else {
            bail!("broadcast: {:?} does not repeat to {:?}", l2.shape(), l1.shape());
        };
        let x = contiguous_f32(s1, l1, "broadcast x")?;
        let y = contiguous_f32(s2, l2, "broadcast y")?;
        Ok((CpuStorage::F32(apply(x, y, &p, self.mul)), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        y: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let Some(p) = Pattern::new(x.dims(), y.dims()) else {
            bail!("broadcast: {:?} does not repeat to {:?}", y.shape(), x.shape());
        };
        if !self.mul {
            let dy = with_data(g, |g| Ok(sum_repeated(g, None, &p)))?;
            return Ok((Some(g.clone()), Some(cpu_tensor(dy, y.shape())?)));
        }
        let (dx, dy) = with_data(x, |x| {
            with_data(y, |y| with_data(g, |g| Ok((apply(g, y, &p, true), sum_repeated(g, Some(x), &p)))))
        })?;
        Ok((Some(cpu_tensor(dx, x.shape())?), Some(cpu_tensor(dy, y.shape())?)))
    }
}

fn broadcast_op(x: &Tensor, y: &Tensor, mul: bool) -> Result<Option<Tensor>> {
    if !(fused(x) && fused(y)) || x.elem_count() == 0 || Pattern::new(x.dims(), y.dims()).is_none() {
        return Ok(None);
    }
    x.contiguous()?.apply_op2(&y.contiguous()?, Broadcast { mul }).map(Some)
}

/// `x + y`, `y` repeated to `x`'s shape (`y`'s dims right-aligned, each 1 or `x`'s).
pub fn broadcast_add(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    match broadcast_op(x, y, false)? {
        Some(t) => Ok(t),
        None => broadcast_add_reference(x, y),
    }
}

/// `y` (a parameter, usually) is cast to `x`'s dtype.
pub fn broadcast_add_reference(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    x.broadcast_add(&y.to_dtype(x.dtype())?)
}

/// `x · y`, `y` repeated to `x`'s shape (`y`'s dims right-aligned, each 1 or `x`'s).
pub fn broadcast_mul(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    match broadcast_op(x, y, true)? {
        Some(t) => Ok(t),
        None => broadcast_mul_reference(x, y),
    }
}

/// `y` (a parameter, usually) is cast to `x`'s dtype.
pub fn broadcast_mul_reference(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(&y.to_dtype(x.dtype())?)
}
