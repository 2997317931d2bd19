//! Episodes and evaluation: drive a [`VecEnv`] with a [`Policy`], count outcomes, and report
//! success with a Wilson 95 % interval and path efficiency (SPEC §9).

use crate::env::{EnvError, StepBatch, VecEnv};
use crate::sim::SimConfig;
use auv_plugins::policy::{greedy_order, Scripted, ScriptedKind};
use auv_plugins::seed::episode_seed;
use auv_schemas::Outcome;
use serde::Serialize;

/// Every scripted policy, by the name each command and file takes (`--policy`, `bc_teacher`,
/// an experiment's `policy`).
pub const POLICY_NAMES: [&str; 6] = [
    "greedy",
    "cpm-greedy",
    "random",
    "shield-greedy",
    "cpm-lookahead",
    "oracle",
];

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PolicyError {
    #[error("unknown scripted policy `{0}` (one of {names})", names = POLICY_NAMES.join(", "))]
    Unknown(String),
    #[error(
        "`{0}`: only cpm-lookahead takes an option, its A* node budget per plan \
         (cpm-lookahead:EXPANSIONS, a whole number from 1 to {max}; default {default})",
        default = auv_plugins::lookahead::LookaheadParams::default().max_expansions,
        max = auv_plugins::lookahead::MAX_EXPANSIONS
    )]
    BadOption(String),
    /// The world does not compute what the policy reads ([`prepare_world`] turns it on).
    #[error("{policy} reads {reads}: set {setting}")]
    WorldLacks {
        policy: &'static str,
        reads: &'static str,
        setting: &'static str,
    },
}

/// A name of [`POLICY_NAMES`], with its option if it takes one (`cpm-lookahead:200000`),
/// checked when parsed (for command-line arguments).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PolicyName(String);

impl PolicyName {
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::str::FromStr for PolicyName {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self, PolicyError> {
        kind(s).map(|_| Self(s.to_string()))
    }
}

impl std::fmt::Display for PolicyName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

enum Kind {
    Scripted(ScriptedKind),
    ShieldGreedy,
    /// With its A* node budget per plan, when given.
    Lookahead(Option<usize>),
    Oracle,
}

fn kind(spec: &str) -> Result<Kind, PolicyError> {
    let (name, option) = match spec.split_once(':') {
        Some((n, o)) => (n, Some(o)),
        None => (spec, None),
    };
    let kind = match name {
        "greedy" => Kind::Scripted(ScriptedKind::Greedy),
        "cpm-greedy" => Kind::Scripted(ScriptedKind::CpmGreedy),
        "random" => Kind::Scripted(ScriptedKind::Random),
        "shield-greedy" => Kind::ShieldGreedy,
        "cpm-lookahead" => Kind::Lookahead(None),
        "oracle" => Kind::Oracle,
        _ => return Err(PolicyError::Unknown(spec.to_string())),
    };
    match (kind, option) {
        (k, None) => Ok(k),
        (Kind::Lookahead(_), Some(o)) => match o.parse::<usize>() {
            Ok(n) if (1..=auv_plugins::lookahead::MAX_EXPANSIONS).contains(&n) => {
                Ok(Kind::Lookahead(Some(n)))
            }
            _ => Err(PolicyError::BadOption(spec.to_string())),
        },
        (_, Some(_)) => Err(PolicyError::BadOption(spec.to_string())),
    }
}

/// Turns on in `config` what policy `name` reads, and nothing else: the action-conditioned CPM
/// for `cpm-greedy`, the shield for `shield-greedy`, the rich observation for `cpm-lookahead`.
pub fn prepare_world(name: &str, config: &mut SimConfig) -> Result<(), PolicyError> {
    match kind(name)? {
        Kind::Scripted(ScriptedKind::CpmGreedy) => config.cpm.action_conditioned = true,
        Kind::ShieldGreedy => ShieldGreedy::prepare(config),
        Kind::Lookahead(_) => LookaheadPolicy::prepare(config),
        Kind::Scripted(_) | Kind::Oracle => {}
    }
    Ok(())
}

/// Whether policy `name` needs the action-conditioned CPM in each step (an agent peer then
/// waits for it on the bus). False for an unknown name.
pub fn reads_action_g(name: &str) -> bool {
    matches!(
        kind(name),
        Ok(Kind::Scripted(ScriptedKind::CpmGreedy) | Kind::ShieldGreedy | Kind::Lookahead(_))
    )
}

/// Policy `name` for `envs` environments of `config`; an error when `config` lacks what it
/// reads (see [`prepare_world`]).
pub fn policy_by_name(
    name: &str,
    config: &SimConfig,
    envs: usize,
) -> Result<Box<dyn Policy + Send>, PolicyError> {
    Ok(match kind(name)? {
        Kind::Scripted(k) => Box::new(ScriptedPolicy::new(k, config, envs)?),
        Kind::ShieldGreedy => {
            if !config.obs.shield {
                return Err(PolicyError::WorldLacks {
                    policy: "shield-greedy",
                    reads: "the shield's action mask",
                    setting: "obs.shield (--shield)",
                });
            }
            Box::new(ShieldGreedy::new(config))
        }
        Kind::Lookahead(expansions) => Box::new(LookaheadPolicy::with_budget(config, expansions)?),
        Kind::Oracle => Box::new(OraclePolicy::new(config, envs)),
    })
}

/// The planner of a `cpm-lookahead` or `cpm-lookahead:EXPANSIONS` spec, for a caller that
/// needs it as such (DAgger's closed-loop teacher); `None` for any other policy.
pub fn lookahead_by_name(
    spec: &str,
    config: &SimConfig,
) -> Result<Option<LookaheadPolicy>, PolicyError> {
    match kind(spec)? {
        Kind::Lookahead(expansions) => LookaheadPolicy::with_budget(config, expansions).map(Some),
        _ => Ok(None),
    }
}

/// Anything that chooses actions for a batch of environments.
pub trait Policy {
    /// Environment `env` starts a new episode with `seed` (reset recurrent state here).
    fn begin(&mut self, env: usize, seed: u64);
    /// Writes one action per environment; entries of done environments are ignored.
    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]);
    /// Moves of environment `env`'s episode so far that the policy chose by its declared
    /// fallback instead of a plan: the oracle's in an episode it found no plan for,
    /// cpm-lookahead's on ticks it found none within its node budget. 0 for a policy without
    /// a fallback.
    fn fallback_moves(&self, _env: usize) -> u64 {
        0
    }
}

