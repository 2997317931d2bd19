//! What the feed-forward baselines ([`crate::dqn`], [`crate::trpo`]) share: the MLP, config
//! overrides, the run directory (same `episodes.jsonl` / `updates.jsonl` / `config.json` as PPO,
//! so `auv plot` overlays them), episode bookkeeping on a [`VecEnv`], checkpoints, and the
//! evaluation policy that `auv eval --checkpoint` builds from one.
//!
//! A baseline checkpoint is a directory like PPO's (`model.safetensors` + `meta.json`), but its
//! `meta.json` has `format = "auv-agents-baseline"` and names the algorithm, so the CLI can tell
//! the two apart before parsing either.

use crate::checkpoint::{self, META, WEIGHTS};
use crate::dqn::{self, DqnConfig};
use crate::error::{AgentError, Result};
use crate::model;
use crate::ppo::{argmax, sample, train_episode_seed, EpisodeLog};
use crate::train::{load_scene, TrainOptions, TrainReport};
use crate::trpo::{self, TrpoConfig};
use auv_bridge::env::{InProcessEnv, StepBatch, VecEnv};
use auv_bridge::eval::{run_episodes, EpisodeResult, EvalSummary, Policy};
use auv_bridge::SimConfig;
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_plugins::seed::{self, Stream};
use auv_schemas::{Outcome, NUM_ACTIONS};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

pub const FORMAT: &str = "auv-agents-baseline";
pub const FORMAT_VERSION: u32 = 1;
/// The paper's baselines, and ours (`+`): the same learners with what `cpm-lstm-ppo+` adds to
/// PPO (the rich observation, the shield, a warm start from `cpm-greedy`'s episodes).
pub const ALGOS: [&str; 4] = ["dqn", "trpo", "dqn+", "trpo+"];

pub fn is_baseline_algo(algo: &str) -> bool {
    ALGOS.contains(&algo)
}

/// `input -> 3 x tanh(width) -> out`: the paper's three fully connected tanh layers without
/// the LSTM, the same stack as the PPO heads.
pub use crate::model::mlp;

/// Applies a TOML file and `key=value` overrides (TOML value syntax, bare words as strings) on
/// top of `base`; unknown keys are errors through the config's `deny_unknown_fields`.
pub fn apply_overrides<T: Serialize + DeserializeOwned>(
    base: &T,
    file: Option<&Path>,
    sets: &[String],
) -> Result<T> {
    let bad = |m: String| AgentError::Other(format!("config: {m}"));
    let mut table = toml::Table::try_from(base).map_err(|e| bad(e.to_string()))?;
    let mut apply = |text: &str, origin: &str| -> Result<()> {
        let t: toml::Table = toml::from_str(text).map_err(|e| bad(format!("{origin}: {e}")))?;
        merge(&mut table, t);
        Ok(())
    };
    if let Some(p) = file {
        let text = std::fs::read_to_string(p).map_err(|e| AgentError::io(p, e))?;
        apply(&text, &p.display().to_string())?;
    }
    for kv in sets {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| bad(format!("`{kv}` is not key=value")))?;
        let (k, v) = (k.trim(), v.trim());
        let line = if toml::from_str::<toml::Table>(&format!("x = {v}")).is_ok() {
            format!("{k} = {v}")
        } else {
            format!("{k} = \"{v}\"")
        };
        apply(&line, "--set")?;
    }
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| bad(e.to_string()))
}

/// Merges `top` into `base`, table by table, so that `demos.episodes` and `demos.teacher` given
/// apart both apply.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Writes per-step `[f32]` slices into one tensor `[rows, len]`.
pub fn rows_tensor(data: &[f32], len: usize) -> Tensor {
    Tensor::from_slice(data).view([(data.len() / len.max(1)) as i64, len as i64])
}

/// Action values or logits with masked actions pushed to [`model::MASKED_LOGIT`].
pub fn masked(x: &Tensor, mask_bits: &[u8]) -> Tensor {
    x.masked_fill(
        &model::mask_tensor(mask_bits).logical_not(),
        model::MASKED_LOGIT,
    )
}

