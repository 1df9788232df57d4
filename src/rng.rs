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

/// The exact position of an [`Rng`], for checkpoints: restoring it continues the same stream.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    /// The 32-byte key, hex.
    pub seed: String,
    pub stream: u64,
    /// Word position (u128 as a decimal string: JSON numbers cannot hold it).
    pub word_pos: String,
}

impl RngState {
    pub fn capture(rng: &Rng) -> Self {
        RngState {
            seed: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> anyhow::Result<Rng> {
        anyhow::ensure!(self.seed.len() == 64, "rng state: seed must be 64 hex digits");
        let mut key = [0u8; 32];
        for (i, k) in key.iter_mut().enumerate() {
            *k = u8::from_str_radix(&self.seed[2 * i..2 * i + 2], 16)
                .map_err(|e| anyhow::anyhow!("rng state: seed: {e}"))?;
        }
        let mut r = Rng::from_seed(key);
        r.set_stream(self.stream);
        r.set_word_pos(self.word_pos.parse().map_err(|e| anyhow::anyhow!("rng state: word_pos: {e}"))?);
        Ok(r)
    }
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

    #[test]
    fn rng_state_round_trip_continues_stream() {
        let mut r = rng_for(3, "train", 0);
        for _ in 0..17 {
            let _: u32 = r.random();
        }
        let st = RngState::capture(&r);
        let json = serde_json::to_string(&st).unwrap();
        let mut back = serde_json::from_str::<RngState>(&json).unwrap().restore().unwrap();
        for _ in 0..100 {
            assert_eq!(r.random::<u64>(), back.random::<u64>());
        }
    }
}
