//! The shield's threshold against a planner that trusts it: `shield-greedy` (the closest-first
//! greedy move among the moves the shield allows) on one scene, for each `shield_g` given.
//!
//! ```sh
//! cargo run --release -p auv-agents --example shield_sweep -- multi-dynamic 200 0.2 -0.6 -0.7
//! cargo run --release -p auv-agents --example shield_sweep -- dense 200 -0.7 --realistic
//! ```
//! One JSON line per threshold: the `auv eval` summary, evaluation seed 1000000.

use anyhow::{bail, Context, Result};
use auv_bridge::eval::{run_episodes, EvalSummary};
use auv_bridge::{InProcessEnv, SimConfig};
use auv_plugins::scene::Scene;

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let realistic = args.iter().any(|a| a == "--realistic");
    args.retain(|a| a != "--realistic");
    if args.len() < 3 {
        bail!("usage: shield_sweep SCENE EPISODES SHIELD_G... [--realistic]");
    }
    let scene = Scene::load(&args[0])?;
    let episodes: u64 = args[1].parse().context("EPISODES")?;
    for g in &args[2..] {
        let g: f64 = g.parse().with_context(|| format!("SHIELD_G `{g}`"))?;
        let mut sim = SimConfig::new(scene.clone());
        sim.cpm.action_conditioned = true;
        sim.obs.shield = true;
        sim.obs.shield_g = Some(g);
        if realistic {
            sim.sonar = auv_plugins::sonar::SonarConfig::realistic();
        }
        let min_steps = sim.scene.min_steps();
        let mut policy = auv_agents::bc::ShieldGreedy::new(&sim);
        let mut env = InProcessEnv::new(sim, 16);
        let results = run_episodes(&mut env, &mut policy, episodes, 1_000_000, |_| {})?;
        let summary = EvalSummary::from_results(&results, min_steps);
        println!(
            "{{\"shield_g\":{g},\"realistic_sonar\":{realistic},\"summary\":{}}}",
            serde_json::to_string(&summary)?
        );
    }
    Ok(())
}
