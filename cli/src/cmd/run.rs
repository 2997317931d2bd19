//! `auv run`: one co-simulated episode.

use super::common::{print_json, WorldArgs};
use anyhow::Result;
use auv_bridge::cli::{AgentSide, AgentSideArgs};
use auv_bridge::eval::{policy_by_name, prepare_world, Policy, PolicyName};
use auv_bridge::SimConfig;
use auv_plugins::scene::Scene;
use clap::Args;
use std::time::Duration;

#[derive(Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scripted policy: greedy, cpm-greedy, random, shield-greedy, cpm-lookahead or oracle; the
    /// world gets what it reads (the shield, the rich observation, the action-conditioned CPM).
    #[arg(long, default_value = "cpm-greedy")]
    pub policy: PolicyName,
    /// A trained checkpoint instead of --policy; the world's observation, shield and reward
    /// settings come from it.
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// With --checkpoint: sample actions (seeded per episode) instead of the argmax.
    #[arg(long, requires = "checkpoint")]
    pub stochastic: bool,
    /// Also print every obstacle's track.
    #[arg(long)]
    pub tracks: bool,
    #[arg(long)]
    pub json: bool,
    /// The bus carrying the plugins (default in-process); zenoh and iceoryx2 spawn `auv plugin` peers.
    #[command(flatten)]
    pub bus: auv_bridge::cli::BusArgs,
    /// Join plugin peers started elsewhere instead of spawning them.
    #[arg(long)]
    pub join: bool,
    #[command(flatten)]
    pub agent: AgentSideArgs,
}

/// The checkpoint's world on the scene of `world`, under the conditions its flags give (the
/// sonar, the CPM's tracker, coasting and guard, the shield's fallback). Spawned peers get it
/// whole as `--world-json`, so every setting reaches them, a randomised sonar included.
fn checkpoint_world(ck: &auv_policy::Trained, world: &WorldArgs) -> Result<SimConfig> {
    world.reject_for_checkpoint()?;
    let mut scene = Scene::load(world.scene_or(&ck.scene))?;
    scene.fixed_phase |= world.fixed_phase;
    let mut config = ck.sim_config(scene);
    world.apply_conditions(&mut config)?;
    Ok(config)
}

pub fn run(a: RunArgs) -> Result<()> {
    let external = a.agent.agent == AgentSide::External;
    let ck = a
        .checkpoint
        .as_deref()
        .map(auv_policy::Trained::load)
        .transpose()?;
    // With an external agent the world is exactly what the flags say (`--action-conditioned`
    // for a cpm-greedy agent).
    let mut config = match &ck {
        Some(ck) => checkpoint_world(ck, &a.world)?,
        None => a.world.config()?,
    };
    if !external && ck.is_none() {
        prepare_world(a.policy.as_str(), &mut config)?;
    }
    let name = match (&a.checkpoint, external) {
        (_, true) => "external agent".to_string(),
        (Some(c), _) => c.display().to_string(),
        (None, _) => a.policy.to_string(),
    };
    let mut policy: Option<Box<dyn Policy>> = match (ck, external) {
        (_, true) => None,
        (Some(ck), _) => Some(ck.into_policy(1, a.stochastic)),
        (None, _) => Some(policy_by_name(a.policy.as_str(), &config, 1)?),
    };
    let hosting = if a.join {
        auv_bridge::cosim::Hosting::Join
    } else {
        auv_bridge::cosim::Hosting::Processes {
            exe: std::env::current_exe()?,
            extra: Vec::new(),
        }
    };
    let run = auv_bridge::cli::record_over_bus_with(
        &config,
        &a.bus,
        hosting,
        a.seed,
        policy.as_deref_mut().map(|p| p as &mut dyn Policy),
        a.tracks,
        Duration::from_secs(5),
        Duration::from_secs_f64(a.agent.agent_timeout),
    )?;
    let rec = &run.rec;
    if a.json {
        print_json(&run.json(a.tracks)?)?;
    } else {
        println!(
            "{} on {} (seed {}): {} after {} steps, return {:.1}",
            name,
            config.scene.name,
            a.seed,
            rec.outcome.as_str(),
            rec.steps,
            rec.ret
        );
    }
    // After the result: a sensor fault under `abort` exits non-zero.
    run.check()
}