// ---------------------------------------------------------------------------------------------
// Run directory and logs (same files and field names as `train.rs`).

/// One line of `updates.jsonl`: the fields PPO's lines share, plus the algorithm's own stats.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateLine<S: Serialize> {
    pub update: u64,
    pub global_step: u64,
    pub episodes: u64,
    pub lr: f64,
    #[serde(flatten)]
    pub stats: S,
    pub env_steps_per_s: f64,
    pub rollout_s: f64,
    pub update_s: f64,
    pub recent_success_rate: Option<f64>,
    pub recent_mean_return: Option<f64>,
    pub recent_mean_length: Option<f64>,
}

pub struct RunFiles {
    pub out: PathBuf,
    ep: std::io::BufWriter<std::fs::File>,
    up: std::io::BufWriter<std::fs::File>,
    /// (success, return, length) of the last 100 training episodes.
    recent: VecDeque<(bool, f64, u32)>,
}

impl RunFiles {
    /// Creates `out` with `config.json`; refuses a directory that already holds a run.
    pub fn create(out: &Path, effective: &serde_json::Value) -> Result<Self> {
        if out.join("episodes.jsonl").exists() {
            return Err(AgentError::Other(format!(
                "{} already holds a run; choose another --out",
                out.display()
            )));
        }
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        let cfg_path = out.join("config.json");
        let text = serde_json::to_string_pretty(effective).unwrap_or_default();
        std::fs::write(&cfg_path, text).map_err(|e| AgentError::io(&cfg_path, e))?;
        let open = |name: &str| -> Result<std::io::BufWriter<std::fs::File>> {
            let p = out.join(name);
            let f = std::fs::File::create(&p).map_err(|e| AgentError::io(&p, e))?;
            Ok(std::io::BufWriter::new(f))
        };
        Ok(Self {
            out: out.to_path_buf(),
            ep: open("episodes.jsonl")?,
            up: open("updates.jsonl")?,
            recent: VecDeque::new(),
        })
    }

    fn line<T: Serialize>(w: &mut impl Write, v: &T, path: PathBuf) -> Result<()> {
        let s = serde_json::to_string(v).map_err(|e| AgentError::Other(e.to_string()))?;
        writeln!(w, "{s}").map_err(|e| AgentError::io(path, e))
    }

    pub fn episode(&mut self, e: &EpisodeLog) -> Result<()> {
        if self.recent.len() == 100 {
            self.recent.pop_front();
        }
        self.recent
            .push_back((e.outcome == Outcome::Success, e.ret, e.length));
        Self::line(&mut self.ep, e, self.out.join("episodes.jsonl"))
    }

    pub fn update<S: Serialize>(&mut self, u: &UpdateLine<S>) -> Result<()> {
        Self::line(&mut self.up, u, self.out.join("updates.jsonl"))?;
        self.ep
            .flush()
            .map_err(|e| AgentError::io(self.out.join("episodes.jsonl"), e))?;
        self.up
            .flush()
            .map_err(|e| AgentError::io(self.out.join("updates.jsonl"), e))
    }

    /// Success rate, mean return and mean length over the last 100 episodes.
    pub fn recent(&self) -> (Option<f64>, Option<f64>, Option<f64>) {
        if self.recent.is_empty() {
            return (None, None, None);
        }
        let n = self.recent.len() as f64;
        let s = self.recent.iter().filter(|w| w.0).count() as f64 / n;
        let r = self.recent.iter().map(|w| w.1).sum::<f64>() / n;
        let l = self.recent.iter().map(|w| w.2 as f64).sum::<f64>() / n;
        (Some(s), Some(r), Some(l))
    }
}

/// Episode bookkeeping over a batched env: training seeds (the same derivation as PPO's), raw
/// returns, and restarting finished envs.
pub struct Episodes {
    pub seed: u64,
    pub started: u64,
    pub done: u64,
    ret: Vec<f64>,
    ep_seed: Vec<u64>,
}

