//! What the CPU kernels share: the fused-path test, f32 views of CPU storage, uninitialised
//! output buffers, parallel row maps, the allocator setting, and strided gemm calls.
use candle_core::{bail, CpuStorage, DType, Layout, Result, Shape, Storage, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

/// Work below this many elements runs on the calling thread (rayon's fork/join costs µs).
pub(crate) const PAR_MIN: usize = 1 << 15;
/// Query rows per attention block; causal blocks stop at their last visible key.
pub(crate) const Q_BLOCK: usize = 64;

static COMPOSITE_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Send every op down its reference composition of candle ops, the path it takes off the CPU
/// or in another dtype, so that path can be checked on a machine without a GPU.
pub fn set_composite_only(on: bool) {
    COMPOSITE_ONLY.store(on, std::sync::atomic::Ordering::SeqCst);
}

pub(crate) fn fused(t: &Tensor) -> bool {
    t.device().is_cpu()
        && t.dtype() == DType::F32
        && !COMPOSITE_ONLY.load(std::sync::atomic::Ordering::Relaxed)
}

pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(&v[l.start_offset()..]),
        _ => bail!("{what}: expected f32 storage"),
    }
}

pub(crate) fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    if !l.is_contiguous() {
        bail!("{what}: expected a contiguous input");
    }
    Ok(&f32_slice(s, l, what)?[..l.shape().elem_count()])
}

/// Run `f` on the f32 data of a CPU tensor made contiguous.
pub(crate) fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(c) => f(contiguous_f32(c, l, "fused op")?),
        _ => bail!("fused op: expected a CPU tensor"),
    }
}

pub(crate) fn cpu_tensor(v: Vec<f32>, shape: impl Into<Shape>) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu)
}

