//! One environment: the plugins composed in tick order (ARCHITECTURE.md, "One tick").
//!
//! ```text
//! action ─▶ vehicle ─pose─▶ obstacles ─truth─▶ sonar ─frame─▶ cpm ─ratings─▶ reward ─▶ observation
//! ```
//!
//! [`Tick`] holds every message of one tick, so that a recorder or a transport can sit between
//! any two plugins without a plugin changing.

use auv_plugins::cpm::{Cpm, CpmParams};
use auv_plugins::observation::{ObsConfig, Observer};
use auv_plugins::obstacles::Obstacles;
use auv_plugins::reward::{Reward, RewardParams};
use auv_plugins::scene::Scene;
use auv_plugins::sonar::{Sonar, SonarConfig};
use auv_plugins::vehicle::Vehicle;
use auv_schemas::{
    Action, CpmRatings, ObsMode, ObservationMsg, ObstacleTruth, Outcome, Pose, RewardMsg,
    SonarFrame, Stamp,
};

/// Everything that configures an environment. Each plugin takes its part.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    pub scene: Scene,
    pub obs: ObsConfig,
    pub sonar: SonarConfig,
    pub cpm: CpmParams,
    pub reward: RewardParams,
}

impl SimConfig {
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

    pub fn validate(&self) -> Result<(), String> {
        self.sonar.validate()?;
        self.cpm.validate()?;
        if self.obs.k > 64 {
            return Err(format!("{} detection slots is more than 64", self.obs.k));
        }
        Ok(())
    }
}

/// All messages of one tick. `reward` is `None` on the reset tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    pub pose: Pose,
    pub truth: ObstacleTruth,
    pub frame: SonarFrame,
    pub ratings: CpmRatings,
    pub reward: Option<RewardMsg>,
    pub obs: ObservationMsg,
}

impl Tick {
    pub fn outcome(&self) -> Outcome {
        self.reward.map(|r| r.outcome).unwrap_or(Outcome::Running)
    }
}

/// The plugins of one environment, stepped in lockstep.
#[derive(Debug, Clone)]
pub struct Sim {
    env: u32,
    episode: u64,
    tick: u32,
    vehicle: Vehicle,
    obstacles: Obstacles,
    sonar: Sonar,
    cpm: Cpm,
    reward: Reward,
    observer: Observer,
    pub(crate) last: Option<Tick>,
}

impl Sim {
    pub fn new(config: &SimConfig, env: u32) -> Self {
        let scene = &config.scene;
        let cpm = CpmParams {
            action_conditioned: config.action_conditioned_cpm(),
            ..config.cpm.clone()
        };
        Self {
            env,
            episode: 0,
            tick: 0,
            vehicle: Vehicle::new(scene),
            obstacles: Obstacles::new(scene),
            sonar: Sonar::new(config.sonar),
            cpm: Cpm::new(cpm),
            reward: Reward::new(scene, config.reward.clone()),
            observer: Observer::new(scene, config.obs, config.sonar.range, config.cpm.clone()),
            last: None,
        }
    }

    pub fn stamp(&self) -> Stamp {
        Stamp::new(self.env, self.episode, self.tick)
    }

    /// Starts episode `episode` from `seed`: the tick-0 messages.
    pub fn reset(&mut self, episode: u64, seed: u64) -> &Tick {
        self.episode = episode;
        self.tick = 0;
        let stamp = self.stamp();
        let pose = self.vehicle.reset(stamp);
        let truth = self.obstacles.reset(stamp, seed);
        self.sonar.reset(seed);
        let frame = self.sonar.step(&pose, &truth);
        self.cpm.reset();
        let ratings = self.cpm.step(&pose, &frame);
        self.reward.reset(&pose);
        let obs = self.observer.step(&pose, &frame, &ratings);
        self.last.insert(Tick {
            pose,
            truth,
            frame,
            ratings,
            reward: None,
            obs,
        })
    }

    /// One tick with `action`.
    pub fn step(&mut self, action: Action) -> &Tick {
        self.tick += 1;
        let stamp = self.stamp();
        let pose = self.vehicle.step(stamp, action);
        let truth = self.obstacles.step(stamp);
        let frame = self.sonar.step(&pose, &truth);
        let ratings = self.cpm.step(&pose, &frame);
        let reward = self.reward.step(&pose, &truth, &ratings);
        let obs = self.observer.step(&pose, &frame, &ratings);
        self.last.insert(Tick {
            pose,
            truth,
            frame,
            ratings,
            reward: Some(reward),
            obs,
        })
    }

    pub fn last(&self) -> Option<&Tick> {
        self.last.as_ref()
    }
}