impl Episodes {
    pub fn new(seed: u64, envs: usize) -> Self {
        Self {
            seed,
            started: 0,
            done: 0,
            ret: vec![0.0; envs],
            ep_seed: vec![0; envs],
        }
    }

    pub fn start(&mut self, env: &mut dyn VecEnv, i: usize) -> Result<()> {
        let s = train_episode_seed(self.seed, self.started);
        self.started += 1;
        env.reset_one(i, s)?;
        self.ep_seed[i] = s;
        self.ret[i] = 0.0;
        Ok(())
    }

    pub fn start_all(&mut self, env: &mut dyn VecEnv) -> Result<()> {
        (0..env.num_envs()).try_for_each(|i| self.start(env, i))
    }

    /// After `env.step`: accumulates returns, logs and restarts the envs whose episode ended.
    /// `batch` is a copy of the step's batch (the final observations, before any reset).
    pub fn finish_step(
        &mut self,
        env: &mut dyn VecEnv,
        batch: &StepBatch,
        global_step: u64,
        on_episode: &mut dyn FnMut(&EpisodeLog) -> Result<()>,
    ) -> Result<()> {
        for i in 0..batch.reward.len() {
            self.ret[i] += batch.reward[i];
            if batch.done(i) {
                self.done += 1;
                on_episode(&EpisodeLog {
                    episode: self.done - 1,
                    global_step,
                    ret: self.ret[i],
                    length: batch.info[i].tick,
                    outcome: batch.info[i].outcome,
                    seed: self.ep_seed[i],
                })?;
                self.start(env, i)?;
            }
        }
        Ok(())
    }
}

/// The common prefix of a baseline training run: config file, env, episode bookkeeping.
pub struct RunSetup {
    pub sim: SimConfig,
    pub obs_len: usize,
    pub env: InProcessEnv,
    pub files: RunFiles,
    pub episodes: Episodes,
}

pub fn setup_run<C: Serialize>(
    algo: &str,
    cfg: &C,
    sim_of: impl FnOnce(auv_plugins::scene::Scene) -> SimConfig,
    envs: usize,
    opts: &TrainOptions,
) -> Result<RunSetup> {
    if opts.resume || opts.init.is_some() {
        return Err(AgentError::Other(format!(
            "{algo}: --resume and --init are implemented for PPO only"
        )));
    }
    let sim = sim_of(load_scene(&opts.scene)?);
    sim.validate()
        .map_err(|e| AgentError::Other(e.to_string()))?;
    let obs_len = sim.obs.len();
    let effective = serde_json::json!({
        "algo": algo, "scene": opts.scene, "seed": opts.seed, "total_steps": opts.total_steps,
        "init": null, "config": cfg, "obs_len": obs_len,
        "obs_layout_version": OBS_LAYOUT_VERSION,
    });
    let files = RunFiles::create(&opts.out, &effective)?;
    let mut env = InProcessEnv::new(sim.clone(), envs);
    let mut episodes = Episodes::new(opts.seed, envs);
    episodes.start_all(&mut env)?;
    Ok(RunSetup {
        sim,
        obs_len,
        env,
        files,
        episodes,
    })
}

// ---------------------------------------------------------------------------------------------
// Checkpoints.

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub version: u32,
    pub algo: String,
    pub obs_layout_version: u32,
    pub obs_len: usize,
    pub scene: String,
    pub seed: u64,
    /// The algorithm's configuration ([`DqnConfig`] or [`TrpoConfig`]).
    pub config: serde_json::Value,
    pub global_step: u64,
    pub updates: u64,
    pub episodes_done: u64,
    pub train_seconds: f64,
}

