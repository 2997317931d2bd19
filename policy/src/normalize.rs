//! Running statistics for observation and reward normalisation, saved with checkpoints.

use serde::{Deserialize, Serialize};

/// Mean and variance over a stream of vectors (parallel Welford update, as in SB3/CleanRL).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Adds a batch of rows, `data.len()` a multiple of `dim`.
    pub fn update(&mut self, data: &[f32]) {
        let d = self.dim();
        let n = data.len() / d;
        if n == 0 {
            return;
        }
        let mut bmean = vec![0.0; d];
        for row in data.chunks_exact(d) {
            for (m, x) in bmean.iter_mut().zip(row) {
                *m += *x as f64;
            }
        }
        bmean.iter_mut().for_each(|m| *m /= n as f64);
        let mut bvar = vec![0.0; d];
        for row in data.chunks_exact(d) {
            for ((v, x), m) in bvar.iter_mut().zip(row).zip(&bmean) {
                *v += (*x as f64 - m).powi(2);
            }
        }
        bvar.iter_mut().for_each(|v| *v /= n as f64);
        let (ca, cb) = (self.count, n as f64);
        let tot = ca + cb;
        for i in 0..d {
            let delta = bmean[i] - self.mean[i];
            let m2 = self.var[i] * ca + bvar[i] * cb + delta * delta * ca * cb / tot;
            self.mean[i] += delta * cb / tot;
            self.var[i] = m2 / tot;
        }
        self.count = tot;
    }

    /// Normalises `row` in place and clips to `[-clip, clip]`.
    pub fn apply(&self, row: &mut [f32], clip: f64) {
        for ((x, m), v) in row.iter_mut().zip(&self.mean).zip(&self.var) {
            *x = ((*x as f64 - m) / (v + 1e-8).sqrt()).clamp(-clip, clip) as f32;
        }
    }
}

/// Scales rewards by the running std of the discounted return, per environment
/// (CleanRL's NormalizeReward; no mean is subtracted, so signs are kept).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardScaler {
    pub stats: RunningMeanStd,
    pub returns: Vec<f64>,
    pub gamma: f64,
}

impl RewardScaler {
    pub fn new(envs: usize, gamma: f64) -> Self {
        Self {
            stats: RunningMeanStd::new(1),
            returns: vec![0.0; envs],
            gamma,
        }
    }

    /// Updates with one step's rewards and returns the scaled ones. `done[i]` resets env i.
    pub fn scale(&mut self, rewards: &[f64], done: &[bool], clip: f64) -> Vec<f64> {
        if self.returns.len() != rewards.len() {
            self.returns = vec![0.0; rewards.len()];
        }
        let ret: Vec<f32> = self
            .returns
            .iter_mut()
            .zip(rewards)
            .map(|(g, r)| {
                *g = *g * self.gamma + r;
                *g as f32
            })
            .collect();
        self.stats.update(&ret);
        let std = (self.stats.var[0] + 1e-8).sqrt();
        for (g, d) in self.returns.iter_mut().zip(done) {
            if *d {
                *g = 0.0;
            }
        }
        rewards
            .iter()
            .map(|r| (r / std).clamp(-clip, clip))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_stats_match_a_direct_computation() {
        let mut s = RunningMeanStd::new(2);
        let data: Vec<f32> = (0..100)
            .flat_map(|i| [i as f32, 2.0 * i as f32 + 1.0])
            .collect();
        s.update(&data[..60]);
        s.update(&data[60..]);
        assert!((s.mean[0] - 49.5).abs() < 1e-3 && (s.mean[1] - 100.0).abs() < 1e-3);
        let var0 = (0..100).map(|i| (i as f64 - 49.5).powi(2)).sum::<f64>() / 100.0;
        assert!((s.var[0] - var0).abs() / var0 < 1e-3);
        let mut row = [49.5f32, 100.0];
        s.apply(&mut row, 5.0);
        assert!(row[0].abs() < 1e-3 && row[1].abs() < 1e-3);
    }
}