/// A batch of scripted planners, one per environment.
pub struct ScriptedPolicy {
    planners: Vec<Scripted>,
}

impl ScriptedPolicy {
    /// Planners for `config`; `cpm-greedy` needs `config.cpm.action_conditioned` (or an
    /// observation that turns it on), else this is an error rather than a silent `greedy`.
    pub fn new(
        kind: ScriptedKind,
        config: &SimConfig,
        num_envs: usize,
    ) -> Result<Self, PolicyError> {
        let planners: Vec<Scripted> = (0..num_envs)
            .map(|_| Scripted::new(kind, &config.scene, config.cpm.clone()))
            .collect();
        if planners
            .first()
            .is_some_and(|p| p.needs_action_conditioned_cpm())
            && !config.action_conditioned_cpm()
        {
            return Err(PolicyError::WorldLacks {
                policy: kind.name(),
                reads: "the action-conditioned CPM",
                setting: "cpm.action_conditioned (--action-conditioned)",
            });
        }
        Ok(Self { planners })
    }
}

impl Policy for ScriptedPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        self.planners[env].reset(seed);
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        for (i, p) in self.planners.iter_mut().enumerate() {
            let info = &batch.info[i];
            actions[i] = p.act(&info.pose, info.action_g.as_ref()).index();
        }
    }
}

/// `shield-greedy`: the first move of the greedy planners' order ([`greedy_order`]) that the
/// shield allows (`action_mask`). It reads only what a
/// learner's environment gives. A yardstick for shield thresholds (`auv eval --policy
/// shield-greedy --shield --shield-g G`) and a behaviour-cloning teacher
/// (`bc_teacher = "shield-greedy"`).
pub struct ShieldGreedy {
    target: [i32; 3],
}

impl ShieldGreedy {
    /// Turns on what it reads: the shield, and the action-conditioned CPM the shield masks by.
    pub fn prepare(config: &mut SimConfig) {
        config.obs.shield = true;
        config.cpm.action_conditioned = true;
    }

    pub fn new(sim: &SimConfig) -> Self {
        Self {
            target: sim.scene.target,
        }
    }

