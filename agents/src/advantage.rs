//! Advantages and returns, shared by PPO, TRPO and the demonstrations' value targets: GAE(λ)
//! over one trajectory ([`gae`]) or over a rollout of many environments laid out in rows
//! `t * envs + e` ([`Transitions::gae`]), and plain discounted returns ([`discounted_returns`]).

/// GAE(λ) over one environment's trajectory of `T` steps.
///
/// Step t ends an episode if `terminated[t]` (no bootstrap) or `truncated[t]` (bootstrap with
/// `trunc_value[t]`, the value of the final observation). `last_value` is the value of the
/// observation after the last step (used when step `T-1` does not end an episode).
/// Returns (advantages, returns = advantages + values).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    trunc_value: &[f32],
    last_value: f32,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let t_len = rewards.len();
    let mut adv = vec![0.0; t_len];
    let mut next_adv = 0.0;
    for t in (0..t_len).rev() {
        let next_value = if t + 1 < t_len {
            values[t + 1]
        } else {
            last_value
        };
        let (delta, carry) = if terminated[t] {
            (rewards[t] - values[t], 0.0)
        } else if truncated[t] {
            (rewards[t] + gamma * trunc_value[t] - values[t], 0.0)
        } else {
            (
                rewards[t] + gamma * next_value - values[t],
                gamma * lambda * next_adv,
            )
        };
        adv[t] = delta + carry;
        next_adv = adv[t];
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// What GAE reads of a rollout of `envs = last_value.len()` environments, row `t * envs + e`.
#[derive(Debug, Clone, Default)]
pub struct Transitions {
    pub values: Vec<f32>,
    /// Rewards as learned from (scaled).
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Value of the final observation of a truncated step (else 0).
    pub trunc_value: Vec<f32>,
    /// Value of the observation after the last step, per env.
    pub last_value: Vec<f32>,
}

impl Transitions {
    /// Room for `steps` steps of `envs` environments.
    pub fn with_capacity(steps: usize, envs: usize) -> Self {
        let n = steps * envs;
        Self {
            values: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            trunc_value: vec![0.0; n],
            last_value: vec![0.0; envs],
        }
    }

    /// [`gae`] per environment; (advantages, returns) in the rollout's row order.
    pub fn gae(&self, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
        let envs = self.last_value.len();
        let steps = self.rewards.len() / envs.max(1);
        let mut adv = vec![0.0f32; steps * envs];
        let mut ret = vec![0.0f32; steps * envs];
        for e in 0..envs {
            let col = |v: &[f32]| (0..steps).map(|s| v[s * envs + e]).collect::<Vec<_>>();
            let colb = |v: &[bool]| (0..steps).map(|s| v[s * envs + e]).collect::<Vec<_>>();
            let (a, r) = gae(
                &col(&self.rewards),
                &col(&self.values),
                &colb(&self.terminated),
                &colb(&self.truncated),
                &col(&self.trunc_value),
                self.last_value[e],
                gamma,
                lambda,
            );
            for s in 0..steps {
                adv[s * envs + e] = a[s];
                ret[s * envs + e] = r[s];
            }
        }
        (adv, ret)
    }
}

/// The discounted return from every step of one episode, of rewards multiplied by `scale`.
pub fn discounted_returns(rewards: &[f64], scale: f64, gamma: f64) -> Vec<f32> {
    let mut ret = vec![0f32; rewards.len()];
    let mut g = 0.0;
    for t in (0..ret.len()).rev() {
        g = rewards[t] * scale + gamma * g;
        ret[t] = g as f32;
    }
    ret
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_bootstraps_truncation_but_not_termination() {
        let (g, l) = (0.9f32, 0.5f32);
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 1.0, 1.5];
        // Terminated at t=1: t=1 has no bootstrap, t=2 is a new episode bootstrapping last_value.
        let (a, ret) = gae(
            &r,
            &v,
            &[false, true, false],
            &[false; 3],
            &[0.0; 3],
            4.0,
            g,
            l,
        );
        let a2 = 3.0 + 0.9 * 4.0 - 1.5;
        let a1 = 2.0 - 1.0;
        let a0 = (1.0 + 0.9 * 1.0 - 0.5) + 0.9 * 0.5 * a1;
        for (x, y) in a.iter().zip([a0, a1, a2]) {
            assert!((x - y).abs() < 1e-6, "{a:?}");
        }
        assert!((ret[1] - 2.0).abs() < 1e-6);
        // Truncated at t=1 with final-observation value 10: bootstrapped, still not carried over.
        let (a, _) = gae(
            &r,
            &v,
            &[false; 3],
            &[false, true, false],
            &[0.0, 10.0, 0.0],
            4.0,
            g,
            l,
        );
        let a1t = 2.0 + 0.9 * 10.0 - 1.0;
        let a0t = (1.0 + 0.9 * 1.0 - 0.5) + 0.9 * 0.5 * a1t;
        assert!(
            (a[1] - a1t).abs() < 1e-5 && (a[0] - a0t).abs() < 1e-5 && (a[2] - a2).abs() < 1e-6,
            "{a:?}"
        );
        // No episode end: plain GAE through to last_value.
        let (a, _) = gae(&r, &v, &[false; 3], &[false; 3], &[0.0; 3], 4.0, g, l);
        let b1 = 2.0 + 0.9 * 1.5 - 1.0 + 0.45 * a2;
        assert!((a[1] - b1).abs() < 1e-5);
    }

    #[test]
    fn rows_are_gae_per_environment_column() {
        // Two envs, three steps; env 1 terminates at t = 0.
        let t = Transitions {
            values: vec![0.5, 0.1, 1.0, 0.2, 1.5, 0.3],
            rewards: vec![1.0, 5.0, 2.0, 6.0, 3.0, 7.0],
            terminated: vec![false, true, false, false, false, false],
            truncated: vec![false; 6],
            trunc_value: vec![0.0; 6],
            last_value: vec![4.0, 8.0],
        };
        let (adv, ret) = t.gae(0.9, 0.5);
        let (a0, _) = gae(
            &[1.0, 2.0, 3.0],
            &[0.5, 1.0, 1.5],
            &[false; 3],
            &[false; 3],
            &[0.0; 3],
            4.0,
            0.9,
            0.5,
        );
        let (a1, r1) = gae(
            &[5.0, 6.0, 7.0],
            &[0.1, 0.2, 0.3],
            &[true, false, false],
            &[false; 3],
            &[0.0; 3],
            8.0,
            0.9,
            0.5,
        );
        assert_eq!(adv, [a0[0], a1[0], a0[1], a1[1], a0[2], a1[2]]);
        assert_eq!([ret[1], ret[3], ret[5]], [r1[0], r1[1], r1[2]]);
    }

    #[test]
    fn discounted_returns_sum_later_rewards() {
        let r = discounted_returns(&[1.0, 2.0, 4.0], 0.5, 0.5);
        assert_eq!(r, [0.5 + 0.5 * (1.0 + 0.5 * 2.0), 1.0 + 0.5 * 2.0, 2.0]);
    }
}
