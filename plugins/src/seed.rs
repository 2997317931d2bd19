//! Seed derivation. Every random draw of the simulation comes from a stream derived here from an
//! explicit seed, so the same seed gives the same episode on any transport and any batch layout.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser: a bijective, well-mixed map of 64-bit integers.
pub const fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of episode `index` of a run with base seed `base` (evaluation, training workers).
pub const fn episode_seed(base: u64, index: u64) -> u64 {
    mix(mix(base) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03))
}

/// Independent random streams of one episode, one per consumer.
#[derive(Clone, Copy, Debug)]
#[repr(u64)]
pub enum Stream {
    Scene = 1,
    Phase = 2,
    Sonar = 3,
    Policy = 4,
    /// The sonar's parameters of an episode, when they are randomised.
    SonarParams = 5,
}

/// The RNG of one stream of one episode.
pub fn rng(episode_seed: u64, stream: Stream) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(episode_seed ^ mix(stream as u64)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = rng(42, Stream::Scene).random();
        assert_eq!(a, rng(42, Stream::Scene).random::<u64>());
        assert_ne!(a, rng(42, Stream::Sonar).random::<u64>());
        assert_ne!(a, rng(43, Stream::Scene).random::<u64>());
        assert_ne!(episode_seed(1, 0), episode_seed(1, 1));
        assert_ne!(episode_seed(1, 0), episode_seed(2, 0));
    }
}