    /// The first move of the greedy order that `mask` allows; +y when it allows none.
    pub fn choose(&self, lattice: [i32; 3], mask: u8) -> u8 {
        greedy_order(self.target, lattice)
            .iter()
            .map(|&(_, a)| a.index())
            .find(|&a| mask >> a & 1 == 1)
            .unwrap_or(2)
    }
}

impl Policy for ShieldGreedy {
    fn begin(&mut self, _env: usize, _seed: u64) {}

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        for (i, a) in actions.iter_mut().enumerate() {
            *a = self.choose(batch.info[i].pose.lattice, batch.action_mask[i]);
        }
    }
}

/// The ground-truth planner of [`auv_plugins::oracle`] as a policy: plans each episode from its
/// seed at `begin`, then replays the plan. It reads the future, so it is a bound, not a rival.
pub struct OraclePolicy {
    scene: auv_plugins::scene::Scene,
    plans: Vec<std::collections::VecDeque<u8>>,
    /// Per environment, the moves of its episode made without a plan (+y, which usually fails).
    fallback_moves: Vec<u64>,
}

impl OraclePolicy {
    pub fn new(config: &SimConfig, num_envs: usize) -> Self {
        Self {
            scene: config.scene.clone(),
            plans: vec![Default::default(); num_envs],
            fallback_moves: vec![0; num_envs],
        }
    }
}

impl Policy for OraclePolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        self.fallback_moves[env] = 0;
        // Without a plan the episode runs on the fallback, counted by `act`.
        self.plans[env] = auv_plugins::oracle::shortest_path(&self.scene, seed, 5_000_000)
            .map(|plan| plan.iter().map(|a| a.index()).collect())
            .unwrap_or_default();
    }

    fn act(&mut self, _: &StepBatch, actions: &mut [u8]) {
        for ((a, plan), fell_back) in actions
            .iter_mut()
            .zip(&mut self.plans)
            .zip(&mut self.fallback_moves)
        {
            *a = plan.pop_front().unwrap_or_else(|| {
                *fell_back += 1;
                2
            });
        }
    }

    fn fallback_moves(&self, env: usize) -> u64 {
        self.fallback_moves[env]
    }
}

/// The receding-horizon planner of [`auv_plugins::lookahead`] as a policy. It reads the
/// detections of the `rich` observation, the same K nearest that a learner sees, so the world
/// must use that observation ([`LookaheadPolicy::prepare`]).
pub struct LookaheadPolicy {
    scene: auv_plugins::scene::Scene,
    params: auv_plugins::lookahead::LookaheadParams,
    sonar_range: f64,
    slots: usize,
    tracks: Vec<auv_plugins::lookahead::Track>,
    planner: auv_plugins::lookahead::Planner,
    fallback_moves: Vec<u64>,
}

impl LookaheadPolicy {
    /// Switches `config` to what the planner reads: the rich observation and the
    /// action-conditioned CPM (its fallback).
    pub fn prepare(config: &mut SimConfig) {
        config.obs.mode = auv_schemas::ObsMode::Rich;
        config.cpm.action_conditioned = true;
    }

    pub fn new(config: &SimConfig) -> Result<Self, PolicyError> {
        if config.obs.mode != auv_schemas::ObsMode::Rich {
            return Err(PolicyError::WorldLacks {
                policy: "cpm-lookahead",
                reads: "the rich observation",
                setting: "obs.mode = rich (--obs rich)",
            });
        }
        Ok(Self {
            scene: config.scene.clone(),
            params: Default::default(),
            sonar_range: config.sonar.range,
            slots: config.obs.k,
            tracks: Vec::new(),
            planner: Default::default(),
            fallback_moves: Vec::new(),
        })
    }

    /// [`Self::new`] with `expansions` nodes a plan instead of the default budget.
    pub fn with_budget(config: &SimConfig, expansions: Option<usize>) -> Result<Self, PolicyError> {
        let mut p = Self::new(config)?;
        if let Some(n) = expansions {
            p.params.max_expansions = n;
        }
        Ok(p)
    }
}

