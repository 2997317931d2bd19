//! The algorithms by name, for the command line and the experiment runner alike: resolving a
//! configuration (preset, TOML file, `--set` overrides, environment count), training it, and
//! loading any checkpoint as an evaluation policy through tch: the reference that
//! `auv_policy::eval` (what `auv eval --checkpoint` runs) is checked against.

use crate::baseline::{FfPolicy, Pick};
use crate::checkpoint::{self, BaselineConfig, Checkpoint, Kind};
use crate::config::{apply_overrides, PpoConfig};
use crate::dqn::{self, DqnConfig};
use crate::error::{AgentError, Result};
use crate::run::{load_scene, TrainOptions, TrainReport};
use crate::train;
use crate::trpo::{self, TrpoConfig};
use auv_bridge::eval::{EpisodeResult, EvalSummary};
use auv_bridge::SimConfig;
use auv_plugins::scene::Scene;
use std::path::Path;
use tch::{nn, Device};

/// A resolved configuration of any algorithm.
#[derive(Debug, Clone, PartialEq)]
pub enum AlgoConfig {
    Ppo(PpoConfig),
    /// `algo` is the preset (`dqn` or `dqn+`), whose name the run's files carry.
    Dqn {
        algo: String,
        cfg: DqnConfig,
    },
    Trpo {
        algo: String,
        cfg: TrpoConfig,
    },
}

impl AlgoConfig {
    /// The preset `algo` with a TOML file, `--set` overrides and an environment count on top;
    /// validated.
    pub fn resolve(
        algo: &str,
        file: Option<&Path>,
        sets: &[String],
        envs: Option<usize>,
    ) -> Result<Self> {
        match algo {
            "dqn" | "dqn+" => {
                let mut cfg = apply_overrides(&DqnConfig::preset(algo)?, file, sets)?;
                if let Some(e) = envs {
                    cfg.envs = e;
                }
                cfg.validate()?;
                Ok(Self::Dqn {
                    algo: algo.to_string(),
                    cfg,
                })
            }
            "trpo" | "trpo+" => {
                let mut cfg = apply_overrides(&TrpoConfig::preset(algo)?, file, sets)?;
                if let Some(e) = envs {
                    cfg.envs = e;
                }
                cfg.validate()?;
                Ok(Self::Trpo {
                    algo: algo.to_string(),
                    cfg,
                })
            }
            _ => Ok(Self::Ppo(PpoConfig::resolve(algo, file, sets, envs)?)),
        }
    }

    pub fn algo(&self) -> &str {
        match self {
            Self::Ppo(c) => &c.algo,
            Self::Dqn { algo, .. } | Self::Trpo { algo, .. } => algo,
        }
    }

    pub fn is_baseline(&self) -> bool {
        !matches!(self, Self::Ppo(_))
    }

    /// The configuration as JSON: what `config.json` records and experiment hashes cover.
    pub fn to_json(&self) -> Result<serde_json::Value> {
        let v = match self {
            Self::Ppo(c) => serde_json::to_value(c),
            Self::Dqn { cfg, .. } => serde_json::to_value(cfg),
            Self::Trpo { cfg, .. } => serde_json::to_value(cfg),
        };
        v.map_err(|e| AgentError::json(self.algo(), e))
    }

    /// The configuration as JSON in the form whose hash names an experiment step: as
    /// configuration format 1 wrote it wherever its keys can express the world.
    pub fn hash_view(&self) -> Result<serde_json::Value> {
        use crate::config::format1::{hash_view, Flavour};
        let flavour = match self {
            Self::Ppo(_) => Flavour::Ppo,
            _ => Flavour::Baseline,
        };
        Ok(hash_view(self.to_json()?, flavour))
    }

    pub fn envs(&self) -> usize {
        match self {
            Self::Ppo(c) => c.envs,
            Self::Dqn { cfg, .. } => cfg.envs,
            Self::Trpo { cfg, .. } => cfg.envs,
        }
    }

    pub fn torch_threads(&self) -> usize {
        match self {
            Self::Ppo(c) => c.torch_threads,
            Self::Dqn { cfg, .. } => cfg.torch_threads,
            Self::Trpo { cfg, .. } => cfg.torch_threads,
        }
    }

