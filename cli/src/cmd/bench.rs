//! `auv bench env`: environment stepping speed on one thread, JSON out. `auv bench bus` is the
//! bridge's; `auv bench train|policy` run `auv-train` ([`super::companion`]).

use super::common::{print_json, WorldArgs};
use anyhow::{bail, Result};
use auv_bridge::{InProcessEnv, VecEnv};
use auv_plugins::seed::episode_seed;
use clap::{Args, Subcommand};
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env-steps per second of the in-process environment (one thread), random actions.
    Env(EnvBenchArgs),
    /// Lockstep tick latency and throughput over in-process, iceoryx2 and Zenoh with plugin
    /// peer processes, beside each transport's raw round trip.
    Bus(auv_bridge::bench::BenchBusArgs),
    /// Wall-clock mode: tick jitter p50/p99 and deadline misses at each rate over Zenoh and
    /// iceoryx2, with an external sonar driver (`--soak SECS`: a long run with a faulty one).
    Wall(auv_bridge::bench_wall::BenchWallArgs),
    /// End-to-end training env-steps/s (rollout + update) and its split; runs auv-train.
    Train(auv_train_args::BenchTrainArgs),
    /// A trained policy's decision through auv-policy (no libtorch) and through tch: latency
    /// at batch 1 (p50, p99) and decisions/s at larger batches, in one run; runs auv-train.
    Policy(auv_train_args::PolicyBenchArgs),
    /// Training with rollouts from 1, 2, 4 `auv worker` processes beside in-process training,
    /// optionally with slow environments (`--env-step-delay-ms`); runs auv-train.
    Distributed(auv_train_args::BenchDistributedArgs),
}

#[derive(Args)]
pub struct EnvBenchArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Environments stepped together.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Seconds of stepping to measure (after a warm-up of a tenth of that).
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Env(a) => env(a),
        BenchCommand::Bus(a) => auv_bridge::bench::run(a),
        BenchCommand::Wall(a) => auv_bridge::bench_wall::run(a),
        BenchCommand::Train(_) | BenchCommand::Policy(_) | BenchCommand::Distributed(_) => {
            super::companion::exec()
        }
    }
}

/// Steps `env` with seeded random actions until `budget` elapses; returns (steps, episodes, secs).
fn drive(env: &mut InProcessEnv, budget: Duration, seed: u64) -> Result<(u64, u64, f64)> {
    let b = env.num_envs();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut next = 0u64;
    let seeds: Vec<u64> = (0..b as u64).map(|i| episode_seed(seed, i)).collect();
    env.reset(&seeds)?;
    next += b as u64;
    let mut actions = vec![0u8; b];
    let (mut steps, mut episodes) = (0u64, 0u64);
    let t0 = Instant::now();
    while t0.elapsed() < budget {
        for _ in 0..64 {
            // Mostly forward so that episodes look like real ones, not a random walk at the start.
            for a in actions.iter_mut() {
                *a = if rng.random_bool(0.6) {
                    2
                } else {
                    rng.random_range(0..6)
                };
            }
            env.step(&actions)?;
            steps += b as u64;
            for i in 0..b {
                if env.batch().done(i) {
                    env.reset_one(i, episode_seed(seed, next))?;
                    next += 1;
                    episodes += 1;
                }
            }
        }
    }
    Ok((steps, episodes, t0.elapsed().as_secs_f64()))
}

fn env(a: EnvBenchArgs) -> Result<()> {
    if a.batch == 0 {
        bail!("--batch must be at least 1");
    }
    if !(a.seconds.is_finite() && a.seconds > 0.0) {
        bail!("--seconds must be > 0");
    }
    let config = a.world.config()?;
    let mut env = InProcessEnv::new(config.clone(), a.batch);
    drive(&mut env, Duration::from_secs_f64(a.seconds / 10.0), 1)?;
    let (steps, episodes, secs) = drive(&mut env, Duration::from_secs_f64(a.seconds), 2)?;
    let v = json!({
        "scene": config.scene.name,
        "obs": format!("{:?}", config.obs.mode).to_lowercase(),
        "batch": a.batch,
        "threads": 1,
        "env_steps": steps,
        "episodes": episodes,
        "seconds": secs,
        "env_steps_per_s": steps as f64 / secs,
        "ns_per_step": secs * 1e9 / steps as f64,
    });
    if a.json {
        print_json(&v)
    } else {
        println!("{}", serde_json::to_string_pretty(&v)?);
        Ok(())
    }
}