/// An output buffer that the caller overwrites in full before anything reads it: left
/// unwritten (as candle's own kernels do), since a memset of every buffer costs a pass over it.
#[allow(clippy::uninit_vec)]
pub(crate) fn alloc(n: usize) -> Vec<f32> {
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

/// Run `f` on a worker of a rayon pool of `threads` workers (`--threads`), else sized as the
/// global one would be (`RAYON_NUM_THREADS`, else one per core). A parallel loop entered from a pool worker runs on that worker and its
/// pool; entered from the main thread, each one hands its work to the pool and sleeps until the
/// pool wakes it — with one thread (the main job's processes) a round trip per call, which cost
/// ≈ 25 % of a ViT forward on an otherwise idle VM (waking a sleeping vCPU; with both cores
/// busy far less). The values are the same either way. Call once around a command's work (the
/// CLI and benches do).
pub fn on_pool<R: Send>(threads: Option<std::num::NonZeroUsize>, f: impl FnOnce() -> R + Send) -> R {
    if let Some(n) = threads {
        // candle's CPU matmul sizes its own parallelism from this variable, and child processes
        // inherit it; called before any other thread exists.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    // The main thread's 8 MiB: candle's backward walks the graph recursively. Without `threads`
    // rayon reads RAYON_NUM_THREADS, else takes one thread per core.
    let builder = rayon::ThreadPoolBuilder::new().stack_size(8 << 20);
    let builder = match threads {
        Some(n) => builder.num_threads(n.get()),
        None => builder,
    };
    match builder.build() {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub(crate) *mut f32);
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}
#[derive(Clone, Copy)]
pub(crate) struct SyncConstPtr(pub(crate) *const f32);
unsafe impl Send for SyncConstPtr {}
unsafe impl Sync for SyncConstPtr {}

/// Apply `f(row_in..., row_out)` over rows of length `d`, in parallel when large.
pub(crate) fn rows_map(out: &mut [f32], d: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if out.len() >= PAR_MIN {
        out.par_chunks_mut(d).enumerate().for_each(|(i, o)| f(i, o));
    } else {
        out.chunks_mut(d).enumerate().for_each(|(i, o)| f(i, o));
    }
}

// ---------------------------------------------------------------------------------------------
// Strided gemm calls shared by the linear, MLP and attention kernels.

/// gemm's thread split for a whole-tensor product (the callers of [`mm`] parallelise themselves).
pub(crate) fn gemm_par(m: usize, n: usize, k: usize) -> Parallelism {
    let threads = rayon::current_num_threads();
    if threads > 1 && m * n * k >= PAR_MIN * 64 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
}

/// A row-major output matrix: `ptr[i * rs + j]` is element (i, j).
#[derive(Clone, Copy)]
pub(crate) struct Dst {
    pub(crate) ptr: *mut f32,
    pub(crate) rs: usize,
}

/// A strided input matrix: `ptr[i * rs + j * cs]` is element (i, j) (a transpose is a swap of
/// the strides).
#[derive(Clone, Copy)]
pub(crate) struct Src {
    pub(crate) ptr: *const f32,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

/// `dst (m×n) = [dst +] lhs (m×k) · rhs (k×n)` with gemm's own threading, each row of `dst`
/// independent of the others ([`gemm_rows`]).
pub(crate) unsafe fn gemm_into(m: usize, n: usize, k: usize, dst: Dst, acc: bool, lhs: Src, rhs: Src) {
    gemm_rows(m, n, k, dst, acc, lhs, rhs, 1.0, gemm_par(m, n, k))
}

/// `dst (m×n) = [dst +] lhs (m×k) · rhs (k×n)` as gemm computes it, with its own threading: for
/// weight gradients, which sum over the batch's rows (k) and so depend on the batch anyway.
pub(crate) unsafe fn gemm_sum_into(m: usize, n: usize, k: usize, dst: Dst, acc: bool, lhs: Src, rhs: Src) {
    gemm_raw(m, n, k, dst, acc, lhs, rhs, 1.0, gemm_par(m, n, k))
}

/// [`gemm_raw`] with a result row that depends only on its own lhs row, never on how many rows
/// (or, for the zero-padded keys of a masked attention, columns) the product has — so a clip's
/// outputs do not depend on the batch it is in. gemm leaves its blocked kernel for thin
/// products, and those paths round differently: a dot-product kernel when the lhs rows and the
/// rhs columns are both contiguous along k and m·n ≤ 256, gemv when m or n is 1, a two-term
/// kernel when k ≤ 2; and for k > 512 it blocks k differently below 64 × 64. A single row with
/// k ≤ 512 (a batch-1 decoding step) gets the blocked kernel's arithmetic from [`row_fma`];
/// other thin products run the blocked kernel on a copy of the lhs with column stride 2 and at
/// least 2 rows (it is small), and, only where k ≤ 2 or n ≤ 1 or the k blocking would differ, on
/// a zero-padded copy of the rhs (which gemm then packs: a single row with k > 512 costs several
/// times gemv).
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_rows(
    m: usize,
    n: usize,
    k: usize,
    dst: Dst,
    acc: bool,
    lhs: Src,
    rhs: Src,
    beta: f32,
    par: Parallelism,
) {
    let dot_kernel = lhs.cs == 1 && rhs.rs == 1 && m * n <= 256;
    // Below 64 × 64 gemm cuts k into blocks of 512, above it into equal blocks ≤ 512.
    let small_blocks = |m: usize, n: usize| k > 512 && m <= 64 && n <= 64;
    if m == 0 || n == 0 || k == 0 || (m >= 2 && n >= 2 && k >= 3 && !dot_kernel && !small_blocks(m, n)) {
        return gemm_raw(m, n, k, dst, acc, lhs, rhs, beta, par);
    }
    if m == 1 && n >= 2 && (3..=512).contains(&k) && !acc {
        // A batch-1 decoding step: the blocked kernel's arithmetic without its packing.
        return row_fma(
            k,
            n,
            SyncConstPtr(lhs.ptr),
            lhs.cs,
            SyncConstPtr(rhs.ptr),
            rhs.rs,
            rhs.cs,
            beta,
            SyncPtr(dst.ptr),
        );
    }
    let (mp, kp) = (m.max(2), k.max(3));
    let np = if small_blocks(mp, n) { 65 } else { n.max(2) };
    let mut a = vec![0f32; mp * 2 * kp];
    for i in 0..m {
        for j in 0..k {
            a[i * 2 * kp + 2 * j] = *lhs.ptr.add(i * lhs.rs + j * lhs.cs);
        }
    }
    let lhs = Src { ptr: a.as_ptr(), rs: 2 * kp, cs: 2 };
    let b;
    let rhs = if (kp, np) == (k, n) {
        rhs
    } else {
        b = padded(rhs, k, n, kp, np);
        Src { ptr: b.as_ptr(), rs: np, cs: 1 }
    };
    if (mp, np) == (m, n) {
        return gemm_raw(m, n, kp, dst, acc, lhs, rhs, beta, Parallelism::None);
    }
    let out = Src { ptr: dst.ptr, rs: dst.rs, cs: 1 };
    let mut d = if acc { padded(out, m, n, mp, np) } else { vec![0f32; mp * np] };
    gemm_raw(mp, np, kp, Dst { ptr: d.as_mut_ptr(), rs: np }, acc, lhs, rhs, beta, Parallelism::None);
    for i in 0..m {
        std::slice::from_raw_parts_mut(dst.ptr.add(i * dst.rs), n).copy_from_slice(&d[i * np..i * np + n]);
    }
}

simd_fn! {
    /// `out (1×n) = beta · x (1×k) · rhs (k×n)` as gemm's blocked kernel computes each output for
    /// k ≤ 512 (one block): a fused multiply-add chain over k in order, from zero, then scaled.
    /// gemm's own single-row path (gemv) sums in another order.
    #[allow(clippy::too_many_arguments)]
    fn row_fma(k: usize, n: usize, x: SyncConstPtr, xcs: usize, b: SyncConstPtr, brs: usize, bcs: usize, beta: f32, out: SyncPtr) {
        let (x, b, out) = (x.0, b.0, out.0);
        // SAFETY: the caller's strides address x (k), rhs (k × n) and out (n) inside their buffers.
        unsafe {
            if bcs == 1 {
                let mut acc = vec![0f32; n];
                for kk in 0..k {
                    let xv = *x.add(kk * xcs);
                    let row = std::slice::from_raw_parts(b.add(kk * brs), n);
                    for (a, &w) in acc.iter_mut().zip(row) {
                        *a = xv.mul_add(w, *a);
                    }
                }
                for (j, a) in acc.iter().enumerate() {
                    *out.add(j) = beta * a;
                }
            } else {
                // 16 outputs at a time: 16 independent chains in registers, each reading its column.
                const L: usize = 16;
                let mut j = 0;
                while j + L <= n {
                    let mut acc = [0f32; L];
                    let cols: [*const f32; L] = std::array::from_fn(|l| b.add((j + l) * bcs));
                    for kk in 0..k {
                        let xv = *x.add(kk * xcs);
                        for l in 0..L {
                            acc[l] = xv.mul_add(*cols[l].add(kk * brs), acc[l]);
                        }
                    }
                    for (l, a) in acc.iter().enumerate() {
                        *out.add(j + l) = beta * a;
                    }
                    j += L;
                }
                for jj in j..n {
                    let mut acc = 0f32;
                    for kk in 0..k {
                        acc = (*x.add(kk * xcs)).mul_add(*b.add(kk * brs + jj * bcs), acc);
                    }
                    *out.add(jj) = beta * acc;
                }
            }
        }
    }
}

/// `src`'s `rows × cols` as a zero-padded row-major `prows × pcols` matrix.
unsafe fn padded(src: Src, rows: usize, cols: usize, prows: usize, pcols: usize) -> Vec<f32> {
    let mut out = vec![0f32; prows * pcols];
    for i in 0..rows {
        for j in 0..cols {
            out[i * pcols + j] = *src.ptr.add(i * src.rs + j * src.cs);
        }
    }
    out
}

/// `dst (m×n) = [dst +] beta · lhs (m×k) · rhs (k×n)` through gemm.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_raw(
    m: usize,
    n: usize,
    k: usize,
    dst: Dst,
    acc: bool,
    lhs: Src,
    rhs: Src,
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
                std::slice::from_raw_parts_mut(dst.ptr.add(i * dst.rs), n).fill(0.0);
            }
        }
        return;
    }
    gemm::gemm(
        m,
        n,
        k,
        dst.ptr,
        1,
        dst.rs as isize,
        acc,
        lhs.ptr,
        lhs.cs as isize,
        lhs.rs as isize,
        rhs.ptr,
        rhs.cs as isize,
        rhs.rs as isize,
        1.0,
        beta,
        false,
        false,
        false,
        par,
    )
}

/// `dst (m×n) = [dst +] beta · lhs (m×k) · rhs (k×n)`, single-threaded (callers parallelise).
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn mm(m: usize, n: usize, k: usize, dst: Dst, acc: bool, lhs: Src, rhs: Src, beta: f32) {
    gemm_raw(m, n, k, dst, acc, lhs, rhs, beta, Parallelism::None)
}

/// [`mm`] through [`gemm_rows`].
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn mm_rows(
    m: usize,
    n: usize,
    k: usize,
    dst: Dst,
    acc: bool,
    lhs: Src,
    rhs: Src,
    beta: f32,
) {
    gemm_rows(m, n, k, dst, acc, lhs, rhs, beta, Parallelism::None)
}