/// Saves the variables of `stores` (their names are already prefixed by their roots) and
/// `meta`, through a temporary directory like PPO's checkpoints.
pub fn save(dir: &Path, stores: &[&nn::VarStore], meta: &Meta) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| AgentError::io(&tmp, e))?;
    let mut named: Vec<(String, Tensor)> = stores.iter().flat_map(|s| s.variables()).collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    Tensor::write_safetensors(&named, tmp.join(WEIGHTS))?;
    let json = serde_json::to_string_pretty(meta).map_err(|e| AgentError::Other(e.to_string()))?;
    std::fs::write(tmp.join(META), json).map_err(|e| AgentError::io(tmp.join(META), e))?;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(&tmp, dir).map_err(|e| AgentError::io(dir, e))
}

/// Whether `path` (a checkpoint or run directory) holds a baseline checkpoint.
pub fn is_checkpoint(path: &Path) -> bool {
    checkpoint::resolve(path)
        .ok()
        .and_then(|d| std::fs::read_to_string(d.join(META)).ok())
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| v.get("format").and_then(|f| f.as_str()) == Some(FORMAT))
}

pub fn read_meta(dir: &Path) -> Result<Meta> {
    let p = dir.join(META);
    let text = std::fs::read_to_string(&p).map_err(|e| AgentError::io(&p, e))?;
    let meta: Meta = serde_json::from_str(&text)
        .map_err(|e| AgentError::ckpt(&p, format!("bad meta.json: {e}")))?;
    if meta.format != FORMAT || meta.version != FORMAT_VERSION {
        return Err(AgentError::ckpt(
            &p,
            format!(
                "format {} v{} is not {FORMAT} v{FORMAT_VERSION}",
                meta.format, meta.version
            ),
        ));
    }
    if meta.obs_layout_version != OBS_LAYOUT_VERSION {
        return Err(AgentError::ckpt(
            &p,
            format!(
                "observation layout v{} (this build has v{OBS_LAYOUT_VERSION})",
                meta.obs_layout_version
            ),
        ));
    }
    if !is_baseline_algo(&meta.algo) {
        return Err(AgentError::ckpt(
            &p,
            format!("unknown algorithm `{}`", meta.algo),
        ));
    }
    Ok(meta)
}

/// Copies the stored tensors into every variable of `vs`, checking names and shapes first.
pub fn load_into(dir: &Path, vs: &mut nn::VarStore) -> Result<()> {
    let p = dir.join(WEIGHTS);
    if !p.is_file() {
        return Err(AgentError::ckpt(&p, "missing"));
    }
    let stored: HashMap<String, Tensor> = Tensor::read_safetensors(&p)
        .map_err(|e| AgentError::ckpt(&p, format!("unreadable weights: {e}")))?
        .into_iter()
        .collect();
    let vars = vs.variables();
    for (name, var) in &vars {
        match stored.get(name) {
            None => return Err(AgentError::ckpt(&p, format!("tensor `{name}` is missing"))),
            Some(t) if t.size() != var.size() || t.kind() != var.kind() => {
                return Err(AgentError::ckpt(
                    &p,
                    format!(
                        "tensor `{name}` is {:?} {:?}, expected {:?} {:?}",
                        t.kind(),
                        t.size(),
                        var.kind(),
                        var.size()
                    ),
                ))
            }
            Some(_) => {}
        }
    }
    tch::no_grad(|| {
        for (name, var) in &vars {
            let mut v = var.shallow_clone();
            v.copy_(&stored[name]);
        }
    });
    Ok(())
}

/// How a [`FfPolicy`] picks among its network's six outputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pick {
    Argmax,
    /// Sample from the softmax of the outputs (TRPO's stochastic policy).
    Sample,
    /// A uniformly random allowed action with this probability, else the argmax (DQN).
    EpsGreedy(f64),
}

/// A feed-forward checkpoint as an evaluation policy: one forward per batch, masked actions are
/// never chosen.
pub struct FfPolicy {
    _vs: nn::VarStore,
    net: nn::Sequential,
    obs_len: usize,
    pick: Pick,
    rngs: Vec<ChaCha8Rng>,
}

