//! An environment made slow on purpose, standing for a heavy simulator or a vehicle in the
//! loop: each environment's step takes at least a fixed time.

use auv_bridge::env::{EnvError, StepBatch, VecEnv};
use std::time::{Duration, Instant};

/// `inner`, where stepping `n` environments that are still running takes at least `n *
/// delay` (the environments of one host step one after another, as a simulator's would).
pub struct SlowEnv {
    inner: Box<dyn VecEnv>,
    delay: Duration,
}

impl SlowEnv {
    pub fn new(inner: Box<dyn VecEnv>, delay: Duration) -> Self {
        Self { inner, delay }
    }

    /// `inner` itself when `delay` is zero.
    pub fn wrap(inner: Box<dyn VecEnv>, delay: Duration) -> Box<dyn VecEnv> {
        if delay.is_zero() {
            inner
        } else {
            Box::new(Self::new(inner, delay))
        }
    }
}

impl VecEnv for SlowEnv {
    fn num_envs(&self) -> usize {
        self.inner.num_envs()
    }
    fn obs_len(&self) -> usize {
        self.inner.obs_len()
    }
    fn reset(&mut self, seeds: &[u64]) -> Result<&StepBatch, EnvError> {
        self.inner.reset(seeds)
    }
    fn reset_one(&mut self, i: usize, seed: u64) -> Result<&StepBatch, EnvError> {
        self.inner.reset_one(i, seed)
    }
    fn step(&mut self, actions: &[u8]) -> Result<&StepBatch, EnvError> {
        let b = self.inner.num_envs();
        let running = (0..b).filter(|&i| !self.inner.batch().done(i)).count();
        let until = Instant::now() + self.delay * running as u32;
        self.inner.step(actions)?;
        let left = until.saturating_duration_since(Instant::now());
        if !left.is_zero() {
            std::thread::sleep(left);
        }
        Ok(self.inner.batch())
    }
    fn batch(&self) -> &StepBatch {
        self.inner.batch()
    }
}
