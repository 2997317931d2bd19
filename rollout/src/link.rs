//! The learner's side of the protocol: its rollouts come from workers ([`WorkerPool`]).
//!
//! Synchronous PPO: for each update the pool waits for at least `workers_min` workers,
//! assigns the run's environments over the workers alive (in id order, each as many as it
//! hosts), publishes the [`Job`] and waits for one shard per assigned worker. A worker that
//! leaves (its liveliness token goes: a crash, a kill, a lost link) or misses the deadline is
//! dropped from the update, once and with a line on stderr; its partial rollout never reaches
//! the learner, since a worker publishes only whole shards. Shards that answer an older job
//! are counted as stale, malformed ones as rejected, and neither is used. A rollout is taken
//! only from the key of the worker it names (`auv/<name>/train/rollout/<worker>`): one put on
//! a wildcard that matched the subscription, or in another worker's name, is counted as
//! `wrong_key` and dropped.

use crate::shard::{Expect, Shard};
use crate::source::{PolicyWeights, RolloutSource};
use crate::wire::{self, Assignment, Job, Rollout, RunSpec, Status, PROTOCOL};
use crate::Error;
use auv_bridge::bus::zenoh_bus::{ZenohOptions, ZenohTransport};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// How a learner meets its workers.
#[derive(Debug, Clone)]
pub struct PoolOptions {
    /// The run's key prefix, `auv/<name>/train/...`.
    pub name: String,
    pub zenoh: ZenohOptions,
    /// Updates wait until this many workers are alive.
    pub workers_min: usize,
    /// A worker that has not delivered its shard this long after the job is dropped from it.
    pub deadline: Duration,
    /// Print joins, departures and waits on stderr.
    pub verbose: bool,
}

enum Event {
    /// A rollout put on `auv/<name>/train/rollout/<worker>`: (worker, payload).
    Rollout(String, Vec<u8>),
    /// A sample put on any other key that matched the subscription (a wildcard).
    Foreign(String),
    Joined(String, usize),
    Left(String),
}

/// Rollouts from workers over Zenoh, as a [`RolloutSource`].
pub struct WorkerPool {
    opts: PoolOptions,
    spec: RunSpec,
    session: ZenohTransport,
    events: Receiver<Event>,
    newest_job: Arc<Mutex<Option<Vec<u8>>>>,
    alive: BTreeMap<String, usize>,
    last: Vec<Assignment>,
    reset_pending: bool,
    status: Status,
    _subs: Vec<Box<dyn std::any::Any + Send>>,
}

impl WorkerPool {
    /// Opens the learner's session and starts watching for workers.
    pub fn open(opts: PoolOptions, spec: RunSpec) -> Result<Self, Error> {
        let session = ZenohTransport::open(&opts.zenoh)
            .map_err(|e| Error::Protocol(format!("opening the learner's Zenoh session: {e}")))?;
        let z = session.session();
        let (tx, events) = channel();
        let zerr = |what: &str, e: zenoh::Error| Error::Protocol(format!("{what}: {e}"));
        let t = tx.clone();
        let rollouts = z
            .declare_subscriber(wire::rollouts_key(&opts.name))
            .callback({
                let prefix = format!("auv/{}/train/rollout/", opts.name);
                move |s| {
                    let key = s.key_expr().as_str();
                    let ev = match key.strip_prefix(&prefix) {
                        Some(id) if wire::valid_worker_id(id) => {
                            Event::Rollout(id.to_string(), s.payload().to_bytes().into_owned())
                        }
                        _ => Event::Foreign(key.to_string()),
                    };
                    let _ = t.send(ev);
                }
            })
            .wait()
            .map_err(|e| zerr("subscribing to rollouts", e))?;
        let t = tx;
        let workers = z
            .liveliness()
            .declare_subscriber(wire::workers_key(&opts.name))
            .history(true)
            .callback(move |s| {
                if let Some((id, envs)) = wire::parse_worker_token(s.key_expr().as_str()) {
                    let _ = t.send(match s.kind() {
                        SampleKind::Put => Event::Joined(id, envs),
                        SampleKind::Delete => Event::Left(id),
                    });
                }
            })
            .wait()
            .map_err(|e| zerr("watching workers", e))?;
        let newest_job: Arc<Mutex<Option<Vec<u8>>>> = Arc::default();
        let nj = newest_job.clone();
        let key = wire::job_key(&opts.name);
        let queryable = z
            .declare_queryable(key.clone())
            .callback(move |q| {
                let job = nj.lock().unwrap_or_else(|p| p.into_inner()).clone();
                if let Some(bytes) = job {
                    let _ = q.reply(key.clone(), bytes).wait();
                }
            })
            .wait()
            .map_err(|e| zerr("serving the newest job", e))?;
        let status = Status {
            protocol: PROTOCOL,
            run: spec.run.clone(),
            workers_min: opts.workers_min,
            ..Status::default()
        };
        Ok(Self {
            opts,
            spec,
            session,
            events,
            newest_job,
            alive: BTreeMap::new(),
            last: Vec::new(),
            reset_pending: true,
            status,
            _subs: vec![Box::new(rollouts), Box::new(workers), Box::new(queryable)],
        })
    }

