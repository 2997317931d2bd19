//! A rollout worker: hosts environments, acts in them with the newest weights of the learner's
//! job, and publishes one shard per job that assigns it environments.

use crate::collect::Collector;
use crate::wire::{self, Job, Rollout, Status, PROTOCOL};
use crate::Error;
use auv_bridge::bus::zenoh_bus::{ZenohOptions, ZenohTransport};
use auv_bridge::env::{InProcessEnv, VecEnv};
use auv_plugins::scene::Scene;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// The run's key prefix, `auv/<name>/train/...`.
    pub name: String,
    pub id: String,
    /// Environments this worker hosts.
    pub envs: usize,
    pub zenoh: ZenohOptions,
    /// Keep serving after the run finishes (the next run with this name).
    pub stay: bool,
    pub verbose: bool,
    /// Step the environments over a bus, the plugins as peers (default: in process).
    pub bus: Option<crate::bus::TrainBus>,
}

/// What a worker did, when it stops.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WorkerReport {
    pub id: String,
    pub rollouts: u64,
    pub env_steps: u64,
    pub jobs_without_assignment: u64,
    pub collect_s: f64,
    /// Jobs and statuses dropped because they were put on another key than the learner's
    /// (a wildcard that matched the subscription), or did not decode.
    pub dropped: u64,
}

enum Input {
    Job(Box<Job>),
    Status(Status),
}

/// The message of a sample put on exactly `key` (a put on a wildcard matches the subscription
/// too); anything else, or what does not decode, is counted in `dropped`.
fn take<T: serde::de::DeserializeOwned + wire::Versioned>(
    s: &zenoh::sample::Sample,
    key: &str,
    dropped: &std::sync::atomic::AtomicU64,
) -> Option<T> {
    let msg = (s.key_expr().as_str() == key)
        .then(|| wire::decode_versioned::<T>(&s.payload().to_bytes()).ok())
        .flatten();
    if msg.is_none() {
        dropped.fetch_add(1, Ordering::Relaxed);
    }
    msg
}

/// Newest-wins: a job that finds the worker busy replaces the one waiting.
fn offer(tx: &SyncSender<Input>, pending: &std::sync::Mutex<Option<Input>>, inp: Input) {
    match tx.try_send(inp) {
        Ok(()) => {}
        Err(TrySendError::Full(inp)) => {
            *pending.lock().unwrap_or_else(|p| p.into_inner()) = Some(inp);
        }
        Err(TrySendError::Disconnected(_)) => {}
    }
}

struct Hosted {
    run: String,
    spec_config: String,
    collector: Collector,
}

