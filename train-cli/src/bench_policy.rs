//! `auv bench policy`: one decision of a trained policy, through `auv-policy` (plain Rust) and
//! through tch, in the same run on the same recorded observations: latency at batch 1 (p50,
//! p99) and decisions per second at larger batches. One thread each.

use crate::print_json;
use anyhow::{bail, Context, Result};
use auv_bridge::env::{InProcessEnv, StepBatch, VecEnv};
use auv_bridge::eval::Policy;
use auv_plugins::seed::episode_seed;
use auv_train_args::PolicyBenchArgs;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

#[derive(Serialize)]
struct Latency {
    decisions: usize,
    p50_us: f64,
    p99_us: f64,
    mean_us: f64,
}

#[derive(Serialize)]
struct Throughput {
    batch: usize,
    decisions: usize,
    decisions_per_s: f64,
    us_per_batch: f64,
}

#[derive(Serialize)]
struct PathFigures {
    batch1: Latency,
    throughput: Vec<Throughput>,
}

#[derive(Serialize)]
struct ModelFigures {
    checkpoint: String,
    algo: String,
    obs_len: usize,
    auv_policy: PathFigures,
    tch: PathFigures,
    /// tch's figure over auv-policy's (latency) or auv-policy's over tch's (throughput).
    speedup_p50: f64,
    speedup_throughput: Vec<(usize, f64)>,
}

