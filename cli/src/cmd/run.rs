//! `auv run`: one co-simulated episode.

use super::common::{print_json, WorldArgs};
use anyhow::Result;
use auv_bridge::episode::record_episode;
use auv_bridge::eval::ScriptedPolicy;
use auv_plugins::policy::ScriptedKind;
use clap::Args;
use serde_json::json;

#[derive(Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scripted policy: greedy, cpm-greedy or random.
    #[arg(long, default_value = "cpm-greedy")]
    pub policy: ScriptedKind,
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
}

pub fn run(a: RunArgs) -> Result<()> {
    let mut config = a.world.config()?;
    config.cpm.action_conditioned |= a.policy == ScriptedKind::CpmGreedy;
    let mut policy = ScriptedPolicy::new(a.policy, &config, 1).map_err(anyhow::Error::msg)?;
    let rec = if a.bus.bus == auv_bridge::bus::BusKind::InProcess
        && a.bus.record.is_none()
        && a.bus.sonar == auv_bridge::cli::SonarSource::Emulated
    {
        record_episode(&config, a.seed, &mut policy, a.tracks)?
    } else {
        let hosting = if a.join {
            auv_bridge::cosim::Hosting::Join
        } else {
            auv_bridge::cosim::Hosting::Processes {
                exe: std::env::current_exe()?,
                extra: Vec::new(),
            }
        };
        let mut peers = a.world.clone();
        peers.action_conditioned |= config.cpm.action_conditioned;
        let world = peers.to_args();
        auv_bridge::cli::record_over_bus(
            &config,
            world,
            &a.bus,
            hosting,
            a.seed,
            a.policy,
            a.tracks,
            std::time::Duration::from_secs(5),
        )?
    };
    if a.json {
        let mut v = json!({"outcome": rec.outcome.as_str(), "steps": rec.steps, "return": rec.ret, "path": rec.path});
        if a.tracks {
            v["obstacles"] = serde_json::to_value(&rec.obstacles)?;
        }
        print_json(&v)
    } else {
        println!(
            "{} on {} (seed {}): {} after {} steps, return {:.1}",
            a.policy.name(),
            config.scene.name,
            a.seed,
            rec.outcome.as_str(),
            rec.steps,
            rec.ret
        );
        Ok(())
    }
}