    /// Transitions per rollout (DQN has none: it steps and learns in turn).
    pub fn rollout_steps(&self) -> Option<usize> {
        match self {
            Self::Ppo(c) => Some(c.rollout_steps),
            Self::Dqn { .. } => None,
            Self::Trpo { cfg, .. } => Some(cfg.rollout_steps),
        }
    }

    /// Trains into `opts.out` (PPO: ignored on resume, where the run's own configuration is
    /// used).
    pub fn train(&self, opts: &TrainOptions) -> Result<TrainReport> {
        if self.is_baseline() && opts.distributed.is_some() {
            return Err(AgentError::Other(format!(
                "distributed training (--workers, auv learner) is PPO only; {} trains in process",
                self.algo()
            )));
        }
        if self.is_baseline() && opts.bus.is_some() {
            return Err(AgentError::Other(format!(
                "--bus trains PPO only; {} steps its environments in process",
                self.algo()
            )));
        }
        match self {
            Self::Ppo(c) => train::train(c.clone(), opts),
            Self::Dqn { algo, cfg } => dqn::train_as(algo, cfg, opts),
            Self::Trpo { algo, cfg } => trpo::train_as(algo, cfg, opts),
        }
    }
}

pub use auv_policy::eval::{evaluate, EvalSetup};

/// The checkpoint at `path` (PPO or baseline; a checkpoint or run directory) with its own
/// observation, shield and reward settings on `scene` (default: the scene it was trained on),
/// for `envs` environments, its network in tch; `stochastic` samples actions instead of taking
/// the best.
pub fn eval_setup(
    path: &Path,
    scene: Option<&str>,
    envs: usize,
    stochastic: bool,
) -> Result<EvalSetup> {
    match checkpoint::kind(path)? {
        Kind::Ppo => {
            let ck = Checkpoint::load(path)?;
            let scene = scene.unwrap_or(&ck.meta.scene).to_string();
            let sim = ck.sim_config(load_scene(&scene)?);
            let algo = ck.meta.config.algo.clone();
            Ok(EvalSetup {
                sim,
                policy: Box::new(ck.into_policy(envs.max(1), stochastic)),
                algo,
                scene,
            })
        }
        Kind::Baseline => {
            let (meta, sim_of, policy) = load_baseline(path, stochastic)?;
            let scene = scene.unwrap_or(&meta.scene).to_string();
            Ok(EvalSetup {
                sim: sim_of(load_scene(&scene)?),
                policy: Box::new(policy),
                algo: meta.algo,
                scene,
            })
        }
    }
}

/// Evaluates a checkpoint through tch over `episodes` episodes with seeds
/// `episode_seed(seed, j)`; `fixed_phase` starts every obstacle at the same phase.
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
    Ok(evaluate(setup, episodes, seed, envs, fixed_phase)?)
}

type SimOf = Box<dyn Fn(Scene) -> SimConfig>;

