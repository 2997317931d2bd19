//! The agent as its own bus peer.
//!
//! [`run_agent`] hosts a [`Policy`] on the bus: it subscribes to `control`, `vehicle/pose`,
//! `cpm/ratings`, `reward` and `obs`, rebuilds the master's [`StepBatch`] row by row from them,
//! and answers every `control` batch that steps environments with one `action` batch carrying
//! the stamps of those steps (an empty batch for a reset-only `control`). The vehicle takes the actions straight from the agent; the master
//! (with [`crate::master::MasterOptions::external_agent`]) only checks and records them.
//!
//! Per tick, in lockstep:
//! ```text
//! master ─control(t+1)─▶ agent ─action(t+1)─▶ vehicle ─pose─▶ ... ─obs(t+1)─▶ agent, master
//! ```
//! The agent calls [`Policy::begin`] for every `Reset` item it sees and [`Policy::act`] once per
//! stepping `control` batch, exactly as the in-process loops do, so a run with the agent as a
//! peer is bit-identical to one with the policy inside the master.
//!
//! Readiness: the agent declares `@alive/agent` once subscribed, waits for the `@alive` tokens
//! of the master and the vehicle, checks its world against the one the master serves
//! ([`crate::world`]: a difference is an error naming the field), then declares
//! `@ready/agent`; the master and the plugin peers wait for it. The agent exits when the
//! master's token goes.

use crate::bus::{Backoff, Bus, BusError, Token};
use crate::env::StepBatch;
use crate::eval::Policy;
use crate::peer::MASTER;
use crate::sim::SimConfig;
use crate::stoppable::StoppableThread;
use auv_schemas::{
    ActionMsg, Batch, Control, ControlKind, CpmRatings, ObservationMsg, Pose, RewardMsg, Stamp,
};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The name under which the agent peer announces itself.
pub const AGENT: &str = "agent";

/// Why the agent peer stopped.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(
        "the master steps environment {env}, but this agent serves {num_envs} (start it with --envs {})",
        env + 1
    )]
    TooManyEnvs { env: u32, num_envs: usize },
    #[error(
        "observations have {got} values, the policy expects {expected}: start the master with \
         the policy's world (e.g. a checkpoint's --obs and --shield)"
    )]
    ObsLen { got: usize, expected: usize },
    #[error(
        "the policy reads the action-conditioned CPM, which the master's world does not compute \
         (start `auv run` with --action-conditioned)"
    )]
    NoActionG,
    #[error("the master's @alive token did not appear within {0:?}")]
    NoMaster(Duration),
    #[error(transparent)]
    World(#[from] crate::world::WorldCheckError),
}

#[derive(Debug, Clone)]
pub struct AgentOptions {
    /// Environments of the master's batch (the policy is built for this many).
    pub num_envs: usize,
    /// Peers to see (`@alive`) before declaring ready; empty: the master and the nodes of
    /// the world's graph that read `action`.
    pub wait_for: Vec<String>,
    pub ready_timeout: Duration,
    /// Exit when the master's `@alive` token goes (default; no orphaned agents).
    pub exit_without_master: bool,
    /// The policy reads `StepInfo::action_g`: fail clearly when the world lacks it.
    pub needs_action_g: bool,
}

impl Default for AgentOptions {
    fn default() -> Self {
        Self {
            num_envs: 1,
            wait_for: Vec::new(),
            ready_timeout: Duration::from_secs(30),
            exit_without_master: true,
            needs_action_g: false,
        }
    }
}

/// What the agent did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct AgentReport {
    /// `act` calls, i.e. action batches published.
    pub acts: u64,
    /// Episodes begun.
    pub episodes: u64,
    /// Step controls abandoned by the master before their inputs were complete.
    pub superseded: u64,
    /// Bad input dropped by the agent's subscribers (written only when something was).
    #[serde(skip_serializing_if = "crate::bus::DropCounts::is_zero")]
    pub drops: crate::bus::DropCounts,
}

/// The parts of one environment's tick, as they arrive.
#[derive(Default)]
struct Parts {
    pose: Option<Pose>,
    ratings: Option<CpmRatings>,
    reward: Option<RewardMsg>,
    obs: Option<ObservationMsg>,
}

