//! The learner/worker protocol: keys and CBOR payloads (described in `schemas/schema.cddl`).
//!
//! ```text
//! auv/<name>/train/job                  learner -> workers  Job: weights, run, assignments
//!                                                          (also a queryable: the newest job)
//! auv/<name>/train/rollout/<worker>     worker -> learner   Rollout: one shard of one update
//! auv/<name>/train/status               learner -> anyone   Status: update, workers, counters
//! auv/<name>/train/@alive/worker/<id>/<envs>               a worker's liveliness token
//! ```
//!
//! A worker hosts `<envs>` environments; each job assigns every worker it lists a range of
//! the run's environments, tiled in the order of the workers' ids.

use crate::shard::Shard;
use crate::source::PolicyWeights;
use auv_policy::config::PpoConfig;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The protocol version every message carries; a peer of another version is refused.
pub const PROTOCOL: u32 = 1;
/// Payloads above this size are refused before they are decoded.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;

pub fn job_key(name: &str) -> String {
    format!("auv/{name}/train/job")
}

pub fn rollout_key(name: &str, worker: &str) -> String {
    format!("auv/{name}/train/rollout/{worker}")
}

pub fn rollouts_key(name: &str) -> String {
    format!("auv/{name}/train/rollout/*")
}

pub fn status_key(name: &str) -> String {
    format!("auv/{name}/train/status")
}

pub fn worker_token(name: &str, worker: &str, envs: usize) -> String {
    format!("auv/{name}/train/@alive/worker/{worker}/{envs}")
}

pub fn workers_key(name: &str) -> String {
    format!("auv/{name}/train/@alive/worker/**")
}

/// A worker's id and environment count from its liveliness key.
pub fn parse_worker_token(key: &str) -> Option<(String, usize)> {
    let rest = key.split("/@alive/worker/").nth(1)?;
    let (id, envs) = rest.rsplit_once('/')?;
    let envs = envs.parse().ok().filter(|&n| n > 0)?;
    valid_worker_id(id).then(|| (id.to_string(), envs))
}

/// Whether `id` can name a worker: a single key chunk of letters, digits, `-`, `_` and `.`.
pub fn valid_worker_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// Environments `first_env..first_env + envs` of the run, hosted by `worker`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Assignment {
    pub worker: String,
    pub first_env: u32,
    pub envs: u32,
}

/// What a worker needs to build the run's environments and act in them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    /// The learner's session: a new one (a restart, a resume) resets the workers' episodes.
    pub run: String,
    pub seed: u64,
    pub scene: String,
    /// The scene file's text, so a worker needs no copy of it.
    pub scene_toml: String,
    pub config: PpoConfig,
    pub obs_len: u32,
    /// Each environment's step takes at least this long ([`crate::slow::SlowEnv`]).
    pub step_delay_us: u64,
}

/// The learner's request for the rollouts of update `update`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub protocol: u32,
    pub spec: RunSpec,
    pub update: u64,
    /// Every listed worker begins fresh episodes before collecting.
    pub reset: bool,
    pub assignments: Vec<Assignment>,
    pub weights: PolicyWeights,
}

impl Job {
    pub fn assignment(&self, worker: &str) -> Option<&Assignment> {
        self.assignments.iter().find(|a| a.worker == worker)
    }
}

/// One worker's shard of one update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    pub protocol: u32,
    pub run: String,
    pub worker: String,
    pub update: u64,
    pub shard: Shard,
}

/// What the learner is doing, for workers and people watching.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub protocol: u32,
    pub run: String,
    pub update: u64,
    pub global_step: u64,
    /// Workers alive, by id.
    pub workers: Vec<String>,
    /// Waiting for at least this many workers before the next update.
    pub workers_min: usize,
    pub waiting_for_workers: bool,
    /// Rollouts dropped because they answered an older job.
    pub stale: u64,
    /// Rollouts refused as malformed (shape, non-finite values, size, protocol).
    pub rejected: u64,
    /// Workers that left or missed a deadline with their rollout unfinished.
    pub lost: u64,
    /// Rollouts refused because of their key: put on a wildcard, or on one worker's key in
    /// another worker's name.
    #[serde(default)]
    pub wrong_key: u64,
    /// The run is over: workers serving it exit.
    pub finished: bool,
}

/// Why a payload was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{0} bytes, above the limit of {MAX_MESSAGE_BYTES}")]
    TooLarge(usize),
    #[error("not a valid message: {0}")]
    Decode(String),
    #[error("protocol version {0}, this build speaks {PROTOCOL}")]
    Protocol(u32),
}

pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    cbor4ii::serde::to_vec(Vec::new(), msg).expect("protocol messages always encode")
}

pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(WireError::TooLarge(bytes.len()));
    }
    cbor4ii::serde::from_slice(bytes).map_err(|e| WireError::Decode(e.to_string()))
}

/// A protocol message of this version.
pub trait Versioned {
    fn protocol(&self) -> u32;
}

macro_rules! versioned {
    ($($t:ty),*) => {$(impl Versioned for $t { fn protocol(&self) -> u32 { self.protocol } })*};
}
versioned!(Job, Rollout, Status);

/// [`decode`], then the protocol version.
pub fn decode_versioned<T: DeserializeOwned + Versioned>(bytes: &[u8]) -> Result<T, WireError> {
    let m: T = decode(bytes)?;
    if m.protocol() != PROTOCOL {
        return Err(WireError::Protocol(m.protocol()));
    }
    Ok(m)
}

/// Environments tiled over `workers` (id, environments hosted) in the order of their ids.
pub fn tile(workers: &std::collections::BTreeMap<String, usize>) -> Vec<Assignment> {
    let mut first = 0u32;
    workers
        .iter()
        .map(|(w, &n)| {
            let a = Assignment {
                worker: w.clone(),
                first_env: first,
                envs: n as u32,
            };
            first += n as u32;
            a
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worker_tokens_round_trip_and_bad_ones_are_refused() {
        let k = worker_token("exp", "w-1", 8);
        assert_eq!(parse_worker_token(&k), Some(("w-1".into(), 8)));
        assert_eq!(parse_worker_token("auv/exp/train/@alive/worker/w/0"), None);
        assert_eq!(parse_worker_token("auv/exp/train/@alive/worker/w"), None);
        assert_eq!(parse_worker_token("auv/exp/train/@alive/worker/w/x"), None);
        assert!(valid_worker_id("host-a.0_1"));
        assert!(!valid_worker_id("a/b") && !valid_worker_id("") && !valid_worker_id("*"));
    }

    #[test]
    fn environments_tile_in_id_order() {
        let w: std::collections::BTreeMap<String, usize> =
            [("b".to_string(), 3), ("a".to_string(), 2)].into();
        let t = tile(&w);
        assert_eq!(
            (t[0].worker.as_str(), t[0].first_env, t[0].envs),
            ("a", 0, 2)
        );
        assert_eq!(
            (t[1].worker.as_str(), t[1].first_env, t[1].envs),
            ("b", 2, 3)
        );
    }

    #[test]
    fn oversized_and_foreign_payloads_are_refused() {
        assert!(matches!(
            decode::<Status>(&vec![0u8; MAX_MESSAGE_BYTES + 1]),
            Err(WireError::TooLarge(_))
        ));
        assert!(matches!(
            decode::<Status>(b"\xff\x00"),
            Err(WireError::Decode(_))
        ));
        let s = Status {
            protocol: PROTOCOL + 1,
            ..Status::default()
        };
        assert_eq!(
            decode_versioned::<Status>(&encode(&s)),
            Err(WireError::Protocol(PROTOCOL + 1))
        );
    }
}
