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

/// A world without its scene: what a training configuration carries under `world`, with
/// every constant of the sonar, the CPM, the observation and the reward as a key (the paper's
/// values by default). The CPM's AUV radius is the scene's, so it is not a key here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldSettings {
    /// Every episode's obstacles start at their first end point (the paper's one fixed
    /// scene), instead of at a phase drawn from the episode's seed.
    pub fixed_phase: bool,
    pub obs: ObsConfig,
    pub sonar: SonarConfig,
    pub cpm: CpmSettings,
    pub reward: RewardParams,
}

/// [`CpmParams`] less the AUV radius, which follows the scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CpmSettings {
    pub m: u32,
    pub gamma: f64,
    pub levels: [f64; 3],
    pub scores: [f64; 4],
    pub fractions: [f64; 3],
    pub distance: crate::cpm::DistanceMode,
    pub action_conditioned: bool,
    #[serde(skip_serializing_if = "crate::cpm::Tracker::is_paper")]
    pub tracker: crate::cpm::Tracker,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub coasting_in_action_g: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub guard: Option<crate::cpm::Guard>,
}

impl Default for CpmSettings {
    fn default() -> Self {
        Self::from_params(&CpmParams::default())
    }
}

impl CpmSettings {
    fn from_params(p: &CpmParams) -> Self {
        Self {
            m: p.m,
            gamma: p.gamma,
            levels: p.levels,
            scores: p.scores,
            fractions: p.fractions,
            distance: p.distance,
            action_conditioned: p.action_conditioned,
            tracker: p.tracker,
            coasting_in_action_g: p.coasting_in_action_g,
            guard: p.guard,
        }
    }

    fn with_radius(&self, auv_radius: f64) -> CpmParams {
        CpmParams {
            m: self.m,
            gamma: self.gamma,
            levels: self.levels,
            scores: self.scores,
            fractions: self.fractions,
            distance: self.distance,
            auv_radius,
            action_conditioned: self.action_conditioned,
            tracker: self.tracker,
            coasting_in_action_g: self.coasting_in_action_g,
            guard: self.guard,
        }
    }
}

impl Default for WorldSettings {
    fn default() -> Self {
        Self {
            fixed_phase: false,
            obs: ObsConfig::default(),
            sonar: SonarConfig::default(),
            cpm: CpmSettings::default(),
            reward: RewardParams::default(),
        }
    }
}

impl WorldSettings {
    /// These settings on `scene` (checked by [`WorldSettings::validate`], not here).
    pub fn on(&self, mut scene: Scene) -> WorldConfig {
        scene.fixed_phase |= self.fixed_phase;
        WorldConfig {
            cpm: self.cpm.with_radius(scene.auv_radius),
            scene,
            obs: self.obs,
            sonar: self.sonar,
            reward: self.reward.clone(),
        }
    }

    /// Checks every setting (the scene is checked when it loads).
    pub fn validate(&self) -> Result<(), WorldError> {
        self.sonar.validate().map_err(WorldError)?;
        let radius = CpmParams::default().auv_radius;
        self.cpm
            .with_radius(radius)
            .validate()
            .map_err(WorldError)?;
        if self.obs.k > 64 {
            return Err(WorldError(format!(
                "{} detection slots is more than 64",
                self.obs.k
            )));
        }
        let [low, high] = self.reward.return_limits;
        if !(low < high) {
            return Err(WorldError(format!(
                "reward.return_limits [{low}, {high}] must be [low, high] with low < high"
            )));
        }
        if let Some(g) = self.obs.shield_g {
            let below = self.cpm.guard.is_some_and(|g| g.below_floor);
            let low = if below { -2.0 } else { -1.0 };
            if !(low..=1.0).contains(&g) {
                let hint = if below {
                    ""
                } else {
                    "; below -1 only a guard that marks contact below the floor \
                     (cpm.guard = { ..., below_floor = true }) has anything to mask"
                };
                return Err(WorldError(format!(
                    "obs.shield_g = {g} must lie in [{low}, 1] (a fraction of G_max){hint}"
                )));
            }
        }
        Ok(())
    }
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

    /// The world less its scene.
    pub fn settings(&self) -> WorldSettings {
        WorldSettings {
            fixed_phase: self.scene.fixed_phase,
            obs: self.obs,
            sonar: self.sonar,
            cpm: CpmSettings::from_params(&self.cpm),
            reward: self.reward.clone(),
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
        self.settings().validate()?;
        // The radius, which the settings leave to the scene.
        self.cpm.validate().map_err(WorldError)?;
        if self.cpm.tracker.alpha_beta().is_some_and(|p| p.walls) {
            self.scene.walls().map_err(|why| {
                WorldError(format!(
                    "the tracker's `walls` reflect every track off one box, and scene `{}` has none: {why}",
                    self.scene.name
                ))
            })?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpm::Tracker;

    #[test]
    fn a_walls_tracker_needs_a_scene_with_one_box_of_walls() {
        let two_regions = r#"
name = "two-regions"
[world]
min = [-4, -1, 0]
max = [4, 11, 6]
start = [0, 0, 3]
target = [0, 8, 3]
[[obstacle]]
center = [-2, 4, 3]
half_extents = [0.5, 0.5, 0.5]
motion = { kind = "bounce", velocity = [0.1, 0, 0], region_min = [-4, -1, 0], region_max = [0, 11, 6] }
[[obstacle]]
center = [2, 6, 3]
half_extents = [0.5, 0.5, 0.5]
motion = { kind = "bounce", velocity = [0.1, 0, 0] }
"#;
        let mut w = WorldConfig::new(Scene::parse(two_regions, "t.toml").unwrap());
        w.cpm.tracker = Tracker::parse("alpha-beta:0.3,0.1,2.5,15").unwrap();
        assert_eq!(w.validate(), Ok(()));
        w.cpm.tracker = Tracker::parse("alpha-beta:0.3,0.1,2.5,15,walls").unwrap();
        let e = w.validate().unwrap_err().to_string();
        assert!(
            e.contains("`walls`")
                && e.contains("two-regions")
                && e.contains("obstacle[1] bounces in"),
            "{e}"
        );
    }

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

    #[test]
    fn a_shield_below_minus_one_needs_a_guard_that_marks_below_the_floor() {
        let mut w = WorldConfig::new(Scene::load("random").unwrap());
        w.obs.shield = true;
        w.obs.shield_g = Some(-1.5);
        let e = w.validate().unwrap_err().to_string();
        assert!(e.contains("below_floor"), "{e}");
        w.cpm.guard = Some(crate::cpm::Guard::new(8, 0.2));
        assert!(w.validate().is_err(), "a guard at the floor is not enough");
        w.cpm.guard = Some(crate::cpm::Guard::parse("8,0.2,below").unwrap());
        w.validate().unwrap();
        w.obs.shield_g = Some(-2.5);
        assert!(w.validate().unwrap_err().to_string().contains("[-2, 1]"));
    }
}