impl FfPolicy {
    pub fn new(vs: nn::VarStore, net: nn::Sequential, obs_len: usize, pick: Pick) -> Self {
        Self {
            _vs: vs,
            net,
            obs_len,
            pick,
            rngs: Vec::new(),
        }
    }
}

impl Policy for FfPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        if self.rngs.len() <= env {
            self.rngs
                .resize_with(env + 1, || seed::rng(0, Stream::Policy));
        }
        self.rngs[env] = seed::rng(seed, Stream::Policy);
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        let n = actions
            .len()
            .min(batch.action_mask.len())
            .min(batch.obs.len() / self.obs_len.max(1));
        if n == 0 {
            return;
        }
        if self.rngs.len() < n {
            self.rngs.resize_with(n, || seed::rng(0, Stream::Policy));
        }
        let out = tch::no_grad(|| {
            let x = rows_tensor(&batch.obs[..n * self.obs_len], self.obs_len);
            let y = masked(&self.net.forward(&x), &batch.action_mask[..n]);
            let y = match self.pick {
                Pick::Sample => y.softmax(-1, Kind::Float),
                _ => y,
            };
            Vec::<f32>::try_from(y.view([-1])).unwrap_or_default()
        });
        if out.len() != n * NUM_ACTIONS {
            return;
        }
        for i in 0..n {
            let row = &out[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
            let rng = &mut self.rngs[i];
            let a = match self.pick {
                Pick::Argmax => argmax(row),
                Pick::Sample => sample(row, rng.random::<f32>()),
                Pick::EpsGreedy(eps) => {
                    if rng.random::<f64>() < eps {
                        random_allowed(batch.action_mask[i], rng)
                    } else {
                        argmax(row)
                    }
                }
            };
            actions[i] = a as u8;
        }
    }
}

/// A uniformly random action among those allowed by `mask` (any action if none is).
pub fn random_allowed(mask: u8, rng: &mut impl Rng) -> usize {
    let allowed: Vec<usize> = (0..NUM_ACTIONS).filter(|a| mask & (1 << a) != 0).collect();
    if allowed.is_empty() {
        rng.random_range(0..NUM_ACTIONS)
    } else {
        allowed[rng.random_range(0..allowed.len())]
    }
}

/// A loaded baseline checkpoint, ready to evaluate.
pub struct Loaded {
    pub dir: PathBuf,
    pub meta: Meta,
    pub sim_of: Box<dyn Fn(auv_plugins::scene::Scene) -> SimConfig>,
    pub policy: FfPolicy,
}

pub fn load(path: &Path, stochastic: bool) -> Result<Loaded> {
    let dir = checkpoint::resolve(path)?;
    let meta = read_meta(&dir)?;
    let p = dir.join(META);
    let bad = |e: serde_json::Error| AgentError::ckpt(&p, format!("bad config: {e}"));
    let mut vs = nn::VarStore::new(Device::Cpu);
    type SimOf = Box<dyn Fn(auv_plugins::scene::Scene) -> SimConfig>;
    let (net, sim_of, pick, expect): (_, SimOf, _, _) = match meta.algo.trim_end_matches('+') {
        "dqn" => {
            let cfg: DqnConfig = serde_json::from_value(meta.config.clone()).map_err(bad)?;
            cfg.validate()?;
            // Tiny per-step ops: more intra-op threads only add contention (as for PPO).
            tch::set_num_threads(cfg.torch_threads.max(1) as i32);
            let expect = cfg.obs_config().len();
            let net = dqn::q_net(&vs.root(), expect, &cfg);
            let pick = if stochastic {
                Pick::EpsGreedy(cfg.eps_end)
            } else {
                Pick::Argmax
            };
            (net, Box::new(move |s| cfg.sim_config(s)), pick, expect)
        }
        _ => {
            let cfg: TrpoConfig = serde_json::from_value(meta.config.clone()).map_err(bad)?;
            cfg.validate()?;
            tch::set_num_threads(cfg.torch_threads.max(1) as i32);
            let expect = cfg.obs_config().len();
            let net = trpo::policy_net(&vs.root(), expect, &cfg);
            let pick = if stochastic {
                Pick::Sample
            } else {
                Pick::Argmax
            };
            (net, Box::new(move |s| cfg.sim_config(s)), pick, expect)
        }
    };
    if expect != meta.obs_len {
        return Err(AgentError::ckpt(
            &p,
            format!(
                "obs_len {} does not match the configured observation ({expect})",
                meta.obs_len
            ),
        ));
    }
    load_into(&dir, &mut vs)?;
    let policy = FfPolicy::new(vs, net, meta.obs_len, pick);
    Ok(Loaded {
        dir,
        meta,
        sim_of,
        policy,
    })
}

