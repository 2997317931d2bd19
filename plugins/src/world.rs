//! The world of an episode: every setting that shapes what the plugins compute, in one value.

use crate::cpm::CpmParams;
use crate::observation::ObsConfig;
use crate::reward::RewardParams;
use crate::scene::Scene;
use crate::sonar::SonarConfig;
use auv_schemas::ObsMode;

/// Everything that configures an environment; each plugin takes its part
/// ([`crate::graph::from_world`]).
#[derive(Debug, Clone, PartialEq)]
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

impl WorldConfig {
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