/// Serves jobs until the run finishes (or, with `stay`, until `stop` is set).
pub fn run(opts: &WorkerOptions, stop: Arc<AtomicBool>) -> Result<WorkerReport, Error> {
    if !wire::valid_worker_id(&opts.id) {
        return Err(Error::Protocol(format!(
            "worker id `{}`: use letters, digits, `-`, `_` and `.` (at most 64)",
            opts.id
        )));
    }
    if opts.envs == 0 {
        return Err(Error::Protocol(
            "a worker hosts at least one environment".into(),
        ));
    }
    let session = ZenohTransport::open(&opts.zenoh)
        .map_err(|e| Error::Protocol(format!("opening the worker's Zenoh session: {e}")))?;
    let z = session.session();
    let zerr = |what: &str, e: zenoh::Error| Error::Protocol(format!("{what}: {e}"));
    let (tx, rx): (SyncSender<Input>, Receiver<Input>) = sync_channel(1);
    let pending: Arc<std::sync::Mutex<Option<Input>>> = Arc::default();
    let dropped = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (t, p, d) = (tx.clone(), pending.clone(), dropped.clone());
    let job_key = wire::job_key(&opts.name);
    let _jobs = z
        .declare_subscriber(job_key.clone())
        .callback(move |s| {
            if let Some(job) = take::<Job>(&s, &job_key, &d) {
                offer(&t, &p, Input::Job(Box::new(job)));
            }
        })
        .wait()
        .map_err(|e| zerr("subscribing to jobs", e))?;
    let (t, p, d) = (tx.clone(), pending.clone(), dropped.clone());
    let status_key = wire::status_key(&opts.name);
    let _status = z
        .declare_subscriber(status_key.clone())
        .callback(move |s| {
            if let Some(st) = take::<Status>(&s, &status_key, &d) {
                if st.finished {
                    offer(&t, &p, Input::Status(st));
                }
            }
        })
        .wait()
        .map_err(|e| zerr("subscribing to the learner's status", e))?;
    let _token = z
        .liveliness()
        .declare_token(wire::worker_token(&opts.name, &opts.id, opts.envs))
        .wait()
        .map_err(|e| zerr("announcing the worker", e))?;
    // A learner already running: its newest job says which run this is.
    if let Ok(replies) = z
        .get(wire::job_key(&opts.name))
        .timeout(Duration::from_secs(2))
        .wait()
    {
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                if let Ok(job) = wire::decode_versioned::<Job>(&s.payload().to_bytes()) {
                    if opts.verbose {
                        eprintln!(
                            "worker {}: joined run {} at update {}",
                            opts.id, job.spec.run, job.update
                        );
                    }
                }
            }
        }
    }
    let say = |m: String| {
        if opts.verbose {
            eprintln!("worker {}: {m}", opts.id);
        }
    };
    let mut report = WorkerReport {
        id: opts.id.clone(),
        ..WorkerReport::default()
    };
    let mut hosted: Option<Hosted> = None;
    let mut served: Option<String> = None;
    while !stop.load(Ordering::Relaxed) {
        let inp = match pending.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(i) => i,
            None => match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(i) => i,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            },
        };
        let job = match inp {
            Input::Status(st) => {
                if served.as_deref() == Some(st.run.as_str()) && !opts.stay {
                    say(format!("run {} finished", st.run));
                    break;
                }
                continue;
            }
            Input::Job(j) => j,
        };
        let Some(a) = job.assignment(&opts.id).cloned() else {
            report.jobs_without_assignment += 1;
            continue;
        };
        if a.envs as usize != opts.envs {
            say(format!(
                "job assigns {} environments, this worker hosts {}; skipped",
                a.envs, opts.envs
            ));
            continue;
        }
        let spec = &job.spec;
        let cfg_key = serde_json::to_string(&(
            &spec.config,
            &spec.scene_toml,
            spec.seed,
            spec.step_delay_us,
        ))
        .unwrap_or_default();
        let rebuild = match &hosted {
            Some(h) => h.spec_config != cfg_key,
            None => true,
        };
        if rebuild {
            let scene = Scene::parse(
                &spec.scene_toml,
                &format!("<scene {} of the learner>", spec.scene),
            )
            .map_err(|e| Error::Protocol(e.to_string()))?;
            let sim = spec.config.sim_config(scene);
            sim.validate().map_err(|e| Error::Protocol(e.to_string()))?;
            if sim.obs.len() != spec.obs_len as usize {
                return Err(Error::Protocol(format!(
                    "the learner's observations have {} values, this build makes {}",
                    spec.obs_len,
                    sim.obs.len()
                )));
            }
            let inner: Box<dyn VecEnv> = match &opts.bus {
                Some(bus) => Box::new(bus.start(&sim, opts.envs)?),
                None => Box::new(InProcessEnv::new(sim, opts.envs)),
            };
            let env = crate::slow::SlowEnv::wrap(inner, Duration::from_micros(spec.step_delay_us));
            hosted = Some(Hosted {
                run: String::new(),
                spec_config: cfg_key,
                collector: Collector::new(env, a.first_env, spec.seed),
            });
        }
        let h = hosted.as_mut().expect("built above");
        let new_run = h.run != spec.run;
        if new_run {
            say(format!(
                "serving run {} from update {}",
                spec.run, job.update
            ));
            h.run = spec.run.clone();
            served = Some(spec.run.clone());
        }
        let moved = h.collector.first_env() != a.first_env;
        if moved {
            h.collector.set_first_env(a.first_env);
        }
        if job.reset || new_run || moved || rebuild {
            h.collector.reset(job.update)?;
        }
        let snap = job.weights.snapshot(&spec.config, spec.obs_len as usize)?;
        let t0 = std::time::Instant::now();
        let shard = h.collector.collect(
            &snap,
            job.update,
            spec.config.steps_per_env(),
            spec.config.seq_len,
        )?;
        report.collect_s += t0.elapsed().as_secs_f64();
        report.rollouts += 1;
        report.env_steps += shard.rows() as u64;
        let msg = Rollout {
            protocol: PROTOCOL,
            run: spec.run.clone(),
            worker: opts.id.clone(),
            update: job.update,
            shard,
        };
        // Block, never drop: a lost rollout would stall the update until its deadline.
        z.put(wire::rollout_key(&opts.name, &opts.id), wire::encode(&msg))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| zerr("publishing a rollout", e))?;
    }
    report.dropped = dropped.load(Ordering::Relaxed);
    Ok(report)
}