/// Runs `policy` as the agent peer on `bus` until `stop` is set or the master goes.
pub fn run_agent(
    bus: &Bus,
    config: &SimConfig,
    policy: &mut dyn Policy,
    opts: &AgentOptions,
    stop: &AtomicBool,
) -> Result<AgentReport, AgentError> {
    let n = opts.num_envs.max(1);
    let mut control = bus.subscriber::<Control>()?;
    let mut pose = bus.subscriber::<Pose>()?;
    let mut ratings = bus.subscriber::<CpmRatings>()?;
    let mut reward = bus.subscriber::<RewardMsg>()?;
    let mut obs = bus.subscriber::<ObservationMsg>()?;
    let mut act = bus.publisher::<ActionMsg>()?;
    let mut presence = bus.presence(false)?;
    let _alive: Token = bus.alive_token(AGENT)?;
    let _acks = bus.acknowledge(AGENT)?;
    let mut names: Vec<String> = opts.wait_for.clone();
    if names.is_empty() {
        names.push(MASTER.into());
        names.extend(
            auv_plugins::graph::from_world(config)
                .nodes()
                .iter()
                .filter(|n| {
                    n.inputs
                        .iter()
                        .any(|p| p.channel == auv_schemas::keys::ACTION)
                })
                .map(|n| n.name.clone()),
        );
    }
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    bus.wait_for(&names, false, opts.ready_timeout)?;
    crate::world::verify(bus, config, AGENT, opts.ready_timeout)?;
    let _ready: Token = bus.ready_token(AGENT)?;
    tracing::info!(bus = bus.kind().name(), sim = bus.sim(), "agent ready");

    let mut batch = StepBatch::blank(config, n);
    // The stamp each row of `batch` shows.
    let mut rows: Vec<Option<Stamp>> = vec![None; n];
    let mut parts: HashMap<Stamp, Parts> = HashMap::new();
    let mut queue: VecDeque<Batch<Control>> = VecDeque::new();
    let mut actions = vec![0u8; n];
    let mut report = AgentReport::default();
    let mut idle = Backoff::default();
    let mut seen_master = false;
    let mut next_check = Instant::now();
    let start = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let epoch = bus.epoch();
        if opts.exit_without_master && Instant::now() >= next_check {
            next_check = Instant::now() + Duration::from_millis(200);
            let here = presence.names()?.contains(MASTER);
            seen_master |= here;
            if seen_master && !here {
                tracing::info!("master gone, agent exiting");
                break;
            }
            if !seen_master && start.elapsed() > opts.ready_timeout {
                return Err(AgentError::NoMaster(opts.ready_timeout));
            }
        }
        let mut got = false;
        while let Some(c) = control.try_recv()? {
            for item in &c.items {
                if item.stamp.env as usize >= n {
                    return Err(AgentError::TooManyEnvs {
                        env: item.stamp.env,
                        num_envs: n,
                    });
                }
            }
            queue.push_back(c);
            got = true;
        }
        while let Some(b) = pose.try_recv()? {
            b.items
                .into_iter()
                .for_each(|m| parts.entry(m.stamp).or_default().pose = Some(m));
            got = true;
        }
        while let Some(b) = ratings.try_recv()? {
            b.items.into_iter().for_each(|m| {
                let s = m.stamp;
                parts.entry(s).or_default().ratings = Some(m)
            });
            got = true;
        }
        while let Some(b) = reward.try_recv()? {
            b.items
                .into_iter()
                .for_each(|m| parts.entry(m.stamp).or_default().reward = Some(m));
            got = true;
        }
        while let Some(b) = obs.try_recv()? {
            b.items.into_iter().for_each(|m| {
                let s = m.stamp;
                parts.entry(s).or_default().obs = Some(m)
            });
            got = true;
        }
        if got {
            assemble(&mut parts, &mut rows, &mut batch, opts.needs_action_g)?;
        }
        // Controls in arrival order: resets begin episodes, steps wait for their rows.
        let mut progressed = false;
        while let Some(c) = queue.front() {
            let steps: Vec<Stamp> = c
                .items
                .iter()
                .filter(|i| i.kind == ControlKind::Step)
                .map(|i| i.stamp)
                .collect();
            let inputs_in = steps.iter().all(|s| {
                rows[s.env as usize] == Some(Stamp::new(s.env, s.episode, s.tick.saturating_sub(1)))
            });
            if !steps.is_empty() && !inputs_in {
                if queue.len() > 1 {
                    // The master moved on (a lost peer aborted this tick).
                    queue.pop_front();
                    report.superseded += 1;
                    continue;
                }
                break;
            }
            let c = queue.pop_front().expect("front exists");
            for item in c.items.iter().filter(|i| i.kind == ControlKind::Reset) {
                policy.begin(item.stamp.env as usize, item.seed);
                report.episodes += 1;
            }
            // Every control gets its action batch, empty for a reset-only round (the vehicle
            // waits for one, as the in-master policy publishes it).
            if !steps.is_empty() {
                policy.act(&batch, &mut actions);
                report.acts += 1;
            }
            let items = steps
                .iter()
                .map(|&stamp| ActionMsg {
                    stamp,
                    action: actions[stamp.env as usize],
                })
                .collect();
            act.publish(Batch::new(items))?;
            progressed = true;
        }
        if progressed || got {
            idle.reset();
        } else {
            bus.wait(epoch, Duration::from_millis(50), &mut idle);
        }
    }
    for d in [
        control.drops(),
        pose.drops(),
        ratings.drops(),
        reward.drops(),
        obs.drops(),
    ] {
        report.drops.add(&d);
    }
    Ok(report)
}

