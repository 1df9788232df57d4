//! Cross-entropy over the last axis as one node (log-softmax and the gather in one kernel).
use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::kernel::*;
use super::simd::*;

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

/// In f32 whatever the logits' dtype.
pub fn cross_entropy_reference(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let lsm = candle_nn::ops::log_softmax(&logits.to_dtype(DType::F32)?, D::Minus1)?;
    lsm.gather(&targets.unsqueeze(1)?, 1)?.mean_all()?.neg()
}