/// The environment and policy of `auv eval --checkpoint` for a baseline checkpoint; returns
/// also the algorithm and the scene name.
pub fn eval_setup(
    path: &Path,
    scene: Option<&str>,
    stochastic: bool,
) -> Result<(SimConfig, FfPolicy, String, String)> {
    let l = load(path, stochastic)?;
    let scene_name = scene.unwrap_or(&l.meta.scene).to_string();
    let sim = (l.sim_of)(load_scene(&scene_name)?);
    Ok((sim, l.policy, l.meta.algo, scene_name))
}

/// Evaluates a baseline checkpoint over `episodes` episodes with seeds `episode_seed(seed, j)`.
#[allow(clippy::too_many_arguments)]
pub fn eval_checkpoint(
    path: &Path,
    scene: Option<&str>,
    episodes: u64,
    seed: u64,
    envs: usize,
    stochastic: bool,
    fixed_phase: bool,
) -> Result<(EvalSummary, Vec<EpisodeResult>, String, String)> {
    let (mut sim, mut policy, algo, scene) = eval_setup(path, scene, stochastic)?;
    sim.scene.fixed_phase |= fixed_phase;
    let min_steps = sim.scene.min_steps();
    let mut env = InProcessEnv::new(sim, envs.max(1));
    let results = run_episodes(&mut env, &mut policy, episodes, seed, |_| {})?;
    Ok((
        EvalSummary::from_results(&results, min_steps),
        results,
        algo,
        scene,
    ))
}

/// The report `auv train` prints, for a baseline run.
#[allow(clippy::too_many_arguments)]
pub fn report(
    opts: &TrainOptions,
    algo: &str,
    files: &RunFiles,
    global_step: u64,
    updates: u64,
    episodes: u64,
    wall_s: f64,
    rollout_s: f64,
    update_s: f64,
) -> TrainReport {
    let (sr, mr, _) = files.recent();
    TrainReport {
        out: opts.out.clone(),
        algo: algo.to_string(),
        scene: opts.scene.clone(),
        seed: opts.seed,
        global_step,
        updates,
        episodes,
        wall_s,
        env_steps_per_s: global_step as f64 / wall_s.max(1e-9),
        rollout_s,
        update_s,
        final_checkpoint: opts.out.join("final"),
        recent_success_rate: sr,
        recent_mean_return: mr,
    }
}

/// The `+` presets' changes to a baseline's defaults, as overrides.
const PLUS: [&str; 3] = ["obs_mode=rich", "shield=true", "demos.episodes=64"];

/// A baseline's defaults: the paper's comparison for `dqn` and `trpo`; with [`PLUS`] for
/// `dqn+` and `trpo+`.
fn preset<T: Serialize + DeserializeOwned>(base: T, algo: &str) -> Result<T> {
    if algo.ends_with('+') {
        let plus: Vec<String> = PLUS.iter().map(|s| s.to_string()).collect();
        apply_overrides(&base, None, &plus)
    } else {
        Ok(base)
    }
}

pub fn dqn_preset(algo: &str) -> Result<DqnConfig> {
    preset(DqnConfig::default(), algo)
}

pub fn trpo_preset(algo: &str) -> Result<TrpoConfig> {
    preset(TrpoConfig::default(), algo)
}

