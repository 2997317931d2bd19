//! The batched environment interface that agents and transports use, with Gymnasium's
//! terminated/truncated semantics, and its in-process implementation.

use crate::sim::{Sim, SimConfig, Tick};
use auv_schemas::{Action, ObservationMsg, Outcome, Pose, RewardMsg, NUM_ACTIONS};

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("expected {expected} actions, got {got}")]
    BatchSize { expected: usize, got: usize },
    #[error("action {action} for env {env} is not one of 0..=5")]
    BadAction { env: usize, action: u8 },
    #[error("env {0} was stepped before it was reset")]
    NotReset(usize),
    #[error("env index {0} is out of range")]
    Index(usize),
    #[error("transport: {0}")]
    Transport(String),
}

/// Per-environment facts of the last tick, beyond the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    pub outcome: Outcome,
    pub tick: u32,
    pub pose: Pose,
    pub r1: f64,
    pub r2: f64,
    pub r3: f64,
    pub dist_end: f64,
    /// Action-conditioned CPM (worst G per action), what scripted planners read; `None` when
    /// the configuration does not compute it.
    pub action_g: Option<[f64; NUM_ACTIONS]>,
}

/// The state of a batch after `reset` or `step`: row i belongs to environment i.
#[derive(Debug, Clone, Default)]
pub struct StepBatch {
    pub obs_len: usize,
    /// `num_envs * obs_len` values, row-major.
    pub obs: Vec<f32>,
    pub action_mask: Vec<u8>,
    pub reward: Vec<f64>,
    /// Success, collision or out of bounds: no bootstrapping.
    pub terminated: Vec<bool>,
    /// Time limit: bootstrap the value of `obs`.
    pub truncated: Vec<bool>,
    pub info: Vec<StepInfo>,
}

impl StepBatch {
    /// A batch of `n` environments that have not been reset yet.
    pub(crate) fn blank(config: &SimConfig, n: usize) -> Self {
        let obs_len = config.obs.len();
        let blank = StepInfo {
            outcome: Outcome::Running,
            tick: 0,
            pose: Pose {
                stamp: Default::default(),
                lattice: config.scene.start,
                position: [0.0; 3],
                last_action: None,
            },
            r1: 0.0,
            r2: 0.0,
            r3: 0.0,
            dist_end: 0.0,
            action_g: None,
        };
        StepBatch {
            obs_len,
            obs: vec![0.0; n * obs_len],
            action_mask: vec![0; n],
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            info: vec![blank; n],
        }
    }

    /// Writes environment `i`'s row from the messages of its last tick.
    pub(crate) fn write_row(&mut self, i: usize, tick: &Tick) {
        self.write_parts(
            i,
            tick.pose(),
            tick.ratings().and_then(|r| r.action_g),
            tick.reward(),
            tick.obs(),
        );
    }

    /// Writes environment `i`'s row from the messages that shape it (the agent peer has only
    /// these); `reward` is `None` right after a reset.
    pub(crate) fn write_parts(
        &mut self,
        i: usize,
        pose: &Pose,
        action_g: Option<[f64; NUM_ACTIONS]>,
        reward: Option<&RewardMsg>,
        obs: &ObservationMsg,
    ) {
        let l = self.obs_len;
        self.obs[i * l..(i + 1) * l].copy_from_slice(&obs.values);
        self.action_mask[i] = obs.action_mask;
        // As `Tick::outcome`.
        let outcome = reward.map(|r| r.outcome).unwrap_or(Outcome::Running);
        let (r1, r2, r3, total, dist_end) = match reward {
            Some(r) => (r.r1, r.r2, r.r3, r.total, r.dist_end),
            None => (0.0, 0.0, 0.0, 0.0, 0.0),
        };
        self.reward[i] = total;
        self.terminated[i] = outcome.is_terminal();
        self.truncated[i] = outcome.is_truncated();
        self.info[i] = StepInfo {
            outcome,
            tick: pose.stamp.tick,
            pose: *pose,
            r1,
            r2,
            r3,
            dist_end,
            action_g,
        };
    }

    pub fn obs_row(&self, i: usize) -> &[f32] {
        &self.obs[i * self.obs_len..(i + 1) * self.obs_len]
    }

    pub fn done(&self, i: usize) -> bool {
        self.terminated[i] || self.truncated[i]
    }
}

