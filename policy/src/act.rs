//! From a network's six outputs to an action, as `auv-agents` does it: masked actions get the
//! logit [`MASKED_LOGIT`] (probability exactly 0), probabilities come from the log-softmax,
//! and an action is the first largest entry or a draw with one uniform number.

use auv_schemas::NUM_ACTIONS;
use rand::Rng;

/// Logit given to masked actions: `exp` underflows to exactly 0 in f32 and, unlike `-inf`,
/// `0 * logit` in an entropy stays finite.
pub const MASKED_LOGIT: f32 = -1e8;

/// Sets the entries of the actions `mask` forbids (bit `a` clear) to [`MASKED_LOGIT`].
pub fn mask_outputs(x: &mut [f32], mask: u8) {
    for (a, v) in x.iter_mut().enumerate().take(NUM_ACTIONS) {
        if mask >> a & 1 == 0 {
            *v = MASKED_LOGIT;
        }
    }
}

/// `exp(log_softmax(x))` in place, in libtorch's order: `x - max - ln(sum exp(x - max))`.
pub fn probs_from_logits(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = x.iter().map(|&v| (v - max).exp()).sum();
    let log_sum = sum.ln();
    x.iter_mut().for_each(|v| *v = (*v - max - log_sum).exp());
}

/// `softmax(x)` in place, in libtorch's order: `exp(x - max) * (1 / sum)`.
pub fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    x.iter_mut().for_each(|v| *v = (*v - max).exp());
    let inv = 1.0 / x.iter().sum::<f32>();
    x.iter_mut().for_each(|v| *v *= inv);
}

/// Samples from probabilities `p` (sums to 1) with one uniform draw `u` in [0, 1).
pub fn sample(p: &[f32], u: f32) -> usize {
    let mut acc = 0.0;
    let mut last = 0;
    for (i, &x) in p.iter().enumerate() {
        if x > 0.0 {
            acc += x;
            last = i;
            if u < acc {
                return i;
            }
        }
    }
    last
}

/// The first index of the largest entry.
pub fn argmax(p: &[f32]) -> usize {
    p.iter()
        .enumerate()
        .fold(0, |b, (i, &x)| if x > p[b] { i } else { b })
}

/// How a feed-forward policy picks among its network's six (masked) outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pick {
    Argmax,
    /// Sample from the outputs, already a softmax (TRPO's stochastic policy).
    Sample,
    /// A uniformly random allowed action with this probability, else the argmax (DQN).
    EpsGreedy(f64),
}

/// The action `pick` takes from one row of outputs, drawing from `rng` as it needs.
pub fn choose(pick: Pick, row: &[f32], mask: u8, rng: &mut impl Rng) -> usize {
    match pick {
        Pick::Argmax => argmax(row),
        Pick::Sample => sample(row, rng.random::<f32>()),
        Pick::EpsGreedy(eps) => {
            if rng.random::<f64>() < eps {
                random_allowed(mask, rng)
            } else {
                argmax(row)
            }
        }
    }
}

/// A uniformly random action among those allowed by `mask` (any action if none is).
pub fn random_allowed(mask: u8, rng: &mut impl Rng) -> usize {
    let mut allowed = [0usize; NUM_ACTIONS];
    let mut k = 0;
    for a in (0..NUM_ACTIONS).filter(|a| mask & (1 << a) != 0) {
        allowed[k] = a;
        k += 1;
    }
    if k == 0 {
        rng.random_range(0..NUM_ACTIONS)
    } else {
        allowed[rng.random_range(0..k)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_actions_get_probability_zero() {
        let mut x = [1.0f32, 2.0, 3.0, 0.5, -1.0, 0.0];
        mask_outputs(&mut x, 0b110111);
        probs_from_logits(&mut x);
        assert_eq!(x[3], 0.0);
        let z: f32 = [1.0f32, 2.0, 3.0, -1.0, 0.0].iter().map(|v| v.exp()).sum();
        assert!((x[2] - 3f32.exp() / z).abs() < 1e-6);
        assert!((x.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let mut y = [1.0f32, 2.0, 3.0, 0.5, -1.0, 0.0];
        mask_outputs(&mut y, 0b110111);
        softmax(&mut y);
        assert_eq!(y[3], 0.0);
        assert!(x.iter().zip(&y).all(|(a, b)| (a - b).abs() < 1e-6));
    }

    #[test]
    fn sampling_never_picks_zero_probability_actions() {
        let p = [0.0, 0.5, 0.0, 0.5, 0.0, 0.0];
        for k in 0..100 {
            let a = sample(&p, k as f32 / 100.0);
            assert!(a == 1 || a == 3);
        }
        assert_eq!(sample(&p, 0.9999999), 3);
        assert_eq!(argmax(&[0.1, 0.2, 0.7, 0.0, 0.0, 0.0]), 2);
        // Ties go to the first.
        assert_eq!(argmax(&[0.3, 0.7, 0.7, 0.0, 0.0, 0.0]), 1);
    }

    #[test]
    fn random_allowed_respects_the_mask() {
        let mut rng = auv_plugins::seed::rng(3, auv_plugins::seed::Stream::Policy);
        let mut seen = [0; NUM_ACTIONS];
        for _ in 0..200 {
            seen[random_allowed(0b001010, &mut rng)] += 1;
        }
        assert_eq!(seen[0] + seen[2] + seen[4] + seen[5], 0);
        assert!(seen[1] > 50 && seen[3] > 50, "{seen:?}");
    }
}

/// One sampling stream per environment, restarted from each episode's seed
/// (`seed::rng(seed, Stream::Policy)`); an environment not begun yet draws from seed 0.
#[derive(Debug, Clone, Default)]
pub struct EpisodeRngs(Vec<rand_chacha::ChaCha8Rng>);

impl EpisodeRngs {
    /// `n` environments, none begun.
    pub fn new(n: usize) -> Self {
        let mut r = Self::default();
        r.grow(n);
        r
    }

    /// At least `n` environments; the ones added are not begun.
    pub fn grow(&mut self, n: usize) {
        use auv_plugins::seed::{rng, Stream};
        if self.0.len() < n {
            self.0.resize_with(n, || rng(0, Stream::Policy));
        }
    }

    /// Environment `env` starts an episode from `seed` (growing to hold it).
    pub fn begin(&mut self, env: usize, seed: u64) {
        self.grow(env + 1);
        self.0[env] = auv_plugins::seed::rng(seed, auv_plugins::seed::Stream::Policy);
    }

    /// The stream of environment `env`, which must exist.
    pub fn get(&mut self, env: usize) -> &mut rand_chacha::ChaCha8Rng {
        &mut self.0[env]
    }
}
