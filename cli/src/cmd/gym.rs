//! `auv gym`: the training environments of a PPO preset served to another process (a Python
//! learner, e.g. `tools/reference/`) as JSON lines over stdin and stdout.
//!
//! The world is exactly what `auv train` would build for the same `--algo`, `--set`,
//! `--config`, `--protocol` and `--scene`; observations and rewards are raw (the learner does
//! its own scaling and normalisation). On start the server writes one `hello` line, then
//! answers each request line with one line:
//!
//! ```text
//! -> {"op":"reset","seeds":[1,2]}                  every environment starts an episode
//! -> {"op":"reset_one","env":0,"seed":7}           one environment does
//! -> {"op":"step","actions":[0,5]}                 one move (0..=5) per environment
//! <- {"obs":[[..],[..]],"reward":[..],"terminated":[..],"truncated":[..],
//!     "outcome":["running",..],"r1":[..],"r2":[..],"r3":[..]}
//! <- {"error":"..."}                               a bad request; the state is unchanged
//! ```
//!
//! End of input, or `{"op":"close"}`, ends the server with exit code 0.

use super::common::print_json;
use anyhow::{Context, Result};
use auv_bridge::env::StepBatch;
use auv_bridge::{InProcessEnv, VecEnv};
use auv_policy::config::PpoConfig;
use auv_schemas::{Outcome, NUM_ACTIONS};
use clap::Args;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};

/// Version of the line protocol, in the hello line.
pub const GYM_PROTOCOL: u32 = 1;

#[derive(Args)]
pub struct GymArgs {
    /// PPO preset whose training world is served: cpm-lstm-ppo, lstm-ppo or cpm-lstm-ppo+.
    #[arg(long, default_value = "cpm-lstm-ppo")]
    pub algo: String,
    /// TOML file of overrides (keys as in a run's config.json; only `world.*` shapes the world).
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// One override, `key=value`; repeatable, applied after --config.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// `paper`: the paper's one fixed scene, as `auv train --protocol paper`.
    #[arg(long, value_enum, default_value_t = auv_bridge::eval::Protocol::HeldOut)]
    pub protocol: auv_bridge::eval::Protocol,
    /// Scene name or path to a scene file.
    #[arg(long, default_value = "multi-dynamic")]
    pub scene: String,
    /// Environments stepped together.
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Print the resolved configuration (JSON) and exit.
    #[arg(long)]
    pub print_config: bool,
}

#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
enum Request {
    Reset { seeds: Vec<u64> },
    ResetOne { env: usize, seed: u64 },
    Step { actions: Vec<u8> },
    Close,
}

#[derive(Serialize)]
struct Hello<'a> {
    gym: u32,
    algo: &'a str,
    scene: &'a str,
    protocol: &'a str,
    envs: usize,
    obs_len: usize,
    num_actions: usize,
    step_limit: u32,
}

#[derive(Serialize)]
struct Reply<'a> {
    obs: Vec<&'a [f32]>,
    reward: &'a [f64],
    terminated: &'a [bool],
    truncated: &'a [bool],
    outcome: Vec<Outcome>,
    r1: Vec<f64>,
    r2: Vec<f64>,
    r3: Vec<f64>,
}

impl<'a> Reply<'a> {
    fn of(b: &'a StepBatch) -> Self {
        Reply {
            obs: (0..b.reward.len()).map(|i| b.obs_row(i)).collect(),
            reward: &b.reward,
            terminated: &b.terminated,
            truncated: &b.truncated,
            outcome: b.info.iter().map(|i| i.outcome).collect(),
            r1: b.info.iter().map(|i| i.r1).collect(),
            r2: b.info.iter().map(|i| i.r2).collect(),
            r3: b.info.iter().map(|i| i.r3).collect(),
        }
    }
}

fn resolve(args: &GymArgs) -> Result<PpoConfig> {
    let sets = args.protocol.with_sets(&args.set);
    Ok(PpoConfig::resolve(
        &args.algo,
        args.config.as_deref(),
        &sets,
        Some(args.envs),
    )?)
}

pub fn run(args: GymArgs) -> Result<()> {
    let cfg = resolve(&args)?;
    if args.print_config {
        return print_json(&cfg);
    }
    let scene = auv_policy::eval::load_scene(&args.scene)?;
    let sim = cfg.sim_config(scene);
    sim.validate()?;
    let hello = Hello {
        gym: GYM_PROTOCOL,
        algo: &cfg.algo,
        scene: &sim.scene.name,
        protocol: args.protocol.name(),
        envs: args.envs,
        obs_len: sim.obs.len(),
        num_actions: NUM_ACTIONS,
        step_limit: sim.scene.step_limit,
    };
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    write_line(&mut out, &hello)?;
    let mut env = InProcessEnv::new(sim, args.envs);
    let stdin = std::io::stdin();
    for line in stdin.lock().lines() {
        let line = line.context("reading a request from stdin")?;
        if line.trim().is_empty() {
            continue;
        }
        let request = match serde_json::from_str::<Request>(&line) {
            Ok(r) => r,
            Err(e) => {
                write_line(&mut out, &error(format!("bad request: {e}")))?;
                continue;
            }
        };
        let answer = match request {
            Request::Close => break,
            Request::Reset { seeds } => env.reset(&seeds).map(Reply::of),
            Request::ResetOne { env: i, seed } => env.reset_one(i, seed).map(Reply::of),
            Request::Step { actions } => env.step(&actions).map(Reply::of),
        };
        match answer {
            Ok(reply) => write_line(&mut out, &reply)?,
            Err(e) => write_line(&mut out, &error(e.to_string()))?,
        }
    }
    Ok(())
}

fn error(msg: String) -> serde_json::Value {
    serde_json::json!({ "error": msg })
}

fn write_line(out: &mut impl Write, v: &impl Serialize) -> Result<()> {
    serde_json::to_writer(&mut *out, v).context("writing a reply")?;
    out.write_all(b"\n").context("writing a reply")?;
    out.flush().context("writing a reply")
}
