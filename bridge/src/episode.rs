//! One episode recorded in full: the AUV's path and every obstacle's track.

use crate::env::{EnvError, InProcessEnv, VecEnv};
use crate::eval::Policy;
use crate::sim::SimConfig;
use auv_schemas::Outcome;
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeRecord {
    pub outcome: Outcome,
    pub steps: u32,
    #[serde(rename = "return")]
    pub ret: f64,
    /// AUV positions from the start, one per tick, metres.
    pub path: Vec<[f64; 3]>,
    /// Per obstacle: centre per tick, and half-extents.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub obstacles: Vec<Track>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Track {
    pub half_extents: [f64; 3],
    pub centers: Vec<[f64; 3]>,
}

/// Environments whose last tick can be read in full (for recording episodes).
pub trait LastTick: VecEnv {
    fn last_tick(&self, i: usize) -> Option<&crate::Tick>;
}

impl LastTick for InProcessEnv {
    fn last_tick(&self, i: usize) -> Option<&crate::Tick> {
        InProcessEnv::last_tick(self, i)
    }
}

/// Runs one episode in-process and records it.
pub fn record_episode(
    config: &SimConfig,
    seed: u64,
    policy: &mut dyn Policy,
    with_tracks: bool,
) -> Result<EpisodeRecord, EnvError> {
    record_episode_on(
        &mut InProcessEnv::new(config.clone(), 1),
        seed,
        policy,
        with_tracks,
    )
}

/// Runs one episode in environment 0 of `env` (in-process or on a bus) and records it.
pub fn record_episode_on(
    env: &mut dyn LastTick,
    seed: u64,
    policy: &mut dyn Policy,
    with_tracks: bool,
) -> Result<EpisodeRecord, EnvError> {
    env.reset_one(0, seed)?;
    policy.begin(0, seed);
    let mut record = EpisodeRecord {
        outcome: Outcome::Running,
        steps: 0,
        ret: 0.0,
        path: Vec::new(),
        obstacles: Vec::new(),
    };
    let push = |env: &dyn LastTick, record: &mut EpisodeRecord| {
        let tick = env.last_tick(0).expect("env was reset");
        record.path.push(tick.pose().position);
        let truth = tick.truth().map(|t| t.obstacles.as_slice()).unwrap_or(&[]);
        if with_tracks {
            if record.obstacles.is_empty() {
                record.obstacles = truth
                    .iter()
                    .map(|o| Track {
                        half_extents: o.half_extents,
                        centers: Vec::new(),
                    })
                    .collect();
            }
            for (t, o) in record.obstacles.iter_mut().zip(truth) {
                t.centers.push(o.center);
            }
        }
    };
    push(env, &mut record);
    let mut action = [0u8];
    loop {
        policy.act(env.batch(), &mut action);
        let batch = env.step(&action)?;
        record.ret += batch.reward[0];
        let (done, info) = (batch.done(0), batch.info[0]);
        push(env, &mut record);
        if done {
            record.outcome = info.outcome;
            record.steps = info.tick;
            return Ok(record);
        }
    }
}
