//! Vectorised exp, softmax and SiLU rows, compiled for AVX-512 / AVX2 when the CPU has them.
// ---------------------------------------------------------------------------------------------
// Vectorised exp for softmax and SiLU. glibc's `expf` is scalar and was ~10 % of a training
// step; this is Cephes' expf (relative error < 2e-7 on its clamped range), written so that
// LLVM vectorises the loops, compiled for AVX-512 / AVX2 when the CPU has them.

#[inline(always)]
pub(crate) fn exp_cephes(x: f32) -> f32 {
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

/// [`exp_cephes`] of `L` values, each step over all lanes before the next: the same values, but
/// `L / 8` independent vectors per step where a loop of single calls leaves one long dependency
/// chain per vector for the out-of-order window to overlap.
#[inline(always)]
pub(crate) fn exp_cephes_lanes<const L: usize>(x: &[f32; L]) -> [f32; L] {
    let mut x = *x;
    let mut fx = [0f32; L];
    for l in 0..L {
        x[l] = x[l].clamp(-87.0, 88.0);
        fx[l] = (x[l] * std::f32::consts::LOG2_E + 0.5).floor();
    }
    for l in 0..L {
        x[l] = x[l] - fx[l] * 0.693_359_4 + fx[l] * 2.121_944_4e-4;
    }
    let mut y = [0f32; L];
    for l in 0..L {
        y[l] = 1.987_569_1e-4 * x[l] + 1.398_199_9e-3;
    }
    for c in [8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5.000_000_1e-1] {
        for l in 0..L {
            y[l] = y[l] * x[l] + c;
        }
    }
    let mut out = [0f32; L];
    for l in 0..L {
        let z = x[l] * x[l];
        let v = y[l] * z + x[l] + 1.0;
        // SAFETY: as in `exp_cephes`.
        let e: i32 = unsafe { (fx[l] + 127.0).to_int_unchecked() };
        out[l] = v * f32::from_bits((e as u32) << 23);
    }
    out
}

#[inline(always)]
pub(crate) fn sigmoid_fast(x: f32) -> f32 {
    1.0 / (1.0 + exp_cephes(-x))
}

/// Defines `$name` running `$body` compiled for AVX-512, AVX2+FMA or the baseline, picked once
/// per call from the CPU's features.
macro_rules! simd_fn {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),*) $(-> $r:ty)? $body:block) => {
        $(#[$m])*
        pub(crate) fn $name($($a: $t),*) $(-> $r)? {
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
        let rem = chunks.into_remainder();
        if !rem.is_empty() {
            // The tail's exps as one padded chunk (vectorised; each value as computed alone), then
            // summed in order as before: a row of 41 image tokens had 9 scalar exps.
            let mut t = [mx; L];
            t[..rem.len()].copy_from_slice(rem);
            for v in t.iter_mut() {
                *v = exp_cephes(*v - mx);
            }
            for (v, &e) in rem.iter_mut().zip(&t) {
                *v = e;
                sum += e;
            }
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
