//! A rollout of some of a run's environments ([`Shard`]), its checks and how shards join.

use auv_schemas::Outcome;
use serde::{Deserialize, Serialize};

/// What environments `first_env..first_env + envs` of a run saw and did over `steps` steps
/// with the weights of `version`. Row `t * envs + e` is environment `first_env + e` at step
/// `t`. Observations are raw: the learner normalises them with the statistics of `version`
/// (as the worker did) and takes them into its running statistics.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Shard {
    pub version: u64,
    pub first_env: u32,
    pub envs: u32,
    pub steps: u32,
    pub obs_len: u32,
    /// LSTM layers and width of the states in `seq_states`.
    pub layers: u32,
    pub hidden: u32,
    /// The seed of the episode each environment was in when the rollout began.
    pub episode_seeds: Vec<u64>,
    pub obs: Vec<f32>,
    /// The shield's allowed moves (bit `a` = action `a` allowed).
    pub mask: Vec<u8>,
    pub actions: Vec<u8>,
    pub logp: Vec<f32>,
    pub values: Vec<f32>,
    /// Raw step rewards.
    pub rewards: Vec<f64>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// The value of the final observation on truncated rows (0 elsewhere).
    pub trunc_value: Vec<f32>,
    /// The value of where each environment stands after the last step.
    pub last_value: Vec<f32>,
    /// Row `r` is the first step of an episode.
    pub starts: Vec<bool>,
    /// The LSTM state before each sequence's first row ([`crate::sequences`]).
    pub seq_states: Vec<SeqState>,
    /// Episodes that ended during the rollout, in row order.
    pub episodes: Vec<EpisodeEnd>,
    /// Episodes begun since the previous rollout (resets included).
    pub episodes_started: u32,
}

/// The LSTM state before row `row`, `[layers][hidden]` each.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SeqState {
    pub row: u32,
    pub h: Vec<f32>,
    pub c: Vec<f32>,
}

/// A training episode that ended at step `t` of a rollout, in environment `env` (global).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEnd {
    pub t: u32,
    pub env: u32,
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub outcome: Outcome,
    pub seed: u64,
}

/// What a learner expects of a shard for the current update.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Expect {
    pub version: u64,
    pub first_env: u32,
    pub envs: u32,
    pub steps: u32,
    pub obs_len: u32,
    pub layers: u32,
    pub hidden: u32,
}

/// Why a shard was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShardError {
    #[error("weights version {got}, the learner is collecting version {want}")]
    Stale { got: u64, want: u64 },
    #[error("`{field}` is {got}, expected {want}")]
    Header {
        field: &'static str,
        got: u64,
        want: u64,
    },
    #[error("`{field}` holds {got} values, expected {want}")]
    Length {
        field: &'static str,
        got: usize,
        want: usize,
    },
    #[error("`{field}` holds a non-finite value at index {index}")]
    NotFinite { field: &'static str, index: usize },
    #[error("action {action} at row {row} is not one of the six moves")]
    Action { row: usize, action: u8 },
    #[error(
        "sequence state for row {row} is out of order, out of range or not at a sequence start"
    )]
    SeqState { row: u32 },
    #[error("episode end {index} names step {t}, environment {env}: outside the shard")]
    Episode { index: usize, t: u32, env: u32 },
    #[error("shards do not join: {0}")]
    Join(String),
}

fn finite<'a>(field: &'static str, v: impl IntoIterator<Item = &'a f32>) -> Result<(), ShardError> {
    match v.into_iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ShardError::NotFinite { field, index }),
        None => Ok(()),
    }
}

fn len(field: &'static str, got: usize, want: usize) -> Result<(), ShardError> {
    if got == want {
        Ok(())
    } else {
        Err(ShardError::Length { field, got, want })
    }
}

impl Shard {
    pub fn rows(&self) -> usize {
        self.steps as usize * self.envs as usize
    }

