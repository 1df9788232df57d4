//! Seeded randomness. Every random stream is derived from (master seed, stream name, index), so
//! results do not depend on thread scheduling or on how work is split.
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The RNG used everywhere in lcdrive.
pub type Rng = ChaCha8Rng;

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// FNV-1a of a stream name: stable across platforms and Rust versions.
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// A seed for item `index` of stream `stream` under master seed `seed`.
pub fn derive_seed(seed: u64, stream: &str, index: u64) -> u64 {
    splitmix64(splitmix64(seed ^ fnv1a(stream)) ^ splitmix64(index.wrapping_add(1)))
}

/// An independent RNG for item `index` of stream `stream`.
pub fn rng_for(seed: u64, stream: &str, index: u64) -> Rng {
    Rng::seed_from_u64(derive_seed(seed, stream, index))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng as _;

    #[test]
    fn streams_are_independent_and_reproducible() {
        let a: u64 = rng_for(1, "synth", 0).random();
        let b: u64 = rng_for(1, "synth", 0).random();
        let c: u64 = rng_for(1, "synth", 1).random();
        let d: u64 = rng_for(1, "codebook", 0).random();
        let e: u64 = rng_for(2, "synth", 0).random();
        assert_eq!(a, b);
        assert!(a != c && a != d && a != e && c != d);
    }
}
