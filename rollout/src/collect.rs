//! Rollout collection with the plain-Rust policy.
//!
//! A [`Collector`] steps a batch of environments with one [`Snapshot`] of the policy and
//! returns a [`Shard`]: what each environment saw and did, with the LSTM state at each
//! sequence start. Every per-environment quantity is computed row by row (the plain-Rust
//! forward pass gives the same bits at any batch size), every random draw comes from the
//! environment's own streams, and episode seeds follow from the run seed, the environment's
//! global index and the update in which the episode begins ([`train_episode_seed`]). So a
//! collector that hosts environments `4..8` of a run produces exactly the columns `4..8` of
//! what one collector hosting all of them would: the learner in process and the workers of a
//! distributed run train the same bytes.

use crate::sequences::sequences;
use crate::shard::{EpisodeEnd, SeqState, Shard};
use auv_bridge::env::{EnvError, VecEnv};
use auv_plugins::seed::{episode_seed, mix};
use auv_policy::act::{mask_outputs, probs_from_logits, sample, EpisodeRngs};
use auv_policy::net::{RecurrentNet, RecurrentState};
use auv_policy::normalize::RunningMeanStd;
use auv_policy::weights::Weights;
use auv_policy::Arch;
use auv_schemas::NUM_ACTIONS;
use rand::Rng;

/// The seed of the `k`-th training episode that environment `env` begins during update
/// `update` of a run with `seed`. It depends on nothing a worker does not know, so any host of
/// the environment starts the same episode.
pub fn train_episode_seed(seed: u64, env: u32, update: u64, k: u64) -> u64 {
    let run = mix(seed ^ 0x7472_6169_6e5f_7365);
    episode_seed(mix(mix(run ^ (env as u64 + 1)) ^ update), k)
}

/// The policy of one weight version: the network and the observation statistics it acts with.
pub struct Snapshot {
    pub version: u64,
    pub net: RecurrentNet,
    pub obs_norm: Option<RunningMeanStd>,
    pub obs_clip: f64,
    layers: usize,
    hidden: usize,
}

impl Snapshot {
    /// The network `arch` describes, with the weights `w`; `arch.obs_norm` normalises.
    pub fn new(arch: &Arch, w: &Weights, version: u64) -> auv_policy::Result<Self> {
        Ok(Self {
            version,
            net: RecurrentNet::load(arch, w)?,
            obs_norm: arch.obs_norm.clone(),
            obs_clip: arch.obs_clip,
            layers: arch.state_layers(),
            hidden: arch.lstm_hidden,
        })
    }

    fn normalise(&self, row: &mut [f32]) {
        if let Some(n) = &self.obs_norm {
            n.apply(row, self.obs_clip);
        }
    }
}

/// A batch of environments with their episodes in progress, collecting rollouts.
pub struct Collector {
    env: Box<dyn VecEnv>,
    first_env: u32,
    seed: u64,
    state: Option<RecurrentState>,
    /// Environment `i` begins an episode at its next step.
    starts: Vec<bool>,
    ret: Vec<f64>,
    ep_seed: Vec<u64>,
    rngs: EpisodeRngs,
    /// The update in which each environment last began an episode, and how many it began then.
    begun_in: Vec<(u64, u64)>,
    begun: u32,
}

impl Collector {
    /// Hosts `env`, whose environment 0 is environment `first_env` of the run.
    pub fn new(env: Box<dyn VecEnv>, first_env: u32, seed: u64) -> Self {
        let b = env.num_envs();
        Self {
            env,
            first_env,
            seed,
            state: None,
            starts: vec![true; b],
            ret: vec![0.0; b],
            ep_seed: vec![0; b],
            rngs: EpisodeRngs::new(b),
            begun_in: vec![(u64::MAX, 0); b],
            begun: 0,
        }
    }

    pub fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    pub fn first_env(&self) -> u32 {
        self.first_env
    }

    /// The environments become `first_env..` of the run (call [`Collector::reset`] next).
    pub fn set_first_env(&mut self, first_env: u32) {
        self.first_env = first_env;
    }

    /// Every environment begins a fresh episode, seeded as begun in `update`.
    pub fn reset(&mut self, update: u64) -> Result<(), EnvError> {
        (0..self.num_envs()).try_for_each(|i| self.begin(i, update))
    }

    fn begin(&mut self, i: usize, update: u64) -> Result<(), EnvError> {
        let (u, k) = &mut self.begun_in[i];
        if *u != update {
            (*u, *k) = (update, 0);
        }
        let s = train_episode_seed(self.seed, self.first_env + i as u32, update, *k);
        *k += 1;
        self.env.reset_one(i, s)?;
        self.ep_seed[i] = s;
        self.ret[i] = 0.0;
        self.rngs.begin(i, s);
        self.starts[i] = true;
        self.begun += 1;
        Ok(())
    }