    /// Every field has the shape `want` gives it, every number is finite and every index is in
    /// range; `seq_len` is the update's sequence length.
    pub fn check(&self, want: &Expect, seq_len: usize) -> Result<(), ShardError> {
        if self.version != want.version {
            return Err(ShardError::Stale {
                got: self.version,
                want: want.version,
            });
        }
        for (field, got, w) in [
            ("first_env", self.first_env, want.first_env),
            ("envs", self.envs, want.envs),
            ("steps", self.steps, want.steps),
            ("obs_len", self.obs_len, want.obs_len),
            ("layers", self.layers, want.layers),
            ("hidden", self.hidden, want.hidden),
        ] {
            if got != w {
                return Err(ShardError::Header {
                    field,
                    got: got as u64,
                    want: w as u64,
                });
            }
        }
        let (rows, b) = (self.rows(), self.envs as usize);
        len("episode_seeds", self.episode_seeds.len(), b)?;
        len("obs", self.obs.len(), rows * self.obs_len as usize)?;
        len("mask", self.mask.len(), rows)?;
        len("actions", self.actions.len(), rows)?;
        len("logp", self.logp.len(), rows)?;
        len("values", self.values.len(), rows)?;
        len("rewards", self.rewards.len(), rows)?;
        len("terminated", self.terminated.len(), rows)?;
        len("truncated", self.truncated.len(), rows)?;
        len("trunc_value", self.trunc_value.len(), rows)?;
        len("last_value", self.last_value.len(), b)?;
        len("starts", self.starts.len(), rows)?;
        finite("obs", &self.obs)?;
        finite("logp", &self.logp)?;
        finite("values", &self.values)?;
        finite("trunc_value", &self.trunc_value)?;
        finite("last_value", &self.last_value)?;
        if let Some(index) = self.rewards.iter().position(|r| !r.is_finite()) {
            return Err(ShardError::NotFinite {
                field: "rewards",
                index,
            });
        }
        if let Some(row) = self
            .actions
            .iter()
            .position(|&a| a as usize >= auv_schemas::NUM_ACTIONS)
        {
            return Err(ShardError::Action {
                row,
                action: self.actions[row],
            });
        }
        // The states must be exactly those of the sequence starts the learner will cut.
        let chunks = crate::sequences(&self.starts, self.steps as usize, b, seq_len);
        len("seq_states", self.seq_states.len(), chunks.len())?;
        let width = (self.layers * self.hidden) as usize;
        for (s, ch) in self.seq_states.iter().zip(&chunks) {
            if s.row as usize != ch[0] || s.h.len() != width || s.c.len() != width {
                return Err(ShardError::SeqState { row: s.row });
            }
            finite("seq_states.h", &s.h)?;
            finite("seq_states.c", &s.c)?;
        }
        for (index, e) in self.episodes.iter().enumerate() {
            let local = e.env.wrapping_sub(self.first_env);
            if e.t >= self.steps || local >= self.envs || !e.ret.is_finite() {
                return Err(ShardError::Episode {
                    index,
                    t: e.t,
                    env: e.env,
                });
            }
        }
        Ok(())
    }

    /// The shards of one update side by side, in the order given (each already checked): the
    /// environments of part `k` follow those of part `k - 1`. Rows are re-interleaved, the
    /// sequence states re-indexed and the episode ends ordered by step, then environment.
    pub fn join(mut parts: Vec<Shard>) -> Result<Shard, ShardError> {
        if parts.len() == 1 {
            return Ok(parts.pop().expect("one part"));
        }
        let Some(first) = parts.first() else {
            return Err(ShardError::Join("no shard".into()));
        };
        for p in &parts {
            for (field, a, b) in [
                ("version", p.version, first.version),
                ("steps", p.steps as u64, first.steps as u64),
                ("obs_len", p.obs_len as u64, first.obs_len as u64),
                ("layers", p.layers as u64, first.layers as u64),
                ("hidden", p.hidden as u64, first.hidden as u64),
            ] {
                if a != b {
                    return Err(ShardError::Join(format!("`{field}` {a} against {b}")));
                }
            }
        }
        let (t_len, l) = (first.steps as usize, first.obs_len as usize);
        let b: usize = parts.iter().map(|p| p.envs as usize).sum();
        let rows = t_len * b;
        let mut out = Shard {
            version: first.version,
            first_env: first.first_env,
            envs: b as u32,
            steps: first.steps,
            obs_len: first.obs_len,
            layers: first.layers,
            hidden: first.hidden,
            ..Shard::default()
        };
        out.obs.reserve(rows * l);
        for t in 0..t_len {
            for p in &parts {
                let (pb, r0) = (p.envs as usize, t * p.envs as usize);
                let r = r0..r0 + pb;
                out.obs.extend_from_slice(&p.obs[r0 * l..(r0 + pb) * l]);
                out.mask.extend_from_slice(&p.mask[r.clone()]);
                out.actions.extend_from_slice(&p.actions[r.clone()]);
                out.logp.extend_from_slice(&p.logp[r.clone()]);
                out.values.extend_from_slice(&p.values[r.clone()]);
                out.rewards.extend_from_slice(&p.rewards[r.clone()]);
                out.terminated.extend_from_slice(&p.terminated[r.clone()]);
                out.truncated.extend_from_slice(&p.truncated[r.clone()]);
                out.trunc_value.extend_from_slice(&p.trunc_value[r.clone()]);
                out.starts.extend_from_slice(&p.starts[r]);
            }
        }
        let mut offset = 0usize;
        for p in &parts {
            let pb = p.envs as usize;
            out.episode_seeds.extend_from_slice(&p.episode_seeds);
            out.last_value.extend_from_slice(&p.last_value);
            for s in &p.seq_states {
                let (t, e) = (s.row as usize / pb, s.row as usize % pb);
                out.seq_states.push(SeqState {
                    row: (t * b + offset + e) as u32,
                    ..s.clone()
                });
            }
            out.episodes.extend(p.episodes.iter().cloned());
            out.episodes_started += p.episodes_started;
            offset += pb;
        }
        out.seq_states.sort_by_key(|s| {
            let (t, e) = (s.row as usize / b, s.row as usize % b);
            (e, t)
        });
        let pos = |env: u32| -> usize {
            let mut off = 0;
            for p in &parts {
                if env >= p.first_env && env < p.first_env + p.envs {
                    return off + (env - p.first_env) as usize;
                }
                off += p.envs as usize;
            }
            off
        };
        out.episodes.sort_by_key(|e| (e.t, pos(e.env)));
        Ok(out)
    }
}
