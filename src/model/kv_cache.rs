//! A preallocated KV cache for the decoder: prefill once, fork into a batch (branches, eval
//! samples, GRPO groups share the prefix, computed once), append, truncate/rollback.
//!
//! Each layer keeps one `(B, capacity, Hkv, D)` buffer for keys and one for values; appends copy
//! into it in place and attention reads a narrowed view, so the decode loop allocates no masks,
//! tables or growing tensors. The cache is an inference structure: appends carry no gradient
//! (training runs full sequences without a cache).
use candle_core::{bail, DType, Device, Result, Tensor};

#[derive(Debug, Clone)]
pub struct KvCache {
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    len: usize,
    batch: usize,
    capacity: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl KvCache {
    /// An empty cache for `layers` layers, `batch` rows and room for `capacity` positions
    /// (it grows by doubling if a forward goes past it).
    pub fn new(
        layers: usize,
        batch: usize,
        capacity: usize,
        kv_heads: usize,
        head_dim: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let capacity = capacity.max(1);
        let buf = || Tensor::zeros((batch, capacity, kv_heads, head_dim), dtype, device);
        let k = (0..layers).map(|_| buf()).collect::<Result<Vec<_>>>()?;
        let v = (0..layers).map(|_| buf()).collect::<Result<Vec<_>>>()?;
        Ok(Self { k, v, len: 0, batch, capacity, kv_heads, head_dim })
    }

    /// Cached positions (identical for every row).
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn batch(&self) -> usize {
        self.batch
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn layers(&self) -> usize {
        self.k.len()
    }
    /// The dtype keys and values are held in (the decoder's activation dtype).
    pub fn dtype(&self) -> DType {
        self.k.first().map_or(DType::F32, |t| t.dtype())
    }

    fn grow(&mut self, need: usize) -> Result<()> {
        if need <= self.capacity {
            return Ok(());
        }
        let cap = need.max(self.capacity * 2);
        for buf in self.k.iter_mut().chain(self.v.iter_mut()) {
            let new =
                Tensor::zeros((self.batch, cap, self.kv_heads, self.head_dim), buf.dtype(), buf.device())?;
            if self.len > 0 {
                new.slice_set(&buf.narrow(1, 0, self.len)?.contiguous()?, 1, 0)?;
            }
            *buf = new;
        }
        self.capacity = cap;
        Ok(())
    }

    /// Write `k, v: (B, T, Hkv, D)` of `layer` at positions `len .. len+T` and return views of
    /// all `len+T` cached positions. The length advances only in [`KvCache::advance`], after
    /// every layer has appended.
    pub(crate) fn append(&mut self, layer: usize, k: &Tensor, v: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, t, h, d) = k.dims4()?;
        if b != self.batch || h != self.kv_heads || d != self.head_dim {
            bail!(
                "kv cache holds batch {} × {} heads × {}, got keys of shape {:?}",
                self.batch,
                self.kv_heads,
                self.head_dim,
                k.dims()
            );
        }
        if layer >= self.k.len() {
            bail!("kv cache has {} layers, asked for layer {layer}", self.k.len());
        }
        self.grow(self.len + t)?;
        self.k[layer].slice_set(&k.contiguous()?, 1, self.len)?;
        self.v[layer].slice_set(&v.contiguous()?, 1, self.len)?;
        let n = self.len + t;
        Ok((self.k[layer].narrow(1, 0, n)?, self.v[layer].narrow(1, 0, n)?))
    }

    pub(crate) fn advance(&mut self, t: usize) {
        self.len += t;
    }

    /// Roll back to the first `len` positions (later appends overwrite the rest).
    pub fn truncate(&mut self, len: usize) -> Result<()> {
        if len > self.len {
            bail!("kv cache truncate to {len} but only {} positions are cached", self.len);
        }
        self.len = len;
        Ok(())
    }

    /// A cache of `batch · n` rows where rows `r·n .. r·n+n` are copies of row `r`: the shared
    /// prefix is computed once and every branch/sample continues from it.
    pub fn fork(&self, n: usize) -> Result<Self> {
        let rows: Vec<usize> = (0..self.batch).flat_map(|r| std::iter::repeat_n(r, n)).collect();
        self.select(&rows)
    }

    /// A cache made of the given rows (repeats allowed), e.g. to keep the survivors of a search.
    pub fn select(&self, rows: &[usize]) -> Result<Self> {
        if let Some(&r) = rows.iter().find(|&&r| r >= self.batch) {
            bail!("kv cache select: row {r} out of {} rows", self.batch);
        }
        let dev = self.k.first().map(|t| t.device().clone()).unwrap_or(Device::Cpu);
        let idx = Tensor::from_vec(rows.iter().map(|&r| r as u32).collect::<Vec<_>>(), rows.len(), &dev)?;
        let cap = self.capacity;
        // One gather of whole rows (the buffer is contiguous); positions ≥ len are don't-care.
        let pick = |buf: &Tensor| buf.index_select(&idx, 0);
        Ok(Self {
            k: self.k.iter().map(pick).collect::<Result<_>>()?,
            v: self.v.iter().map(pick).collect::<Result<_>>()?,
            len: self.len,
            batch: rows.len(),
            capacity: cap,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
        })
    }
}
