//! `auv eval`: many seeded episodes, outcome counts, success with a 95 % interval, path efficiency.

use super::common::{print_json, WorldArgs};
use anyhow::{bail, Result};
use auv_bridge::eval::{policy_by_name, prepare_world, run_episodes, EvalSummary, PolicyName};
use auv_bridge::{InProcessEnv, VecEnv};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Scripted policy: greedy, cpm-greedy, random, shield-greedy (greedy among the moves the
    /// shield allows; turns --shield on), cpm-lookahead (A* on the CPM's predictions; turns
    /// --obs rich on) or oracle (ground-truth A*, a bound).
    #[arg(long, default_value = "cpm-greedy")]
    pub policy: PolicyName,
    /// Number of episodes; episode i uses a seed derived from --seed and i.
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Base seed of the evaluation (keep it disjoint from training seeds).
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    /// Environments stepped together.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Evaluate a trained checkpoint (a run directory or a checkpoint folder) instead of a
    /// scripted policy; its observation, shield and reward settings come with it.
    #[arg(long, conflicts_with = "policy")]
    pub checkpoint: Option<std::path::PathBuf>,
    /// With --checkpoint: sample actions instead of taking the argmax.
    #[arg(long, requires = "checkpoint")]
    pub stochastic: bool,
    /// `paper`: the paper's protocol, one fixed scene (as --fixed-phase) and, for a
    /// checkpoint, sampled actions (as --stochastic; DQN: epsilon-greedy at its final
    /// epsilon). Unset: seeded obstacle phases (a checkpoint trained in a fixed scene keeps
    /// it), and the argmax.
    #[arg(long, value_enum)]
    pub protocol: Option<auv_bridge::eval::Protocol>,
    /// Write one JSON line per episode to this file.
    #[arg(long)]
    pub episodes_out: Option<std::path::PathBuf>,
    #[arg(long)]
    pub json: bool,
}

pub fn progress(total: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

pub fn run(a: EvalArgs) -> Result<()> {
    if a.envs == 0 {
        bail!("--envs must be at least 1");
    }
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let protocol = a.protocol.unwrap_or_default();
    if let Some(ck) = &a.checkpoint {
        a.world.reject_for_checkpoint()?;
        let mut setup = auv_policy::eval::eval_setup(
            ck,
            a.world.scene.as_deref(),
            a.envs,
            a.stochastic || protocol.sampled_actions(),
        )?;
        // The sonar, the tracker, the guard and the fallback are the evaluation's conditions.
        a.world.apply_conditions(&mut setup.sim)?;
        let (summary, results) = auv_policy::eval::evaluate(
            setup,
            a.episodes,
            a.seed,
            a.envs,
            a.world.fixed_phase || protocol.fixed_phase(),
        )?;
        write_episodes(a.episodes_out.as_deref(), &results)?;
        return report(
            &summary,
            a.protocol,
            a.json,
            &format!(
                "{} on {}",
                ck.display(),
                a.world.scene_or("its training scene")
            ),
        );
    }
    let mut config = a.world.config()?;
    config.scene.fixed_phase |= protocol.fixed_phase();
    prepare_world(a.policy.as_str(), &mut config)?;
    let min_steps = config.scene.min_steps();
    let mut env = InProcessEnv::new(config.clone(), a.envs.min(a.episodes as usize));
    let mut policy = policy_by_name(a.policy.as_str(), &config, env.num_envs())?;
    let pb = progress(a.episodes, a.policy.as_str());
    let mut successes = 0u64;
    let mut done = 0u64;
    let results = run_episodes(&mut env, policy.as_mut(), a.episodes, a.seed, |r| {
        done += 1;
        successes += (r.outcome == auv_schemas::Outcome::Success) as u64;
        pb.inc(1);
        pb.set_message(format!(
            "success {:.1} %",
            100.0 * successes as f64 / done as f64
        ));
    })?;
    pb.finish_and_clear();
    write_episodes(a.episodes_out.as_deref(), &results)?;
    report(
        &EvalSummary::from_results(&results, min_steps),
        a.protocol,
        a.json,
        &format!("{} on {}", a.policy, config.scene.name),
    )
}

fn write_episodes(
    path: Option<&std::path::Path>,
    results: &[auv_bridge::eval::EpisodeResult],
) -> Result<()> {
    let Some(path) = path else { return Ok(()) };
    let mut out = String::new();
    for r in results {
        out.push_str(&serde_json::to_string(r)?);
        out.push('\n');
    }
    std::fs::write(path, out).map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}

/// Prints a summary as JSON or as a short table; the protocol when one was asked for.
pub fn report(
    s: &EvalSummary,
    protocol: Option<auv_bridge::eval::Protocol>,
    json: bool,
    what: &str,
) -> Result<()> {
    if json {
        #[derive(serde::Serialize)]
        struct WithProtocol<'a> {
            #[serde(flatten)]
            summary: &'a EvalSummary,
            #[serde(skip_serializing_if = "Option::is_none")]
            protocol: Option<&'static str>,
        }
        return print_json(&WithProtocol {
            summary: s,
            protocol: protocol.map(|p| p.name()),
        });
    }
    match protocol {
        Some(p) => println!("{what}: {} episodes, {p} protocol", s.episodes),
        None => println!("{what}: {} episodes", s.episodes),
    }
    println!(
        "  success {} ({:.2} %, 95 % CI {:.2}-{:.2} %)",
        s.success,
        100.0 * s.success_rate,
        100.0 * s.ci95[0],
        100.0 * s.ci95[1]
    );
    println!(
        "  collision {}, out of bounds {}, time limit {}",
        s.collision, s.out_of_bounds, s.time_limit
    );
    if s.return_limit + s.time_limit_failure > 0 {
        println!(
            "  return limit {}, time limit as failure {}",
            s.return_limit, s.time_limit_failure
        );
    }
    if s.fallback_moves > 0 {
        println!(
            "  fallback moves {} in {} episodes (no plan: the policy took its declared fallback)",
            s.fallback_moves, s.fallback_episodes
        );
    }
    match (s.avg_steps_success, s.path_efficiency) {
        (Some(a), Some(e)) => println!("  avg steps of successes {a:.1}, path efficiency {e:.3}"),
        _ => println!("  no successful episode"),
    }
    Ok(())
}
