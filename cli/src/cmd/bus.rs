//! The bus side of `auv`: `plugin <name>` and `run --bus zenoh|iceoryx2` (owned by the bus).

use super::common::WorldArgs;
use clap::ValueEnum;

/// The flags that rebuild `w` in a spawned `auv plugin` peer (see `auv_bridge::cli::PeerWorld`).
pub fn world_args(w: &WorldArgs, action_conditioned: bool) -> Vec<String> {
    let name = |v: Option<clap::builder::PossibleValue>| v.map(|p| p.get_name().to_string()).unwrap_or_default();
    let mut a = vec!["--scene".to_string(), w.scene.clone(), "--obs".into(), name(w.obs.to_possible_value()), "--distance".into(), name(w.distance.to_possible_value())];
    for (on, f) in [(w.fixed_phase, "--fixed-phase"), (w.shield, "--shield"), (w.realistic_sonar, "--realistic-sonar"), (w.no_cpm_reward, "--no-cpm-reward"), (action_conditioned, "--action-conditioned")] {
        if on {
            a.push(f.into());
        }
    }
    for (f, v) in [("--sonar-range", w.sonar_range), ("--sonar-noise", w.sonar_noise), ("--sonar-pd", w.sonar_pd)] {
        if let Some(v) = v {
            a.extend([f.into(), format!("{v:?}")]);
        }
    }
    a
}
