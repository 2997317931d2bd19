//! `auv agent`: the policy as its own bus peer; scripted (`--policy`) or trained (`--checkpoint`).
//! The same command is the slim `auv-agent` binary (no plotting, no libtorch), the one to put on
//! a vehicle's computer.

use anyhow::{bail, Result};
use auv_bridge::cli::AgentArgs;
use auv_plugins::scene::Scene;
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Clone, Debug)]
pub struct AgentCmd {
    #[command(flatten)]
    pub base: AgentArgs,
    /// A trained checkpoint (a run directory or a checkpoint folder) instead of `--policy`; the
    /// master's world must be the checkpoint's (e.g. `--obs rich --shield` for cpm-lstm-ppo+).
    #[arg(long, conflicts_with = "policy")]
    pub checkpoint: Option<PathBuf>,
    /// With --checkpoint: sample actions (seeded per episode) instead of the argmax.
    #[arg(long, requires = "checkpoint")]
    pub stochastic: bool,
}

pub fn run(a: AgentCmd) -> Result<()> {
    let Some(ck) = &a.checkpoint else {
        return auv_bridge::cli::agent(a.base);
    };
    if a.base.policy.is_some() {
        bail!("give either --policy or --checkpoint");
    }
    let ck = auv_policy::Trained::load(ck)?;
    let bus = a.base.open_bus()?;
    let mut scene = Scene::load(a.base.world.scene_or(&ck.scene))?;
    scene.fixed_phase |= a.base.world.fixed_phase;
    let config = ck.sim_config(scene);
    let mut policy = ck.into_policy(a.base.envs.max(1), a.stochastic);
    auv_bridge::cli::agent_with(&a.base, &bus, &config, policy.as_mut(), false)
}