    /// Steps every environment `steps` times with `snap`, during update `update`; `seq_len`
    /// is the update's sequence length (the LSTM state is kept at each sequence start).
    pub fn collect(
        &mut self,
        snap: &Snapshot,
        update: u64,
        steps: usize,
        seq_len: usize,
    ) -> Result<Shard, EnvError> {
        let (b, l) = (self.env.num_envs(), self.env.obs_len());
        let width = snap.layers * snap.hidden;
        if self
            .state
            .as_ref()
            .is_none_or(|s| s.hc().0.len() != width * b)
        {
            self.state = Some(snap.net.state(b));
        }
        let rows = steps * b;
        let mut sh = Shard {
            version: snap.version,
            first_env: self.first_env,
            envs: b as u32,
            steps: steps as u32,
            obs_len: l as u32,
            layers: snap.layers as u32,
            hidden: snap.hidden as u32,
            episode_seeds: self.ep_seed.clone(),
            obs: Vec::with_capacity(rows * l),
            mask: Vec::with_capacity(rows),
            actions: Vec::with_capacity(rows),
            logp: Vec::with_capacity(rows),
            values: Vec::with_capacity(rows),
            rewards: Vec::with_capacity(rows),
            terminated: Vec::with_capacity(rows),
            truncated: Vec::with_capacity(rows),
            trunc_value: vec![0.0; rows],
            starts: Vec::with_capacity(rows),
            ..Shard::default()
        };
        let (mut hs, mut cs) = (
            Vec::with_capacity(rows * width),
            Vec::with_capacity(rows * width),
        );
        let mut obs = vec![0f32; b * l];
        let mut masks = vec![0u8; b];
        let mut out = vec![0f32; b * NUM_ACTIONS];
        let mut values = vec![0f32; b];
        let mut actions = vec![0u8; b];
        let (mut trunc, mut ended) = (Vec::with_capacity(b), Vec::with_capacity(b));
        for t in 0..steps {
            let batch = self.env.batch();
            sh.obs.extend_from_slice(&batch.obs[..b * l]);
            sh.mask.extend_from_slice(&batch.action_mask[..b]);
            obs.copy_from_slice(&batch.obs[..b * l]);
            masks.copy_from_slice(&batch.action_mask[..b]);
            obs.chunks_exact_mut(l).for_each(|r| snap.normalise(r));
            let state = self.state.as_mut().expect("sized above");
            for (i, s) in self.starts.iter_mut().enumerate() {
                if *s {
                    state.reset(i);
                }
            }
            sh.starts.extend_from_slice(&self.starts);
            self.starts.fill(false);
            let (h, c) = state.hc();
            hs.extend_from_slice(h);
            cs.extend_from_slice(c);
            snap.net.step(&obs, state, &mut out, Some(&mut values));
            for i in 0..b {
                let p = &mut out[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
                mask_outputs(p, masks[i]);
                probs_from_logits(p);
                let a = sample(p, self.rngs.get(i).random::<f32>());
                actions[i] = a as u8;
                sh.logp.push(p[a].max(1e-30).ln());
            }
            sh.actions.extend_from_slice(&actions);
            sh.values.extend_from_slice(&values);

            let batch = self.env.step(&actions)?;
            sh.rewards.extend_from_slice(&batch.reward[..b]);
            sh.terminated.extend_from_slice(&batch.terminated[..b]);
            sh.truncated.extend_from_slice(&batch.truncated[..b]);
            // Time limit: the value of the final observation, from the state after the step.
            trunc.clear();
            trunc.extend((0..b).filter(|&i| batch.truncated[i]));
            if !trunc.is_empty() {
                let mut s = snap.net.state(trunc.len());
                let mut fobs = Vec::with_capacity(trunc.len() * l);
                for (k, &i) in trunc.iter().enumerate() {
                    s.copy_row(k, state, i);
                    let at = fobs.len();
                    fobs.extend_from_slice(&batch.obs[i * l..(i + 1) * l]);
                    snap.normalise(&mut fobs[at..]);
                }
                let mut lg = vec![0f32; trunc.len() * NUM_ACTIONS];
                let mut fv = vec![0f32; trunc.len()];
                snap.net.step(&fobs, &mut s, &mut lg, Some(&mut fv));
                for (k, &i) in trunc.iter().enumerate() {
                    sh.trunc_value[t * b + i] = fv[k];
                }
            }
            ended.clear();
            for i in 0..b {
                self.ret[i] += batch.reward[i];
                if batch.done(i) {
                    sh.episodes.push(EpisodeEnd {
                        t: t as u32,
                        env: self.first_env + i as u32,
                        ret: self.ret[i],
                        length: batch.info[i].tick,
                        outcome: batch.info[i].outcome,
                        seed: self.ep_seed[i],
                    });
                    ended.push(i);
                }
            }
            for &i in &ended {
                self.begin(i, update)?;
            }
        }
        // The value of where each environment stands, from a copy of the state (episodes that
        // begin next start from zero).
        let mut s = self.state.clone().expect("sized above");
        for (i, &st) in self.starts.iter().enumerate() {
            if st {
                s.reset(i);
            }
        }
        obs.copy_from_slice(&self.env.batch().obs[..b * l]);
        obs.chunks_exact_mut(l).for_each(|r| snap.normalise(r));
        snap.net.step(&obs, &mut s, &mut out, Some(&mut values));
        sh.last_value = values;
        for ch in sequences(&sh.starts, steps, b, seq_len) {
            let (t, e) = (ch[0] / b, ch[0] % b);
            let mut st = SeqState {
                row: ch[0] as u32,
                h: Vec::with_capacity(width),
                c: Vec::with_capacity(width),
            };
            for k in 0..snap.layers {
                let at = t * b * width + (k * b + e) * snap.hidden;
                st.h.extend_from_slice(&hs[at..at + snap.hidden]);
                st.c.extend_from_slice(&cs[at..at + snap.hidden]);
            }
            sh.seq_states.push(st);
        }
        sh.episodes_started = std::mem::take(&mut self.begun);
        Ok(sh)
    }
}
