//! Checkpoints as evaluation policies ([`auv_bridge::eval::Policy`]), choosing exactly as
//! `auv-agents` does: PPO takes the argmax of the masked probabilities or samples them;
//! DQN takes the argmax of its masked Q-values, or is ε-greedy at its final ε; TRPO takes
//! the argmax of its masked logits or samples their softmax. Sampling is seeded per episode
//! (`auv_plugins::seed::rng(seed, Stream::Policy)`).

pub use crate::act::Pick;
use crate::act::{argmax, choose, mask_outputs, probs_from_logits, sample, softmax, EpisodeRngs};
use crate::arch::{Algo, Arch};
use crate::checkpoint::{resolve, AnyMeta, WEIGHTS};
use crate::error::{PolicyError, Result};
use crate::net::{FeedForwardNet, FeedForwardScratch, RecurrentNet, RecurrentState};
use crate::normalize::RunningMeanStd;
use crate::weights::Weights;
use auv_bridge::env::StepBatch;
use auv_bridge::eval::Policy;
use auv_schemas::NUM_ACTIONS;
use rand::Rng;
use std::path::{Path, PathBuf};

/// A checkpoint's network, loaded.
pub enum Network {
    Recurrent(RecurrentNet),
    FeedForward(FeedForwardNet),
}

/// A checkpoint directory (`meta.json` and `model.safetensors`), loaded without libtorch.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub meta: AnyMeta,
    pub arch: Arch,
    pub net: Network,
}

impl Checkpoint {
    /// Loads the checkpoint at `path`, a checkpoint or a run directory
    /// ([`crate::checkpoint::resolve`]).
    pub fn load(path: &Path) -> Result<Self> {
        let dir = resolve(path)?;
        let (meta_path, meta) = AnyMeta::parse(&dir)?;
        let arch = Arch::of(&meta).map_err(|msg| PolicyError::Meta {
            path: meta_path,
            msg,
        })?;
        let weights = Weights::read(&dir.join(WEIGHTS))?;
        let net = match arch.algo {
            Algo::Ppo => Network::Recurrent(RecurrentNet::load(&arch, &weights)?),
            Algo::Dqn => Network::FeedForward(FeedForwardNet::load(&arch, &weights, "q")?),
            Algo::Trpo => Network::FeedForward(FeedForwardNet::load(&arch, &weights, "pi")?),
        };
        Ok(Self {
            dir,
            meta,
            arch,
            net,
        })
    }

    /// The evaluation policy for `num_envs` environments: the best action, or with
    /// `stochastic` each algorithm's exploring choice.
    pub fn into_policy(self, num_envs: usize, stochastic: bool) -> Box<dyn Policy + Send> {
        match self.net {
            Network::Recurrent(net) => Box::new(RecurrentPolicy::new(
                net,
                self.arch.obs_norm,
                self.arch.obs_clip,
                num_envs,
                stochastic,
            )),
            Network::FeedForward(net) => {
                let pick = match (self.arch.algo, stochastic) {
                    (_, false) => Pick::Argmax,
                    (Algo::Dqn, true) => Pick::EpsGreedy(self.arch.eps_end),
                    (_, true) => Pick::Sample,
                };
                Box::new(FeedForwardPolicy::new(net, pick))
            }
        }
    }
}

/// A PPO checkpoint as a policy: keeps each environment's LSTM state across steps and zeroes
/// it at [`Policy::begin`].
pub struct RecurrentPolicy {
    net: RecurrentNet,
    obs_norm: Option<RunningMeanStd>,
    obs_clip: f64,
    state: RecurrentState,
    starts: Vec<bool>,
    stochastic: bool,
    rngs: EpisodeRngs,
    obs: Vec<f32>,
    probs: Vec<f32>,
}

impl RecurrentPolicy {
    pub fn new(
        net: RecurrentNet,
        obs_norm: Option<RunningMeanStd>,
        obs_clip: f64,
        num_envs: usize,
        stochastic: bool,
    ) -> Self {
        let state = net.state(num_envs);
        let obs = vec![0.0; num_envs * net.obs_len()];
        Self {
            net,
            obs_norm,
            obs_clip,
            state,
            starts: vec![true; num_envs],
            stochastic,
            rngs: EpisodeRngs::new(num_envs),
            obs,
            probs: vec![0.0; num_envs * NUM_ACTIONS],
        }
    }

    /// Action probabilities of the last [`Policy::act`], `n * 6`.
    pub fn probs(&self) -> &[f32] {
        &self.probs
    }