/// A DQN or TRPO checkpoint: its meta, the environment it was trained for (by scene) and its
/// network as a policy.
fn load_baseline(
    path: &Path,
    stochastic: bool,
) -> Result<(checkpoint::BaselineMeta, SimOf, FfPolicy)> {
    let dir = checkpoint::resolve(path)?;
    let meta = checkpoint::read_baseline_meta(&dir)?;
    let mut vs = nn::VarStore::new(Device::Cpu);
    let (net, sim_of, pick): (_, SimOf, _) = match meta.config(&dir)? {
        BaselineConfig::Dqn(cfg) => {
            // Tiny per-step ops: more intra-op threads only add contention (as for PPO).
            tch::set_num_threads(cfg.torch_threads.max(1) as i32);
            let net = dqn::q_net(&vs.root(), meta.obs_len, &cfg);
            let pick = if stochastic {
                Pick::EpsGreedy(cfg.eps_end)
            } else {
                Pick::Argmax
            };
            (net, Box::new(move |s| cfg.sim_config(s)), pick)
        }
        BaselineConfig::Trpo(cfg) => {
            tch::set_num_threads(cfg.torch_threads.max(1) as i32);
            let net = trpo::policy_net(&vs.root(), meta.obs_len, &cfg);
            let pick = if stochastic {
                Pick::Sample
            } else {
                Pick::Argmax
            };
            (net, Box::new(move |s| cfg.sim_config(s)), pick)
        }
    };
    checkpoint::load_weights(&dir, &mut vs)?;
    let policy = FfPolicy::new(vs, net, meta.obs_len, pick);
    Ok((meta, sim_of, policy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baseline::DemoConfig;
    use crate::checkpoint::{
        BaselineMeta, BASELINE_FORMAT, BASELINE_FORMAT_VERSION, META, WEIGHTS,
    };
    use auv_plugins::observation::OBS_LAYOUT_VERSION;
    use tch::{Kind as TensorKind, Tensor};

    #[test]
    fn overrides_apply_and_reject_unknown_keys() {
        let c = apply_overrides(
            &DqnConfig::default(),
            None,
            &["lr=1e-3".into(), "double = true".into()],
        )
        .unwrap();
        assert_eq!((c.lr, c.double), (1e-3, true));
        assert!(apply_overrides(&DqnConfig::default(), None, &["nonsense=1".into()]).is_err());
        assert!(apply_overrides(&DqnConfig::default(), None, &["lr=abc".into()]).is_err());
        // Dotted keys given apart merge into one table; the rest keeps its defaults.
        let c = apply_overrides(
            &TrpoConfig::default(),
            None,
            &["demos.episodes=8".into(), "demos.teacher=oracle".into()],
        )
        .unwrap();
        let d = c.demos.unwrap();
        assert_eq!((d.episodes, d.teacher.as_str()), (8, "oracle"));
        assert_eq!(d.lr, DemoConfig::default().lr);
        assert!(apply_overrides(&TrpoConfig::default(), None, &["demos.nope=1".into()]).is_err());
        let bad = apply_overrides(&DqnConfig::default(), None, &["demos.fraction=1.5".into()]);
        assert!(bad.unwrap().validate().is_err());
    }

    #[test]
    fn names_resolve_to_their_algorithm() {
        let r = |a: &str| AlgoConfig::resolve(a, None, &[], Some(2)).unwrap();
        assert!(matches!(r("cpm-lstm-ppo+"), AlgoConfig::Ppo(c) if c.envs == 2));
        assert!(
            matches!(r("dqn+"), AlgoConfig::Dqn { cfg, .. } if cfg.world.obs.shield && cfg.envs == 2)
        );
        assert!(matches!(r("trpo"), AlgoConfig::Trpo { cfg, .. } if !cfg.world.obs.shield));
        assert_eq!(r("trpo+").algo(), "trpo+");
        assert!(AlgoConfig::resolve("dqn++", None, &[], None).is_err());
    }

    #[test]
    fn bad_baseline_checkpoints_are_errors() {
        let dir = std::env::temp_dir().join(format!("auv-baseline-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert!(eval_setup(&dir, None, 1, false).is_err());
        std::fs::write(dir.join(META), "{not json").unwrap();
        assert!(checkpoint::kind(&dir).is_err());
        assert!(load_baseline(&dir, false).is_err());
        let meta = BaselineMeta {
            format: BASELINE_FORMAT.into(),
            version: BASELINE_FORMAT_VERSION,
            algo: "dqn".into(),
            obs_layout_version: OBS_LAYOUT_VERSION,
            obs_len: 6,
            scene: "corridor".into(),
            seed: 0,
            config: serde_json::to_value(DqnConfig::default()).unwrap(),
            global_step: 0,
            updates: 0,
            episodes_done: 0,
            train_seconds: 0.0,
        };
        std::fs::write(dir.join(META), serde_json::to_string(&meta).unwrap()).unwrap();
        assert_eq!(checkpoint::kind(&dir).unwrap(), Kind::Baseline);
        // No weights file.
        assert!(matches!(
            load_baseline(&dir, false),
            Err(AgentError::Checkpoint { .. })
        ));
        // Weights of the wrong shape.
        Tensor::write_safetensors(
            &[(
                "q.l0.weight",
                Tensor::zeros([3, 3], (TensorKind::Float, Device::Cpu)),
            )],
            dir.join(WEIGHTS),
        )
        .unwrap();
        assert!(matches!(
            load_baseline(&dir, false),
            Err(AgentError::Checkpoint { .. })
        ));
        std::fs::write(dir.join(WEIGHTS), b"garbage").unwrap();
        assert!(matches!(
            load_baseline(&dir, false),
            Err(AgentError::Checkpoint { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
