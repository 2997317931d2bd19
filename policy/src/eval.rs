//! A checkpoint evaluated in the world it was trained for, without libtorch: what `auv eval
//! --checkpoint`, `auv run --checkpoint`, `auv agent --checkpoint` and the experiment runner's
//! evaluations use.

use crate::checkpoint::resolve;
use crate::error::{PolicyError, Result};
use crate::policy::Checkpoint;
use auv_bridge::env::InProcessEnv;
use auv_bridge::eval::{run_episodes, EpisodeResult, EvalSummary, Policy};
use auv_bridge::SimConfig;
use auv_plugins::scene::Scene;
use auv_plugins::world::WorldSettings;
use std::path::Path;

/// A checkpoint with the world it was trained in, checked to fit each other (a valid
/// configuration whose observation the network reads).
pub struct Trained {
    /// The preset that trained it (`cpm-lstm-ppo+`, `dqn`, ...).
    pub algo: String,
    /// The scene it was trained on.
    pub scene: String,
    /// Its observation, shield, sonar, CPM and reward settings.
    pub world: WorldSettings,
    pub checkpoint: Checkpoint,
}

impl Trained {
    /// The checkpoint at `path` (a checkpoint or run directory).
    pub fn load(path: &Path) -> Result<Self> {
        let checkpoint = Checkpoint::load(path)?;
        let world = checkpoint.meta.world(&checkpoint.dir)?;
        Ok(Self {
            algo: checkpoint.meta.algo().to_string(),
            scene: checkpoint.meta.scene().to_string(),
            world,
            checkpoint,
        })
    }

    /// The environment configuration the checkpoint was trained for, on `scene`.
    pub fn sim_config(&self, scene: Scene) -> SimConfig {
        self.world.on(scene)
    }

    /// The evaluation policy for `num_envs` environments (see [`Checkpoint::into_policy`]).
    pub fn into_policy(self, num_envs: usize, stochastic: bool) -> Box<dyn Policy + Send> {
        self.checkpoint.into_policy(num_envs, stochastic)
    }
}

/// A scene by name or path.
pub fn load_scene(name: &str) -> Result<Scene> {
    Scene::load(name).map_err(|e| PolicyError::Scene(e.to_string()))
}

/// A checkpoint as an evaluation policy, with the environment it is evaluated in.
pub struct EvalSetup {
    pub sim: SimConfig,
    pub policy: Box<dyn Policy + Send>,
    /// The algorithm that trained the checkpoint.
    pub algo: String,
    /// The scene `sim` is built on.
    pub scene: String,
}

/// The checkpoint at `path` (PPO or baseline; a checkpoint or run directory) with its own
/// observation, shield and reward settings on `scene` (default: the scene it was trained on),
/// for `envs` environments; `stochastic` samples actions instead of taking the best.
pub fn eval_setup(
    path: &Path,
    scene: Option<&str>,
    envs: usize,
    stochastic: bool,
) -> Result<EvalSetup> {
    let trained = Trained::load(&resolve(path)?)?;
    let scene = scene.unwrap_or(&trained.scene).to_string();
    let sim = trained.sim_config(load_scene(&scene)?);
    let algo = trained.algo.clone();
    Ok(EvalSetup {
        sim,
        policy: trained.into_policy(envs.max(1), stochastic),
        algo,
        scene,
    })
}

/// Runs `setup`'s policy over `episodes` episodes of `envs` environments with seeds
/// `episode_seed(seed, j)`; `fixed_phase` starts every obstacle at the same phase.
pub fn evaluate(
    mut setup: EvalSetup,
    episodes: u64,
    seed: u64,
    envs: usize,
    fixed_phase: bool,
) -> Result<(EvalSummary, Vec<EpisodeResult>)> {
    setup.sim.scene.fixed_phase |= fixed_phase;
    let min_steps = setup.sim.scene.min_steps();
    let mut env = InProcessEnv::new(setup.sim, envs.max(1));
    let results = run_episodes(&mut env, setup.policy.as_mut(), episodes, seed, |_| {})?;
    Ok((EvalSummary::from_results(&results, min_steps), results))
}

/// Evaluates a checkpoint: [`eval_setup`] then [`evaluate`].
pub fn eval_checkpoint(
    path: &Path,
    scene: Option<&str>,
    episodes: u64,
    seed: u64,
    envs: usize,
    stochastic: bool,
    fixed_phase: bool,
) -> Result<(EvalSummary, Vec<EpisodeResult>)> {
    let setup = eval_setup(path, scene, envs, stochastic)?;
    evaluate(setup, episodes, seed, envs, fixed_phase)
}