/// Writes every complete tick that is newer than its row; drops parts older than their row.
fn assemble(
    parts: &mut HashMap<Stamp, Parts>,
    rows: &mut [Option<Stamp>],
    batch: &mut StepBatch,
    needs_action_g: bool,
) -> Result<(), AgentError> {
    let mut complete: Vec<Stamp> = parts
        .iter()
        .filter(|(s, p)| {
            p.pose.is_some()
                && p.ratings.is_some()
                && p.obs.is_some()
                && (s.tick == 0 || p.reward.is_some())
        })
        .map(|(s, _)| *s)
        .collect();
    complete.sort_unstable();
    for s in complete {
        let i = s.env as usize;
        let Some(row) = rows.get_mut(i) else {
            parts.remove(&s);
            continue;
        };
        let p = parts.remove(&s).expect("listed above");
        if row.is_some_and(|r| (r.episode, r.tick) >= (s.episode, s.tick)) {
            continue;
        }
        let (pose, ratings, obs) = (
            p.pose.expect("complete"),
            p.ratings.expect("complete"),
            p.obs.expect("complete"),
        );
        if obs.values.len() != batch.obs_len {
            return Err(AgentError::ObsLen {
                got: obs.values.len(),
                expected: batch.obs_len,
            });
        }
        if needs_action_g && ratings.action_g.is_none() {
            return Err(AgentError::NoActionG);
        }
        let reward = if s.tick == 0 { None } else { p.reward };
        batch.write_parts(i, &pose, ratings.action_g, reward.as_ref(), &obs);
        *row = Some(s);
    }
    // Parts at or before their row's tick can never be used.
    parts.retain(|s, _| {
        rows.get(s.env as usize)
            .copied()
            .flatten()
            .is_none_or(|r| (r.episode, r.tick) < (s.episode, s.tick))
    });
    Ok(())
}

/// The master's side of an external agent: the actions come from the agent peer, so the
/// in-process loops get this placeholder, whose actions [`crate::master::BusEnv`] ignores.
pub struct ExternalAgent;

impl Policy for ExternalAgent {
    fn begin(&mut self, _env: usize, _seed: u64) {}
    fn act(&mut self, _batch: &StepBatch, actions: &mut [u8]) {
        actions.fill(0);
    }
}

/// An agent peer on its own thread (tests, in-process set-ups).
pub struct AgentThread(StoppableThread<Result<AgentReport, AgentError>>);

impl AgentThread {
    pub fn spawn(
        bus: Bus,
        config: SimConfig,
        mut policy: Box<dyn Policy + Send>,
        opts: AgentOptions,
    ) -> Self {
        Self(StoppableThread::spawn("agent".into(), move |stop| {
            run_agent(&bus, &config, policy.as_mut(), &opts, stop)
        }))
    }

    /// Stops the agent and returns what it did.
    pub fn stop(self) -> Result<AgentReport, AgentError> {
        self.0.stop().unwrap_or_else(panicked)
    }

    /// Waits for the agent to end by itself (e.g. after the master went).
    pub fn join(self) -> Result<AgentReport, AgentError> {
        self.0.join().unwrap_or_else(panicked)
    }
}

fn panicked() -> Result<AgentReport, AgentError> {
    Err(AgentError::Bus(BusError::Receive {
        key: AGENT.into(),
        detail: "agent thread panicked".into(),
    }))
}