/// A batch of environments stepped together. Done environments stay done (their row keeps the
/// final observation) until [`VecEnv::reset_one`] starts a new episode there.
pub trait VecEnv {
    fn num_envs(&self) -> usize;
    fn obs_len(&self) -> usize;
    /// Resets every environment; `seeds[i]` is environment i's episode seed.
    fn reset(&mut self, seeds: &[u64]) -> Result<&StepBatch, EnvError>;
    /// Starts a new episode in environment `i` and overwrites its row.
    fn reset_one(&mut self, i: usize, seed: u64) -> Result<&StepBatch, EnvError>;
    /// Steps every environment that is not done; the actions of done ones are ignored and their
    /// rows keep the final tick.
    fn step(&mut self, actions: &[u8]) -> Result<&StepBatch, EnvError>;
    fn batch(&self) -> &StepBatch;
}

/// Environments composed in-process: direct calls, no serialisation. The speed reference.
pub struct InProcessEnv {
    config: SimConfig,
    sims: Vec<Sim>,
    episodes: Vec<u64>,
    batch: StepBatch,
    started: Vec<bool>,
}

impl InProcessEnv {
    pub fn new(config: SimConfig, num_envs: usize) -> Self {
        let graph = std::sync::Arc::new(auv_plugins::graph::from_world(&config));
        let sims = (0..num_envs)
            .map(|i| {
                Sim::from_graph(graph.clone(), i as u32)
                    .expect("the graph of a world serves the environment interface")
            })
            .collect();
        let batch = StepBatch::blank(&config, num_envs);
        Self {
            config,
            sims,
            episodes: vec![0; num_envs],
            batch,
            started: vec![false; num_envs],
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// All messages of environment `i`'s last tick.
    pub fn last_tick(&self, i: usize) -> Option<&Tick> {
        self.sims.get(i).and_then(|s| s.last())
    }
}

impl<E: VecEnv + ?Sized> VecEnv for Box<E> {
    fn num_envs(&self) -> usize {
        (**self).num_envs()
    }
    fn obs_len(&self) -> usize {
        (**self).obs_len()
    }
    fn reset(&mut self, seeds: &[u64]) -> Result<&StepBatch, EnvError> {
        (**self).reset(seeds)
    }
    fn reset_one(&mut self, i: usize, seed: u64) -> Result<&StepBatch, EnvError> {
        (**self).reset_one(i, seed)
    }
    fn step(&mut self, actions: &[u8]) -> Result<&StepBatch, EnvError> {
        (**self).step(actions)
    }
    fn batch(&self) -> &StepBatch {
        (**self).batch()
    }
}

impl VecEnv for InProcessEnv {
    fn num_envs(&self) -> usize {
        self.sims.len()
    }

    fn obs_len(&self) -> usize {
        self.batch.obs_len
    }

    fn reset(&mut self, seeds: &[u64]) -> Result<&StepBatch, EnvError> {
        if seeds.len() != self.sims.len() {
            return Err(EnvError::BatchSize {
                expected: self.sims.len(),
                got: seeds.len(),
            });
        }
        for (i, seed) in seeds.iter().enumerate() {
            self.reset_one(i, *seed)?;
        }
        Ok(&self.batch)
    }

    fn reset_one(&mut self, i: usize, seed: u64) -> Result<&StepBatch, EnvError> {
        let sim = self.sims.get_mut(i).ok_or(EnvError::Index(i))?;
        let episode = self.episodes[i];
        self.episodes[i] += 1;
        let tick = sim.reset(episode, seed);
        self.batch.write_row(i, tick);
        // A fresh episode's first row has a zero reward and no done flags.
        self.batch.reward[i] = 0.0;
        self.started[i] = true;
        Ok(&self.batch)
    }

    fn step(&mut self, actions: &[u8]) -> Result<&StepBatch, EnvError> {
        if actions.len() != self.sims.len() {
            return Err(EnvError::BatchSize {
                expected: self.sims.len(),
                got: actions.len(),
            });
        }
        for (i, &a) in actions.iter().enumerate() {
            if !self.started[i] {
                return Err(EnvError::NotReset(i));
            }
            if Action::from_index(a).is_none() {
                return Err(EnvError::BadAction { env: i, action: a });
            }
        }
        for (i, &a) in actions.iter().enumerate() {
            if self.batch.done(i) {
                continue;
            }
            let tick = self.sims[i].step(Action::from_index(a).expect("checked above"));
            self.batch.write_row(i, tick);
        }
        Ok(&self.batch)
    }

    fn batch(&self) -> &StepBatch {
        &self.batch
    }
}