    fn say(&self, msg: impl AsRef<str>) {
        if self.opts.verbose {
            eprintln!("learner: {}", msg.as_ref());
        }
    }

    /// What changes an update (a worker lost, a rollout refused): said even when not verbose.
    fn warn(&self, msg: impl AsRef<str>) {
        eprintln!("learner: {}", msg.as_ref());
    }

    fn publish_status(&mut self) {
        self.status.workers = self.alive.keys().cloned().collect();
        let _ = self
            .session
            .session()
            .put(
                wire::status_key(&self.opts.name),
                wire::encode(&self.status),
            )
            .congestion_control(CongestionControl::Block)
            .wait();
    }

    /// Applies one liveliness event; returns the worker that left, if one did.
    fn membership(&mut self, ev: Event, pending: &mut Vec<(String, Vec<u8>)>) -> Option<String> {
        match ev {
            Event::Joined(id, envs) => {
                if self.alive.insert(id.clone(), envs).is_none() {
                    self.say(format!("worker {id} joined with {envs} environments"));
                }
                None
            }
            Event::Left(id) => self.alive.remove(&id).map(|_| id),
            Event::Rollout(id, b) => {
                pending.push((id, b));
                None
            }
            Event::Foreign(key) => {
                if self.status.wrong_key == 0 {
                    self.warn(format!(
                        "dropped a rollout put on `{key}`, not on one worker's key (further \
                         such drops are only counted)"
                    ));
                }
                self.status.wrong_key += 1;
                None
            }
        }
    }

    fn wait_for_workers(&mut self) -> Result<(), Error> {
        let mut next_note = Instant::now();
        let mut stray = Vec::new();
        while self.alive.len() < self.opts.workers_min {
            if Instant::now() >= next_note {
                self.status.waiting_for_workers = true;
                self.publish_status();
                self.say(format!(
                    "waiting for workers: {} of --workers-min {} alive",
                    self.alive.len(),
                    self.opts.workers_min
                ));
                next_note = Instant::now() + Duration::from_secs(10);
            }
            match self.events.recv_timeout(Duration::from_millis(200)) {
                Ok(ev) => {
                    if let Some(id) = self.membership(ev, &mut stray) {
                        self.warn(format!("worker {id} left"));
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(Error::Protocol("the learner's session closed".into()))
                }
            }
        }
        // Rollouts that arrive between updates answer no job of this update.
        self.status.stale += stray.len() as u64;
        self.status.waiting_for_workers = false;
        Ok(())
    }
}

impl RolloutSource for WorkerPool {
    /// Marks the run finished, so that the workers serving it exit.
    fn finish(&mut self, global_step: u64) {
        self.status.finished = true;
        self.status.global_step = global_step;
        self.publish_status();
    }

    /// Counters so far (stale, rejected, lost) and the workers alive.
    fn status(&self) -> Option<Status> {
        Some(self.status.clone())
    }

    fn reset(&mut self, _update: u64) -> Result<(), Error> {
        self.reset_pending = true;
        Ok(())
    }

