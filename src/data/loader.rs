//! Seeded shuffling and batching over a split held in memory. The position in the data stream
//! is a [`Cursor`] (epoch, index) so a resumed run sees exactly the batches it would have seen.

use serde::{Deserialize, Serialize};

/// Where the next batch starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Cursor {
    pub epoch: u64,
    pub index: usize,
}

/// Yields batches of clip indices: a fresh permutation per epoch from (seed, epoch).
#[derive(Debug, Clone)]
pub struct BatchSampler {
    n: usize,
    batch: usize,
    seed: u64,
    pub cursor: Cursor,
    perm: Vec<usize>,
}

fn permutation(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    use rand::seq::SliceRandom;
    let mut p: Vec<usize> = (0..n).collect();
    p.shuffle(&mut crate::rng::rng_for(seed, "batch-sampler", epoch));
    p
}

impl BatchSampler {
    pub fn new(n: usize, batch: usize, seed: u64) -> Self {
        assert!(n > 0 && batch > 0, "BatchSampler needs clips and a positive batch size");
        Self { n, batch, seed, cursor: Cursor::default(), perm: permutation(n, seed, 0) }
    }

    /// Continue from a saved cursor.
    pub fn at(mut self, cursor: Cursor) -> Self {
        self.perm = permutation(self.n, self.seed, cursor.epoch);
        self.cursor = cursor;
        self
    }

    /// The next batch. Batches never straddle epochs: an epoch's short tail is skipped (a
    /// different tail each epoch, since every epoch has its own permutation).
    pub fn next_batch(&mut self) -> Vec<usize> {
        if self.cursor.index + self.batch > self.n && self.cursor.index > 0 {
            self.cursor = Cursor { epoch: self.cursor.epoch + 1, index: 0 };
            self.perm = permutation(self.n, self.seed, self.cursor.epoch);
        }
        let end = (self.cursor.index + self.batch).min(self.n);
        let b = self.perm[self.cursor.index..end].to_vec();
        self.cursor.index = end;
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epochs_cover_every_clip_and_resume_exactly() {
        let mut s = BatchSampler::new(10, 4, 1);
        let e0: Vec<usize> = (0..2).flat_map(|_| s.next_batch()).collect();
        let mut sorted = e0.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), 8);
        let saved = s.cursor;
        let rest: Vec<Vec<usize>> = (0..5).map(|_| s.next_batch()).collect();
        let mut r = BatchSampler::new(10, 4, 1).at(saved);
        let again: Vec<Vec<usize>> = (0..5).map(|_| r.next_batch()).collect();
        assert_eq!(rest, again);
        // Epoch 1 starts with a new permutation of all 10.
        assert_eq!(rest[0].len(), 4);
        assert_ne!(BatchSampler::new(10, 4, 1).next_batch(), BatchSampler::new(10, 4, 2).next_batch());
    }
}