impl Policy for LookaheadPolicy {
    fn begin(&mut self, env: usize, _seed: u64) {
        if self.fallback_moves.len() <= env {
            self.fallback_moves.resize(env + 1, 0);
        }
        self.fallback_moves[env] = 0;
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        use auv_plugins::geometry::v3;
        use auv_plugins::observation::{RICH_BASE, SLOT_LEN};
        for (i, a) in actions.iter_mut().enumerate() {
            let info = &batch.info[i];
            let row = batch.obs_row(i);
            let p = v3(info.pose.position);
            self.tracks.clear();
            for slot in 0..self.slots {
                let v = &row[RICH_BASE + slot * SLOT_LEN..RICH_BASE + (slot + 1) * SLOT_LEN];
                if v[0] == 0.0 {
                    break;
                }
                let f = |j: usize| v[j] as f64;
                self.tracks.push(auv_plugins::lookahead::Track {
                    center: p + v3([f(1), f(2), f(3)]) * self.sonar_range,
                    velocity: v3([f(4), f(5), f(6)]) / 5.0,
                    half_extents: v3([f(7), f(8), f(9)]) * 5.0,
                });
            }
            *a = match self.planner.plan(
                &self.scene,
                info.pose.lattice,
                &self.tracks,
                batch.action_mask[i],
                &self.params,
            ) {
                Some(action) => action.index(),
                // No plan clears the predictions: the best action-conditioned G that stays
                // inside the box and the mask.
                None => {
                    // Counted per episode; `begin` makes the counter.
                    if let Some(n) = self.fallback_moves.get_mut(i) {
                        *n += 1;
                    }
                    let inside = &row[RICH_BASE - 6..RICH_BASE];
                    let g = info.action_g.unwrap_or([0.0; auv_schemas::NUM_ACTIONS]);
                    (0..auv_schemas::NUM_ACTIONS)
                        .filter(|&a| inside[a] > 0.5 && batch.action_mask[i] >> a & 1 == 1)
                        .max_by(|&x, &y| g[x].total_cmp(&g[y]))
                        .unwrap_or(2) as u8
                }
            };
        }
    }

    fn fallback_moves(&self, env: usize) -> u64 {
        self.fallback_moves.get(env).copied().unwrap_or(0)
    }
}

/// One finished episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub index: u64,
    pub seed: u64,
    pub outcome: Outcome,
    pub steps: u32,
    #[serde(rename = "return")]
    pub ret: f64,
    /// Moves made by the policy's declared fallback ([`Policy::fallback_moves`]); written only
    /// when there were some.
    #[serde(skip_serializing_if = "is_zero")]
    pub fallback_moves: u64,
}

/// Outcome counts and rates of an evaluation, in the shape `auv eval --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSummary {
    pub episodes: u64,
    pub success: u64,
    pub collision: u64,
    pub out_of_bounds: u64,
    pub time_limit: u64,
    /// Ends of the paper's alternative readings (`reward.termination`, `reward.time_limit`);
    /// written only when some episode ended so.
    #[serde(skip_serializing_if = "is_zero")]
    pub return_limit: u64,
    #[serde(skip_serializing_if = "is_zero")]
    pub time_limit_failure: u64,
    pub success_rate: f64,
    pub ci95: [f64; 2],
    /// Mean steps of successful episodes; `null` without successes.
    pub avg_steps_success: Option<f64>,
    /// `avg_steps_success` / minimum lattice steps from start to target.
    pub path_efficiency: Option<f64>,
    /// Moves the policy chose by its declared fallback instead of a plan, over all episodes
    /// ([`Policy::fallback_moves`]), and the episodes with any; written only when there were.
    #[serde(skip_serializing_if = "is_zero")]
    pub fallback_moves: u64,
    #[serde(skip_serializing_if = "is_zero")]
    pub fallback_episodes: u64,
}

/// How policies are trained and evaluated.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    /// Obstacles start at a phase drawn from each episode's seed, so evaluation episodes are
    /// held out from training; a trained policy takes its most probable action.
    #[default]
    HeldOut,
    /// The paper's: one fixed scene (obstacles start at their first end point) in training and
    /// evaluation, and a trained policy samples its actions (DQN: epsilon-greedy at its final
    /// epsilon), so that episodes differ only through the policy.
    Paper,
}