    /// One step of every environment: normalises `obs` (`n * obs_len`), resets the rows that
    /// began an episode, and leaves the masked probabilities in [`RecurrentPolicy::probs`].
    ///
    /// # Panics
    /// If `obs` or `masks` hold fewer rows than the policy has environments.
    pub fn step(&mut self, obs: &[f32], masks: &[u8]) {
        let (n, l) = (self.starts.len(), self.net.obs_len());
        for (row, s) in self.starts.iter_mut().enumerate() {
            if std::mem::take(s) {
                self.state.reset(row);
            }
        }
        self.obs.copy_from_slice(&obs[..n * l]);
        if let Some(norm) = &self.obs_norm {
            for row in self.obs.chunks_exact_mut(l) {
                norm.apply(row, self.obs_clip);
            }
        }
        self.net
            .step(&self.obs, &mut self.state, &mut self.probs, None);
        for (p, &m) in self.probs.chunks_exact_mut(NUM_ACTIONS).zip(masks) {
            mask_outputs(p, m);
            probs_from_logits(p);
        }
    }

    /// Rebuilds the per-environment parts for `n` environments, all starting an episode.
    fn resize(&mut self, n: usize) {
        self.state = self.net.state(n);
        self.starts = vec![true; n];
        self.rngs = EpisodeRngs::new(n);
        self.obs = vec![0.0; n * self.net.obs_len()];
        self.probs = vec![0.0; n * NUM_ACTIONS];
    }
}

impl Policy for RecurrentPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        if env < self.starts.len() {
            self.starts[env] = true;
            self.rngs.begin(env, seed);
        }
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        let l = self.net.obs_len();
        let n = self
            .starts
            .len()
            .min(actions.len())
            .min(batch.action_mask.len())
            .min(batch.obs.len() / l.max(1));
        if n != self.starts.len() {
            // A batch of another size than the policy was built for: start from zero state.
            self.resize(n);
        }
        self.step(&batch.obs, &batch.action_mask);
        for (i, (p, a)) in self
            .probs
            .chunks_exact(NUM_ACTIONS)
            .zip(actions.iter_mut())
            .enumerate()
        {
            let choice = if self.stochastic {
                sample(p, self.rngs.get(i).random::<f32>())
            } else {
                argmax(p)
            };
            *a = choice as u8;
        }
    }
}

/// A DQN or TRPO checkpoint as a policy: one forward per batch; masked actions are never
/// chosen.
pub struct FeedForwardPolicy {
    net: FeedForwardNet,
    pick: Pick,
    rngs: EpisodeRngs,
    scratch: FeedForwardScratch,
    rows: usize,
    out: Vec<f32>,
}

impl FeedForwardPolicy {
    pub fn new(net: FeedForwardNet, pick: Pick) -> Self {
        let scratch = net.scratch(0);
        Self {
            net,
            pick,
            rngs: EpisodeRngs::default(),
            scratch,
            rows: 0,
            out: Vec::new(),
        }
    }

    /// The masked outputs of the last [`Policy::act`] (softmax probabilities with
    /// [`Pick::Sample`]), `n * 6`.
    pub fn outputs(&self) -> &[f32] {
        &self.out
    }

    /// The masked outputs of `n` rows of `obs`, into [`FeedForwardPolicy::outputs`].
    ///
    /// # Panics
    /// If `obs` or `masks` hold fewer than `n` rows.
    pub fn forward(&mut self, obs: &[f32], masks: &[u8], n: usize) {
        if n > self.rows {
            self.scratch = self.net.scratch(n);
            self.rows = n;
        }
        self.out.resize(n * NUM_ACTIONS, 0.0);
        self.net.forward(obs, n, &mut self.scratch, &mut self.out);
        for (y, &m) in self.out.chunks_exact_mut(NUM_ACTIONS).zip(masks) {
            mask_outputs(y, m);
            if self.pick == Pick::Sample {
                softmax(y);
            }
        }
    }
}

impl Policy for FeedForwardPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        self.rngs.begin(env, seed);
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        let n = actions
            .len()
            .min(batch.action_mask.len())
            .min(batch.obs.len() / self.net.obs_len().max(1));
        if n == 0 {
            return;
        }
        self.rngs.grow(n);
        self.forward(&batch.obs, &batch.action_mask, n);
        for (i, row) in self.out.chunks_exact(NUM_ACTIONS).enumerate() {
            actions[i] = choose(self.pick, row, batch.action_mask[i], self.rngs.get(i)) as u8;
        }
    }
}