    fn collect(&mut self, weights: &PolicyWeights, update: u64) -> Result<Vec<Shard>, Error> {
        loop {
            while let Ok(ev) = self.events.try_recv() {
                let mut stray = Vec::new();
                if let Some(id) = self.membership(ev, &mut stray) {
                    self.warn(format!("worker {id} left"));
                }
                self.status.stale += stray.len() as u64;
            }
            self.wait_for_workers()?;
            let assignments = wire::tile(&self.alive);
            let reset = self.reset_pending || assignments != self.last;
            let job = Job {
                protocol: PROTOCOL,
                spec: self.spec.clone(),
                update,
                reset,
                assignments: assignments.clone(),
                weights: weights.clone(),
            };
            let bytes = wire::encode(&job);
            *self.newest_job.lock().unwrap_or_else(|p| p.into_inner()) = Some(bytes.clone());
            self.session
                .session()
                .put(wire::job_key(&self.opts.name), bytes)
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(|e| Error::Protocol(format!("publishing the job: {e}")))?;
            self.last = assignments.clone();
            self.reset_pending = false;
            self.status.update = update;
            self.publish_status();

            let cfg = self.spec.config.clone();
            let mut expected: BTreeMap<String, Assignment> = assignments
                .into_iter()
                .map(|a| (a.worker.clone(), a))
                .collect();
            let mut got: BTreeMap<u32, Shard> = BTreeMap::new();
            let deadline = Instant::now() + self.opts.deadline;
            let mut lost = BTreeSet::new();
            while !expected.is_empty() {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    for w in expected.keys() {
                        self.warn(format!(
                            "worker {w} missed the deadline of update {update}; going on without it"
                        ));
                        lost.insert(w.clone());
                    }
                    expected.clear();
                    break;
                }
                let ev = match self
                    .events
                    .recv_timeout(left.min(Duration::from_millis(200)))
                {
                    Ok(ev) => ev,
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => {
                        return Err(Error::Protocol("the learner's session closed".into()))
                    }
                };
                let mut payloads = Vec::new();
                if let Some(id) = self.membership(ev, &mut payloads) {
                    if expected.remove(&id).is_some() {
                        self.warn(format!(
                            "worker {id} left during update {update}; its rollout is discarded"
                        ));
                        lost.insert(id);
                    } else {
                        self.warn(format!("worker {id} left"));
                    }
                }
                for (from, b) in payloads {
                    let r: Rollout = match wire::decode_versioned(&b) {
                        Ok(r) => r,
                        Err(e) => {
                            self.status.rejected += 1;
                            self.warn(format!("refused a rollout: {e}"));
                            continue;
                        }
                    };
                    if r.worker != from {
                        // Put on one worker's key in another worker's name.
                        self.status.wrong_key += 1;
                        self.warn(format!(
                            "refused a rollout of worker {} put on worker {from}'s key",
                            r.worker
                        ));
                        continue;
                    }
                    if r.run != self.spec.run || r.update != update {
                        self.status.stale += 1;
                        continue;
                    }
                    let Some(a) = expected.get(&r.worker) else {
                        self.status.stale += 1;
                        continue;
                    };
                    let want = Expect {
                        version: weights.version,
                        first_env: a.first_env,
                        envs: a.envs,
                        steps: cfg.steps_per_env() as u32,
                        obs_len: self.spec.obs_len,
                        layers: cfg.heads.state_layers(cfg.lstm_layers) as u32,
                        hidden: cfg.lstm_hidden as u32,
                    };
                    match r.shard.check(&want, cfg.seq_len) {
                        Ok(()) => {
                            expected.remove(&r.worker);
                            got.insert(r.shard.first_env, r.shard);
                        }
                        Err(e) => {
                            self.status.rejected += 1;
                            self.warn(format!("refused worker {}'s rollout: {e}", r.worker));
                        }
                    }
                }
            }
            self.status.lost += lost.len() as u64;
            if !lost.is_empty() {
                // The survivors' environments are assigned anew: every episode starts afresh.
                self.reset_pending = true;
            }
            if !got.is_empty() {
                return Ok(got.into_values().collect());
            }
            self.warn(format!("no rollout for update {update}; asking again"));
        }
    }
}