/// The batches a policy sees over `steps` steps of `n` environments driven by `policy`
/// (episodes restart as they end), for replaying to the timed policies.
fn record(
    sim: &auv_bridge::SimConfig,
    policy: &mut dyn Policy,
    n: usize,
    steps: usize,
) -> Result<Vec<StepBatch>> {
    let mut env = InProcessEnv::new(sim.clone(), n);
    let mut next = 0;
    for i in 0..n {
        let seed = episode_seed(5, next);
        next += 1;
        env.reset_one(i, seed)?;
        policy.begin(i, seed);
    }
    let mut actions = vec![0u8; n];
    let mut out = Vec::with_capacity(steps);
    for _ in 0..steps {
        out.push(env.batch().clone());
        policy.act(env.batch(), &mut actions);
        env.step(&actions)?;
        for i in 0..n {
            if env.batch().done(i) {
                let seed = episode_seed(5, next);
                next += 1;
                env.reset_one(i, seed)?;
                policy.begin(i, seed);
            }
        }
    }
    Ok(out)
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn latency(policy: &mut dyn Policy, batches: &[StepBatch], decisions: usize) -> Latency {
    let mut actions = [0u8; 1];
    for b in batches.iter().take(200) {
        policy.act(b, &mut actions);
    }
    let mut us: Vec<f64> = Vec::with_capacity(decisions);
    for b in batches.iter().cycle().take(decisions) {
        let t = Instant::now();
        policy.act(b, &mut actions);
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let mean_us = us.iter().sum::<f64>() / us.len() as f64;
    us.sort_by(f64::total_cmp);
    Latency {
        decisions,
        p50_us: quantile(&us, 0.5),
        p99_us: quantile(&us, 0.99),
        mean_us,
    }
}

fn throughput(policy: &mut dyn Policy, batches: &[StepBatch], n: usize, secs: f64) -> Throughput {
    let mut actions = vec![0u8; n];
    for b in batches.iter().take(20) {
        policy.act(b, &mut actions);
    }
    let (mut calls, t) = (0usize, Instant::now());
    'timed: loop {
        for b in batches {
            policy.act(b, &mut actions);
            calls += 1;
            if calls.is_multiple_of(16) && t.elapsed().as_secs_f64() >= secs {
                break 'timed;
            }
        }
    }
    let s = t.elapsed().as_secs_f64();
    Throughput {
        batch: n,
        decisions: calls * n,
        decisions_per_s: (calls * n) as f64 / s,
        us_per_batch: s * 1e6 / calls as f64,
    }
}

/// A freshly loaded policy of each path for `n` environments.
fn policies(dir: &Path, n: usize) -> Result<(Box<dyn Policy>, Box<dyn Policy>)> {
    let ours = auv_policy::Checkpoint::load(dir)?.into_policy(n, false);
    let tch = auv_agents::algo::eval_setup(dir, None, n, false)?.policy;
    Ok((ours, tch))
}

fn model(dir: &Path, a: &PolicyBenchArgs) -> Result<ModelFigures> {
    let setup = auv_agents::algo::eval_setup(dir, None, 1, false)
        .with_context(|| format!("loading {}", dir.display()))?;
    let arch = auv_policy::Checkpoint::load(dir)?.arch;
    let mut driver = setup.policy;
    let one = record(&setup.sim, driver.as_mut(), 1, 2000)?;
    let (mut ours, mut tch) = policies(dir, 1)?;
    let (lat_ours, lat_tch) = (
        latency(ours.as_mut(), &one, a.decisions),
        latency(tch.as_mut(), &one, a.decisions),
    );
    let (mut thr_ours, mut thr_tch) = (Vec::new(), Vec::new());
    for &n in &a.batches {
        let (_, mut driver) = policies(dir, n)?;
        let batches = record(&setup.sim, driver.as_mut(), n, 200)?;
        let (mut ours, mut tch) = policies(dir, n)?;
        thr_ours.push(throughput(ours.as_mut(), &batches, n, a.seconds));
        thr_tch.push(throughput(tch.as_mut(), &batches, n, a.seconds));
    }
    let speedup_throughput = thr_ours
        .iter()
        .zip(&thr_tch)
        .map(|(o, t)| (o.batch, o.decisions_per_s / t.decisions_per_s))
        .collect();
    Ok(ModelFigures {
        checkpoint: dir.display().to_string(),
        algo: setup.algo,
        obs_len: arch.obs_len,
        speedup_p50: lat_tch.p50_us / lat_ours.p50_us,
        auv_policy: PathFigures {
            batch1: lat_ours,
            throughput: thr_ours,
        },
        tch: PathFigures {
            batch1: lat_tch,
            throughput: thr_tch,
        },
        speedup_throughput,
    })
}

pub fn run(a: PolicyBenchArgs) -> Result<()> {
    if a.decisions == 0 || a.batches.contains(&0) {
        bail!("--decisions and every --batches entry must be at least 1");
    }
    if !(a.seconds.is_finite() && a.seconds > 0.0) {
        bail!("--seconds must be > 0");
    }
    let models = a
        .checkpoints
        .iter()
        .map(|d| model(d, &a))
        .collect::<Result<Vec<_>>>()?;
    if a.json {
        return print_json(&serde_json::json!({ "threads": 1, "models": models }));
    }
    let mut head = format!(
        "{:<44} {:<10} {:>10} {:>10}",
        "checkpoint", "path", "b1 p50 µs", "b1 p99 µs"
    );
    for n in &a.batches {
        head += &format!(" {:>13}", format!("b{n} dec/s"));
    }
    println!("{head}");
    for m in &models {
        for (path, f) in [("auv-policy", &m.auv_policy), ("tch", &m.tch)] {
            let mut line = format!(
                "{:<44} {:<10} {:>10.2} {:>10.2}",
                if path == "tch" { "" } else { &m.checkpoint },
                path,
                f.batch1.p50_us,
                f.batch1.p99_us
            );
            for t in &f.throughput {
                line += &format!(" {:>13.0}", t.decisions_per_s);
            }
            println!("{line}");
        }
        let mut line = format!(
            "{:<44} {:<10} {:>10.1}x {:>9}",
            "", "speed-up", m.speedup_p50, ""
        );
        for (_, s) in &m.speedup_throughput {
            line += &format!(" {:>12.1}x", s);
        }
        println!("{line}");
    }
    Ok(())
}