/// `auv train --algo dqn|trpo|dqn+|trpo+`: builds the configuration from the CLI's overrides
/// and trains.
pub fn train(
    algo: &str,
    file: Option<&Path>,
    sets: &[String],
    envs: Option<usize>,
    opts: &TrainOptions,
) -> Result<TrainReport> {
    match algo {
        "dqn" | "dqn+" => {
            let mut cfg = apply_overrides(&dqn_preset(algo)?, file, sets)?;
            if let Some(e) = envs {
                cfg.envs = e;
            }
            cfg.validate()?;
            dqn::train_as(algo, &cfg, opts)
        }
        "trpo" | "trpo+" => {
            let mut cfg = apply_overrides(&trpo_preset(algo)?, file, sets)?;
            if let Some(e) = envs {
                cfg.envs = e;
            }
            cfg.validate()?;
            trpo::train_as(algo, &cfg, opts)
        }
        other => Err(AgentError::Other(format!("`{other}` is not a baseline"))),
    }
}

// ---------------------------------------------------------------------------------------------
// Demonstrations (ours, beyond the paper): the warm start PPO's `cpm-lstm-ppo+` uses.

/// Teacher demonstrations for a baseline: `episodes` episodes of the scripted `teacher`
/// (`crate::bc::demos`) before learning starts. Off (`None`) in the paper's comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoConfig {
    pub episodes: usize,
    /// `cpm-greedy` (the planner PPO clones), `shield-greedy`, `cpm-lookahead` or `oracle`.
    pub teacher: String,
    /// TRPO: epochs of cross-entropy on the demonstrations before the first rollout. DQN:
    /// gradient steps on demonstrations alone before the first transition of its own.
    pub pretrain: usize,
    pub lr: f64,
    /// DQN only: share of every minibatch drawn from the demonstrations, which are never
    /// overwritten (DQfD).
    pub fraction: f64,
    /// DQN only: the large-margin loss `max_a [Q(s,a) + margin (a != a_E)] - Q(s,a_E)` on the
    /// demonstrated transitions, weighted by `margin_weight` (0 turns it off).
    pub margin: f64,
    pub margin_weight: f64,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            episodes: 64,
            teacher: "cpm-greedy".into(),
            pretrain: 50,
            lr: 1e-3,
            fraction: 0.25,
            margin: 0.8,
            margin_weight: 1.0,
        }
    }
}

impl DemoConfig {
    pub fn validate(&self, algo: &str) -> Result<()> {
        let ok = self.episodes > 0
            && self.lr > 0.0
            && self.lr.is_finite()
            && (0.0..1.0).contains(&self.fraction)
            && self.margin >= 0.0
            && self.margin_weight >= 0.0;
        if ok {
            Ok(())
        } else {
            Err(crate::config::ConfigError::Invalid(format!(
                "{algo}: demos need episodes > 0, lr > 0, fraction in [0, 1), margin and \
                 margin_weight >= 0"
            ))
            .into())
        }
    }

    /// Records the demonstrations on `sim` (seeds disjoint from training and evaluation).
    pub fn record(&self, sim: &SimConfig, seed: u64, envs: usize) -> Result<Vec<crate::bc::Demo>> {
        let mut sim = sim.clone();
        // The planners read the action-conditioned CPM; the observation is unchanged by it.
        sim.cpm.action_conditioned = true;
        let demos = crate::bc::demos(&sim, &self.teacher, self.episodes, seed, envs)?;
        if !demos.iter().any(|d| d.outcome == Outcome::Success) {
            return Err(AgentError::Other(format!(
                "demos: {} succeeded in none of {} episodes",
                self.teacher, self.episodes
            )));
        }
        Ok(demos)
    }
}