impl Protocol {
    pub fn name(self) -> &'static str {
        match self {
            Protocol::HeldOut => "held-out",
            Protocol::Paper => "paper",
        }
    }

    /// Every episode's obstacles start at the same phase.
    pub fn fixed_phase(self) -> bool {
        self == Protocol::Paper
    }

    /// Trained policies sample their actions in evaluation.
    pub fn sampled_actions(self) -> bool {
        self == Protocol::Paper
    }

    /// The training overrides of this protocol.
    pub fn train_sets(self) -> &'static [&'static str] {
        match self {
            Protocol::HeldOut => &[],
            Protocol::Paper => &["world.fixed_phase=true"],
        }
    }

    /// This protocol's training overrides, then `sets` (which win).
    pub fn with_sets(self, sets: &[String]) -> Vec<String> {
        let mut all: Vec<String> = self.train_sets().iter().map(|s| s.to_string()).collect();
        all.extend(sets.iter().cloned());
        all
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// Wilson score interval for `k` successes in `n` trials at 95 %.
pub fn wilson95(k: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054_f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    // The bounds are exactly 0 and 1 at the extremes; the formula leaves rounding dust there.
    let lo = if k == 0.0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

impl EvalSummary {
    pub fn from_results(results: &[EpisodeResult], min_steps: u32) -> Self {
        let count = |o: Outcome| results.iter().filter(|r| r.outcome == o).count() as u64;
        let success = count(Outcome::Success);
        let n = results.len() as u64;
        let succ_steps: Vec<f64> = results
            .iter()
            .filter(|r| r.outcome == Outcome::Success)
            .map(|r| r.steps as f64)
            .collect();
        let avg = (!succ_steps.is_empty())
            .then(|| succ_steps.iter().sum::<f64>() / succ_steps.len() as f64);
        EvalSummary {
            episodes: n,
            success,
            collision: count(Outcome::Collision),
            out_of_bounds: count(Outcome::OutOfBounds),
            time_limit: count(Outcome::TimeLimit),
            return_limit: count(Outcome::ReturnLimit),
            time_limit_failure: count(Outcome::TimeLimitFailure),
            success_rate: if n == 0 {
                0.0
            } else {
                success as f64 / n as f64
            },
            ci95: wilson95(success, n),
            avg_steps_success: avg,
            path_efficiency: avg.map(|a| a / min_steps as f64),
            fallback_moves: results.iter().map(|r| r.fallback_moves).sum(),
            fallback_episodes: results.iter().filter(|r| r.fallback_moves > 0).count() as u64,
        }
    }
}

/// Runs `episodes` episodes; episode j uses `episode_seed(base_seed, j)` whatever the batch
/// size, so results do not depend on how episodes are spread over environments. Results come
/// back in episode order.
pub fn run_episodes(
    env: &mut dyn VecEnv,
    policy: &mut dyn Policy,
    episodes: u64,
    base_seed: u64,
    mut on_episode: impl FnMut(&EpisodeResult),
) -> Result<Vec<EpisodeResult>, EnvError> {
    let b = env.num_envs();
    let mut next = 0u64;
    // (episode index, seed, return) running in each env, None when idle.
    let mut running: Vec<Option<(u64, u64, f64)>> = vec![None; b];
    let mut results = Vec::with_capacity(episodes as usize);
    for (i, slot) in running.iter_mut().enumerate() {
        if next < episodes {
            let seed = episode_seed(base_seed, next);
            env.reset_one(i, seed)?;
            policy.begin(i, seed);
            *slot = Some((next, seed, 0.0));
            next += 1;
        } else {
            // More environments than episodes: the spares are stepped with the batch, so they
            // need a state; their episodes are never counted.
            let seed = episode_seed(!base_seed, i as u64);
            env.reset_one(i, seed)?;
            policy.begin(i, seed);
        }
    }
    let mut actions = vec![0u8; b];
    while running.iter().any(Option::is_some) {
        policy.act(env.batch(), &mut actions);
        let batch = env.step(&actions)?;
        let mut finished = Vec::new();
        for (i, slot) in running.iter_mut().enumerate() {
            if let Some((index, seed, ret)) = slot {
                *ret += batch.reward[i];
                if batch.done(i) {
                    let r = EpisodeResult {
                        index: *index,
                        seed: *seed,
                        outcome: batch.info[i].outcome,
                        steps: batch.info[i].tick,
                        ret: *ret,
                        fallback_moves: policy.fallback_moves(i),
                    };
                    on_episode(&r);
                    results.push(r);
                    finished.push(i);
                    *slot = None;
                }
            }
        }
        for i in finished {
            if next < episodes {
                let seed = episode_seed(base_seed, next);
                env.reset_one(i, seed)?;
                policy.begin(i, seed);
                running[i] = Some((next, seed, 0.0));
                next += 1;
            }
        }
    }
    results.sort_by_key(|r| r.index);
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_schemas::Action;

    #[test]
    fn shield_greedy_takes_the_best_allowed_move() {
        let p = ShieldGreedy { target: [10, 4, 0] };
        let all = 0b11_1111;
        // +x and +y both gain one; +x has more distance left.
        assert_eq!(p.choose([0, 0, 0], all), Action::PlusX.index());
        assert_eq!(p.choose([0, 0, 0], all & !1), Action::PlusY.index());
        // Nothing gains: back off along the axis with most distance left.
        let no_progress = all & !(1 << Action::PlusX.index()) & !(1 << Action::PlusY.index());
        assert_eq!(p.choose([0, 0, 0], no_progress), Action::MinusX.index());
        // At the target's x, only y is left.
        assert_eq!(p.choose([10, 0, 0], all), Action::PlusY.index());
    }

    #[test]
    fn shield_greedy_unmasked_moves_as_greedy() {
        let scene = auv_plugins::scene::Scene::load("multi-dynamic").unwrap();
        let sim = SimConfig::new(scene.clone());
        let sg = ShieldGreedy::new(&sim);
        let mut g = Scripted::new(ScriptedKind::Greedy, &scene, sim.cpm.clone());
        for lattice in [scene.start, [5, 250, 30], [-7, 3, -2], scene.target] {
            let pose = auv_schemas::Pose {
                stamp: Default::default(),
                lattice,
                position: [0.0; 3],
                last_action: None,
            };
            assert_eq!(
                sg.choose(lattice, 0b11_1111),
                g.act(&pose, None).index(),
                "{lattice:?}"
            );
        }
    }

    #[test]
    fn an_unknown_policy_name_lists_the_known_ones() {
        let e = "bogus".parse::<PolicyName>().unwrap_err();
        assert_eq!(e, PolicyError::Unknown("bogus".into()));
        let msg = e.to_string();
        for name in POLICY_NAMES {
            assert!(msg.contains(name), "{msg}");
        }
        let mut sim = SimConfig::new(auv_plugins::scene::Scene::load("basic").unwrap());
        let before = sim.clone();
        assert_eq!(
            prepare_world("bogus", &mut sim).unwrap_err().to_string(),
            msg
        );
        assert!(sim == before);
        assert!(policy_by_name("bogus", &sim, 1).is_err());
        assert!(!reads_action_g("bogus"));
    }

    /// `cpm-lookahead:N` sets the planner's node budget; any other option is a clear error.
    #[test]
    fn only_the_lookahead_takes_an_option_its_node_budget() {
        let name = "cpm-lookahead:200000".parse::<PolicyName>().unwrap();
        assert_eq!(name.to_string(), "cpm-lookahead:200000");
        assert!(matches!(
            kind(name.as_str()),
            Ok(Kind::Lookahead(Some(200_000)))
        ));
        assert!(matches!(kind("cpm-lookahead"), Ok(Kind::Lookahead(None))));
        assert!(reads_action_g(name.as_str()));
        for bad in [
            "cpm-lookahead:0",
            "cpm-lookahead:x",
            "cpm-lookahead:",
            "greedy:3",
        ] {
            let e = bad.parse::<PolicyName>().unwrap_err();
            assert_eq!(e, PolicyError::BadOption(bad.into()));
            assert!(e.to_string().contains("cpm-lookahead:EXPANSIONS"), "{e}");
        }
        assert_eq!(
            "bogus:3".parse::<PolicyName>().unwrap_err(),
            PolicyError::Unknown("bogus:3".into())
        );
        let mut sim = SimConfig::new(auv_plugins::scene::Scene::load("basic").unwrap());
        prepare_world("cpm-lookahead", &mut sim).unwrap();
        let planner = lookahead_by_name("cpm-lookahead:5", &sim).unwrap().unwrap();
        assert_eq!(planner.params.max_expansions, 5);
        assert!(lookahead_by_name("greedy", &sim).unwrap().is_none());
        assert!(lookahead_by_name("cpm-lookahead:0", &sim).is_err());
        let too_many = format!(
            "cpm-lookahead:{}",
            auv_plugins::lookahead::MAX_EXPANSIONS + 1
        );
        assert!(lookahead_by_name(&too_many, &sim).is_err());
    }

    /// A fallback is declared, not silent: a lookahead whose every search runs out of budget
    /// counts each of its moves, and the summary writes the count only when there is one.
    #[test]
    fn fallback_moves_are_counted_and_shown() {
        use crate::env::InProcessEnv;
        let mut sim = SimConfig::new(auv_plugins::scene::Scene::load("multi-dynamic").unwrap());
        prepare_world("cpm-lookahead:1", &mut sim).unwrap();
        let min_steps = sim.scene.min_steps();
        let mut env = InProcessEnv::new(sim.clone(), 1);
        let mut starved = policy_by_name("cpm-lookahead:1", &sim, 1).unwrap();
        let results = run_episodes(&mut env, starved.as_mut(), 1, 5, |_| {}).unwrap();
        assert_eq!(results[0].fallback_moves, results[0].steps as u64);
        let json = serde_json::to_value(EvalSummary::from_results(&results, min_steps)).unwrap();
        assert_eq!(json["fallback_moves"], results[0].steps as u64);
        assert_eq!(json["fallback_episodes"], 1);
        let mut greedy = policy_by_name("greedy", &sim, 1).unwrap();
        let results = run_episodes(&mut env, greedy.as_mut(), 1, 5, |_| {}).unwrap();
        let json = serde_json::to_value(EvalSummary::from_results(&results, min_steps)).unwrap();
        assert!(json.get("fallback_moves").is_none() && json.get("fallback_episodes").is_none());
        // Spare environments (more than episodes) are stepped too; their moves do not count.
        let mut env = InProcessEnv::new(sim.clone(), 4);
        let mut starved = policy_by_name("cpm-lookahead:1", &sim, 4).unwrap();
        let results = run_episodes(&mut env, starved.as_mut(), 1, 5, |_| {}).unwrap();
        let summary = EvalSummary::from_results(&results, min_steps);
        assert_eq!(summary.fallback_moves, results[0].steps as u64);
    }

    #[test]
    fn every_name_builds_a_policy_on_its_prepared_world_and_steps() {
        use crate::env::InProcessEnv;
        for name in POLICY_NAMES {
            let parsed: PolicyName = name.parse().unwrap();
            assert_eq!(parsed.as_str(), name);
            let mut sim = SimConfig::new(auv_plugins::scene::Scene::load("multi-dynamic").unwrap());
            prepare_world(name, &mut sim).unwrap();
            let mut env = InProcessEnv::new(sim.clone(), 2);
            let mut policy = policy_by_name(name, &sim, 2).unwrap();
            for i in 0..2 {
                env.reset_one(i, 40 + i as u64).unwrap();
                policy.begin(i, 40 + i as u64);
            }
            for _ in 0..5 {
                let mut actions = [u8::MAX; 2];
                policy.act(env.batch(), &mut actions);
                assert!(actions.iter().all(|&a| a < 6), "{name}: {actions:?}");
                env.step(&actions).unwrap();
            }
        }
    }

    #[test]
    fn a_world_without_what_the_policy_reads_is_an_error() {
        let sim = SimConfig::new(auv_plugins::scene::Scene::load("multi-dynamic").unwrap());
        for (name, says) in [
            ("cpm-greedy", "action-conditioned CPM"),
            ("shield-greedy", "shield"),
            ("cpm-lookahead", "rich observation"),
        ] {
            let e = policy_by_name(name, &sim, 1).err().unwrap();
            assert!(matches!(e, PolicyError::WorldLacks { .. }), "{name}: {e}");
            assert!(e.to_string().contains(says), "{name}: {e}");
        }
        for name in ["greedy", "random", "oracle"] {
            assert!(policy_by_name(name, &sim, 1).is_ok(), "{name}");
        }
    }

    #[test]
    fn wilson_interval_matches_reference_values() {
        // Reference: 70 of 100 -> [0.6042, 0.7811]; 0 of 10 -> [0, 0.2775].
        let [lo, hi] = wilson95(70, 100);
        assert!(
            (lo - 0.6042).abs() < 1e-3 && (hi - 0.7811).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson95(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3);
        assert_eq!(wilson95(0, 1000)[0], 0.0);
        assert_eq!(wilson95(10, 10)[1], 1.0);
    }
}
