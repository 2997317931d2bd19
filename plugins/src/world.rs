//! The world of an episode: every setting that shapes what the plugins compute, in one value.
//!
//! A world travels to another process as one JSON value ([`WorldConfig::to_json`]): the scene
//! as the TOML text it was parsed from, and every plugin's parameters. The receiving side
//! parses and validates it ([`WorldConfig::from_json`]) and builds the same graph.

use crate::cpm::CpmParams;
use crate::observation::ObsConfig;
use crate::reward::RewardParams;
use crate::scene::Scene;
use crate::sonar::SonarConfig;
use auv_schemas::ObsMode;
use serde::{Deserialize, Serialize};

/// Everything that configures an environment; each plugin takes its part
/// ([`crate::graph::from_world`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(into = "WorldWire", try_from = "WorldWire")]
pub struct WorldConfig {
    pub scene: Scene,
    pub obs: ObsConfig,
    pub sonar: SonarConfig,
    pub cpm: CpmParams,
    pub reward: RewardParams,
}

/// Why a world configuration is not usable.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid world configuration: {0}")]
pub struct WorldError(pub String);

/// The scene of a world on the wire: its text and the one setting applied after loading.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneWire {
    toml: String,
    fixed_phase: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct WorldWire {
    scene: SceneWire,
    obs: ObsConfig,
    sonar: SonarConfig,
    cpm: CpmParams,
    reward: RewardParams,
}

impl From<WorldConfig> for WorldWire {
    fn from(w: WorldConfig) -> Self {
        Self {
            scene: SceneWire {
                fixed_phase: w.scene.fixed_phase,
                toml: w.scene.source,
            },
            obs: w.obs,
            sonar: w.sonar,
            cpm: w.cpm,
            reward: w.reward,
        }
    }
}

impl TryFrom<WorldWire> for WorldConfig {
    type Error = WorldError;
    fn try_from(w: WorldWire) -> Result<Self, WorldError> {
        let mut scene =
            Scene::parse(&w.scene.toml, "<world scene>").map_err(|e| WorldError(e.to_string()))?;
        scene.fixed_phase = w.scene.fixed_phase;
        let world = Self {
            scene,
            obs: w.obs,
            sonar: w.sonar,
            cpm: w.cpm,
            reward: w.reward,
        };
        world.validate()?;
        Ok(world)
    }
}

impl WorldConfig {
    /// The world as one JSON value, for another process ([`WorldConfig::from_json`]).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a world serialises: its maps have string keys")
    }

    /// Parses and validates a world written by [`WorldConfig::to_json`].
    pub fn from_json(text: &str) -> Result<Self, WorldError> {
        serde_json::from_str(text).map_err(|e| WorldError(format!("world JSON: {e}")))
    }

    /// Paper defaults on `scene`; `cpm.auv_radius` follows the scene.
    pub fn new(scene: Scene) -> Self {
        let cpm = CpmParams {
            auv_radius: scene.auv_radius,
            ..CpmParams::default()
        };
        Self {
            scene,
            obs: ObsConfig::default(),
            sonar: SonarConfig::default(),
            cpm,
            reward: RewardParams::default(),
        }
    }

    /// The action-conditioned CPM runs when asked for, or when the rich observation or the
    /// shield reads it.
    pub fn action_conditioned_cpm(&self) -> bool {
        self.cpm.action_conditioned || self.obs.mode == ObsMode::Rich || self.obs.shield
    }

    /// The CPM's parameters as the CPM plugin runs them.
    pub fn cpm_as_run(&self) -> CpmParams {
        CpmParams {
            action_conditioned: self.action_conditioned_cpm(),
            ..self.cpm.clone()
        }
    }

    pub fn validate(&self) -> Result<(), WorldError> {
        self.sonar.validate().map_err(WorldError)?;
        self.cpm.validate().map_err(WorldError)?;
        if self.obs.k > 64 {
            return Err(WorldError(format!(
                "{} detection slots is more than 64",
                self.obs.k
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpm::Tracker;

    #[test]
    fn a_world_travels_as_json_and_comes_back_equal() {
        for name in Scene::builtin_names() {
            let mut w = WorldConfig::new(Scene::load(name).unwrap());
            w.scene.fixed_phase = true;
            w.obs.mode = ObsMode::Rich;
            w.obs.shield = true;
            w.obs.shield_g = Some(-0.7);
            w.sonar = SonarConfig::realistic();
            w.cpm.tracker = Tracker::FILTERED;
            w.reward.rating = [0.2, 0.1, -1.0, -3.0];
            let back = WorldConfig::from_json(&w.to_json()).unwrap();
            assert_eq!(back, w, "{name}");
            assert_eq!(
                crate::graph::from_world(&back),
                crate::graph::from_world(&w)
            );
        }
    }

    #[test]
    fn a_bad_world_is_an_error_that_says_why() {
        let w = WorldConfig::new(Scene::load("corridor").unwrap());
        let mut v: serde_json::Value = serde_json::from_str(&w.to_json()).unwrap();
        v["sonar"]["detection_probability"] = 2.0.into();
        let e = WorldConfig::from_json(&v.to_string()).unwrap_err();
        assert!(e.to_string().contains("detection probability"), "{e}");
        v["sonar"]["detection_probability"] = 1.0.into();
        v["obs"]["slots"] = 3.into();
        let e = WorldConfig::from_json(&v.to_string()).unwrap_err();
        assert!(e.to_string().contains("slots"), "{e}");
        assert!(WorldConfig::from_json("{").is_err());
    }
}