/// The labelled steps of successful demonstrations whose action the mask allows:
/// `(obs [n * len], action [n], mask [n])`.
pub fn demo_steps(demos: &[crate::bc::Demo]) -> (Vec<f32>, Vec<i64>, Vec<u8>) {
    let (mut obs, mut act, mut mask) = (vec![], vec![], vec![]);
    for d in demos.iter().filter(|d| d.outcome == Outcome::Success) {
        let l = d.obs.len() / d.actions.len().max(1);
        for t in (0..d.actions.len()).filter(|&t| d.labelled(t)) {
            obs.extend_from_slice(&d.obs[t * l..(t + 1) * l]);
            act.push(d.actions[t]);
            mask.push(d.mask[t]);
        }
    }
    (obs, act, mask)
}

/// Fits the logits of `net` to the demonstrated actions by masked cross-entropy (`epochs`
/// passes of Adam, minibatches of 256); returns the final epoch's (loss, accuracy).
pub fn clone_policy(
    net: &nn::Sequential,
    vs: &nn::VarStore,
    demos: &[crate::bc::Demo],
    epochs: usize,
    lr: f64,
    rng: &mut impl Rng,
) -> Result<(f64, f64)> {
    use nn::OptimizerConfig;
    use rand::seq::SliceRandom;
    let (obs, act, mask) = demo_steps(demos);
    let n = act.len();
    if n == 0 {
        return Err(AgentError::Other("demos: no labelled step to clone".into()));
    }
    let l = obs.len() / n;
    let x = rows_tensor(&obs, l);
    let a = Tensor::from_slice(&act);
    let m = model::mask_tensor(&mask);
    let mut opt = nn::Adam::default().build(vs, lr)?;
    let mut order: Vec<i64> = (0..n as i64).collect();
    let (mut loss, mut acc) = (f64::NAN, f64::NAN);
    for _ in 0..epochs {
        order.shuffle(rng);
        let (mut sl, mut sa, mut nb) = (0.0, 0.0, 0.0);
        for mb in order.chunks(256) {
            let idx = Tensor::from_slice(mb);
            let logp = model::masked_log_softmax(
                &net.forward(&x.index_select(0, &idx)),
                &m.index_select(0, &idx),
            );
            let ai = a.index_select(0, &idx);
            let ce = -logp.gather(-1, &ai.unsqueeze(-1), false).mean(Kind::Float);
            opt.zero_grad();
            ce.backward();
            opt.step();
            let hit = tch::no_grad(|| logp.argmax(-1, false).eq_tensor(&ai).to_kind(Kind::Float));
            sl += f64::try_from(ce.detach())?;
            sa += f64::try_from(hit.mean(Kind::Float))?;
            nb += 1.0;
        }
        (loss, acc) = (sl / nb, sa / nb);
    }
    Ok((loss, acc))
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn random_allowed_respects_the_mask() {
        let mut rng = seed::rng(3, Stream::Policy);
        for _ in 0..200 {
            let a = random_allowed(0b001010, &mut rng);
            assert!(a == 1 || a == 3);
        }
    }

    #[test]
    fn bad_checkpoints_are_errors() {
        let dir = std::env::temp_dir().join(format!("auv-baseline-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert!(load(&dir, false).is_err());
        std::fs::write(dir.join(META), "{not json").unwrap();
        assert!(!is_checkpoint(&dir));
        assert!(load(&dir, false).is_err());
        let meta = Meta {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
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
        assert!(is_checkpoint(&dir));
        // No weights file.
        assert!(matches!(
            load(&dir, false),
            Err(AgentError::Checkpoint { .. })
        ));
        // Weights of the wrong shape.
        Tensor::write_safetensors(
            &[(
                "q.l0.weight",
                Tensor::zeros([3, 3], (Kind::Float, Device::Cpu)),
            )],
            dir.join(WEIGHTS),
        )
        .unwrap();
        assert!(matches!(
            load(&dir, false),
            Err(AgentError::Checkpoint { .. })
        ));
        std::fs::write(dir.join(WEIGHTS), b"garbage").unwrap();
        assert!(matches!(
            load(&dir, false),
            Err(AgentError::Checkpoint { .. })
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
