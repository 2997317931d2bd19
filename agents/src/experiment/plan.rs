//! The plan: the steps an experiment consists of, each with the hash of what determines its
//! output.

use super::spec::{resolve_config, Experiment, InitSpec, SonarCondition, SonarParam};
use super::{io, slug, Result, DEFAULT_EVAL_SEED, STEP_FORMAT};
use crate::checkpoint;
use crate::error::AgentError;
use auv_plugins::cpm::Tracker;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone)]
pub enum StepKind {
    Train {
        run: String,
        algo: String,
        scene: String,
        seed: u64,
        steps: u64,
        sets: Vec<String>,
        init: Option<PathBuf>,
    },
    Eval {
        row: usize,
        label: String,
        source: EvalSource,
        scene: String,
        episodes: u64,
        seed: u64,
        sonar: SonarCondition,
        cpm_tracker: Option<Tracker>,
        cpm_coasting: bool,
        cpm_guard: Option<auv_plugins::cpm::Guard>,
        shield_fallback: Option<auv_plugins::observation::ShieldFallback>,
        /// shield-greedy's shield threshold, over the rating-D default.
        shield_g: Option<f64>,
        stochastic: bool,
        /// Every episode starts its obstacles at the same phase (the paper protocol).
        fixed_phase: bool,
        envs: usize,
        train_seed: Option<u64>,
    },
    Plot {
        name: String,
        runs: Vec<PathBuf>,
    },
    Curve {
        name: String,
        x: SonarParam,
        /// The fixed sonar parameters, for the figure's title.
        sonar: String,
        members: Vec<CurveMember>,
    },
    Path {
        name: String,
        checkpoint: Option<PathBuf>,
        policy: Option<String>,
        scene: Option<String>,
        seed: u64,
        episode: u64,
    },
}

/// One evaluation step on a robustness curve: its series (the row's label), its value of the
/// varied sonar parameter and its directory (holding eval.json).
#[derive(Debug, Clone)]
pub struct CurveMember {
    pub label: String,
    pub x: f64,
    pub dir: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalSource {
    Run(PathBuf),
    Policy(String),
    Checkpoint(PathBuf),
}

#[derive(Debug, Clone)]
pub struct Step {
    /// `EXPERIMENT/KIND/NAME`, unique across the plan.
    pub id: String,
    pub dir: PathBuf,
    pub hash: String,
    /// What the hash covers, recorded in step.json.
    pub identity: serde_json::Value,
    pub kind: StepKind,
}

#[derive(Debug, Clone)]
pub struct Options {
    /// Root of the outputs; the experiment writes to `out/NAME`.
    pub out: PathBuf,
    pub smoke: bool,
    pub dry_run: bool,
    pub progress: bool,
}

struct Planner<'a> {
    out: &'a Path,
    smoke: bool,
    steps: Vec<Step>,
    /// (experiment, run, seed) -> index of its train step.
    trains: HashMap<(String, String, u64), usize>,
    loaded: HashMap<String, Experiment>,
}

impl Planner<'_> {
    fn exp_dir(&self, exp: &Experiment) -> PathBuf {
        self.out.join(&exp.name)
    }

    fn push(
        &mut self,
        id: String,
        dir: PathBuf,
        identity: serde_json::Value,
        kind: StepKind,
    ) -> usize {
        let identity = serde_json::json!({ "format": STEP_FORMAT, "step": identity });
        let hash = config_hash(&identity);
        self.steps.push(Step {
            id,
            dir,
            hash,
            identity,
            kind,
        });
        self.steps.len() - 1
    }

    /// The train step of (run, seed) in `exp`, planning it (and what it starts from) if needed.
    fn train_step(&mut self, exp: &Experiment, run: &str, seed: u64) -> Result<usize> {
        let key = (exp.name.clone(), run.to_string(), seed);
        if let Some(&i) = self.trains.get(&key) {
            return Ok(i);
        }
        let r = exp
            .run_spec(run)
            .ok_or_else(|| exp.err(format!("no run named `{run}`")))?
            .clone();
        if !exp.seeds_of(&r, self.smoke).contains(&seed) {
            return Err(exp.err(format!(
                "run `{run}` has no training seed {seed}{}",
                if self.smoke {
                    " in its smoke version"
                } else {
                    ""
                }
            )));
        }
        let (init, init_id) = match &r.init {
            None => (None, serde_json::Value::Null),
            Some(InitSpec {
                checkpoint: Some(c),
                ..
            }) => {
                let p = exp.resolve_path(c);
                // The checkpoint's meta pins which model it is; a missing one fails now, not
                // after hours of other steps.
                let meta = meta_hash(&p)
                    .map_err(|e| exp.err(format!("run `{run}`.init.checkpoint: {e}")))?;
                (
                    Some(p.clone()),
                    serde_json::json!({"checkpoint": c, "meta": meta}),
                )
            }
            Some(InitSpec {
                run: Some(src),
                experiment,
                seed: src_seed,
                ..
            }) => {
                let src_exp = match experiment {
                    None => exp.clone(),
                    Some(name) => self.sibling(exp, name)?,
                };
                let i = self.train_step(&src_exp, src, src_seed.unwrap_or(seed))?;
                (
                    Some(self.steps[i].dir.join("final")),
                    serde_json::json!({"run": self.steps[i].id, "hash": self.steps[i].hash}),
                )
            }
            Some(_) => return Err(exp.err(format!("run `{run}`.init: incomplete"))),
        };
        let sets = exp.sets_of(&r, self.smoke);
        let scene = exp.scene_of(&r).unwrap_or_default();
        let steps = exp.steps_of(&r, self.smoke).unwrap_or(0);
        let cfg =
            resolve_config(&r.algo, &sets).map_err(|e| exp.err(format!("run `{run}`: {e}")))?;
        let dir_name = format!("{run}-seed{seed}");
        let identity = serde_json::json!({
            "kind": "train", "algo": r.algo, "scene": scene, "seed": seed, "steps": steps,
            "config": cfg, "init": init_id,
        });
        let i = self.push(
            format!("{}/train/{dir_name}", exp.name),
            self.exp_dir(exp).join("train").join(&dir_name),
            identity,
            StepKind::Train {
                run: run.to_string(),
                algo: r.algo.clone(),
                scene,
                seed,
                steps,
                sets,
                init,
            },
        );
        self.trains.insert(key, i);
        Ok(i)
    }

    fn sibling(&mut self, exp: &Experiment, name: &str) -> Result<Experiment> {
        if let Some(e) = self.loaded.get(name) {
            return Ok(e.clone());
        }
        let dir = exp.file.parent().unwrap_or(Path::new("."));
        let path = dir.join(format!("{name}.toml"));
        if !path.is_file() {
            return Err(exp.err(format!(
                "init.experiment: `{name}` not found (looked for {})",
                path.display()
            )));
        }
        let mut e = Experiment::load(&path)?;
        e.base_dir = exp.base_dir.clone();
        if let Some(b) = exp.budget.clone() {
            e = e.with_budget(b)?;
        }
        self.loaded.insert(name.to_string(), e.clone());
        Ok(e)
    }
}

/// The steps of `exp`, in execution order (training first, then evaluations, then figures).
pub fn plan(exp: &Experiment, opts: &Options) -> Result<Vec<Step>> {
    let mut p = Planner {
        out: &opts.out,
        smoke: opts.smoke,
        steps: Vec::new(),
        trains: HashMap::new(),
        loaded: HashMap::new(),
    };
    for r in &exp.spec.runs {
        for seed in exp.seeds_of(r, opts.smoke) {
            p.train_step(exp, &r.name, seed)?;
        }
    }
    let dir = p.exp_dir(exp);
    // (row, index of its step), for the curves.
    let mut eval_steps: Vec<(usize, usize)> = Vec::new();
    for (row, e) in exp.spec.evals.iter().enumerate() {
        let label = Experiment::eval_label(e);
        let scene = exp.eval_scene(e).unwrap_or_default();
        let episodes = exp.eval_episodes(e, opts.smoke);
        let seed = exp.eval_seed(e);
        let envs = e
            .envs
            .or(exp.spec.defaults.eval_envs)
            .unwrap_or(8)
            .min(episodes as usize)
            .max(1);
        let mut base = serde_json::json!({
            "kind": "eval", "scene": scene, "episodes": episodes, "seed": seed,
            "sonar": e.sonar, "stochastic": e.stochastic,
        });
        if let Some(t) = e.cpm_tracker {
            // Only when set: the ids of existing evaluations do not move.
            base["cpm_tracker"] = t.spec().into();
        }
        if e.cpm_coasting {
            base["cpm_coasting"] = true.into();
        }
        if let Some(g) = e.cpm_guard {
            base["cpm_guard"] = g.spec().into();
        }
        if let Some(f) = e.shield_fallback {
            base["shield_fallback"] = serde_json::to_value(f).expect("an enum serialises");
        }
        if let Some(g) = e.shield_g {
            base["shield_g"] = g.into();
        }
        let protocol = exp.protocol();
        let stochastic = e.stochastic || protocol.sampled_actions();
        if protocol != auv_bridge::eval::Protocol::HeldOut {
            base["protocol"] = protocol.name().into();
            base["stochastic"] = stochastic.into();
        }
        let slug = format!("{row:02}-{}", slug(&label));
        let mut sources = Vec::new();
        if let Some(run) = &e.run {
            for s in run_seeds(exp, run, opts.smoke)? {
                let i = p.train_step(exp, run, s)?;
                let t = &p.steps[i];
                sources.push((
                    Some(format!("seed{s}")),
                    Some(s),
                    EvalSource::Run(t.dir.join("final")),
                    serde_json::json!({"run": t.id, "hash": t.hash}),
                ));
            }
        } else if let Some(pol) = &e.policy {
            sources.push((
                None,
                None,
                EvalSource::Policy(pol.clone()),
                serde_json::json!({"policy": pol}),
            ));
        } else {
            let many = !e.checkpoints.is_empty();
            for (j, c) in e.checkpoint.iter().chain(&e.checkpoints).enumerate() {
                let path = exp.resolve_path(c);
                let meta = meta_hash(&path)
                    .map_err(|e| exp.err(format!("eval[{row}] (`{label}`).checkpoint: {e}")))?;
                sources.push((
                    many.then(|| j.to_string()),
                    None,
                    EvalSource::Checkpoint(path.clone()),
                    serde_json::json!({"checkpoint": c, "meta": meta}),
                ));
            }
        }
        // (suffix of the step's directory, training seed, source, its identity): one per model.
        for (suffix, train_seed, source, src_id) in sources {
            let mut id = base.clone();
            id["source"] = src_id;
            let leaf = match suffix {
                Some(x) => format!("{slug}-{x}"),
                None => slug.clone(),
            };
            eval_steps.push((row, p.steps.len()));
            p.push(
                format!("{}/eval/{leaf}", exp.name),
                dir.join("eval").join(&leaf),
                id,
                StepKind::Eval {
                    row,
                    label: label.clone(),
                    source,
                    scene: scene.clone(),
                    episodes,
                    seed,
                    sonar: e.sonar,
                    cpm_tracker: e.cpm_tracker,
                    cpm_coasting: e.cpm_coasting,
                    cpm_guard: e.cpm_guard,
                    shield_fallback: e.shield_fallback,
                    shield_g: e.shield_g,
                    stochastic,
                    fixed_phase: protocol.fixed_phase(),
                    envs,
                    train_seed,
                },
            );
        }
    }
    for c in &exp.spec.curves {
        let mut members = Vec::new();
        let mut ids = Vec::new();
        for &(row, i) in &eval_steps {
            let e = &exp.spec.evals[row];
            let sonar = e.sonar.config();
            let on_scene = c
                .scene
                .as_ref()
                .is_none_or(|sc| exp.eval_scene(e).as_ref() == Some(sc));
            if !(c.holds(&sonar) && on_scene) {
                continue;
            }
            let st = &p.steps[i];
            members.push(CurveMember {
                label: Experiment::eval_label(e),
                x: c.x.of(&sonar),
                dir: st.dir.clone(),
            });
            ids.push(serde_json::json!({"run": st.id, "hash": st.hash}));
        }
        let fixed = c.fixed_label();
        p.push(
            format!("{}/plots/{}", exp.name, c.name),
            dir.join("plots").join(slug(&c.name)),
            serde_json::json!({"kind": "curve", "x": c.x, "evals": ids}),
            StepKind::Curve {
                name: c.name.clone(),
                x: c.x,
                sonar: fixed,
                members,
            },
        );
    }
    for pl in &exp.spec.plots {
        let mut runs = Vec::new();
        let mut ids = Vec::new();
        for r in &pl.runs {
            let seed = match pl.seed {
                Some(s) => s,
                None => first_seed(exp, r, opts.smoke)?,
            };
            let i = p.train_step(exp, r, seed)?;
            runs.push(p.steps[i].dir.clone());
            ids.push(serde_json::json!({"run": p.steps[i].id, "hash": p.steps[i].hash}));
        }
        p.push(
            format!("{}/plots/{}", exp.name, pl.name),
            dir.join("plots").join(slug(&pl.name)),
            serde_json::json!({"kind": "plot", "runs": ids}),
            StepKind::Plot {
                name: pl.name.clone(),
                runs,
            },
        );
    }
    for pa in &exp.spec.paths {
        let seed = pa
            .seed
            .unwrap_or(exp.spec.defaults.eval_seed.unwrap_or(DEFAULT_EVAL_SEED));
        let (checkpoint, src_id, scene) = if let Some(r) = &pa.run {
            let ts = match pa.train_seed {
                Some(s) => s,
                None => first_seed(exp, r, opts.smoke)?,
            };
            let i = p.train_step(exp, r, ts)?;
            (
                Some(p.steps[i].dir.join("final")),
                serde_json::json!({"run": p.steps[i].id, "hash": p.steps[i].hash}),
                pa.scene.clone(),
            )
        } else {
            (
                None,
                serde_json::json!({"policy": pa.policy}),
                pa.scene.clone().or_else(|| exp.spec.defaults.scene.clone()),
            )
        };
        p.push(
            format!("{}/plots/{}", exp.name, pa.name),
            dir.join("plots").join(slug(&pa.name)),
            serde_json::json!({"kind": "path", "source": src_id, "scene": scene, "seed": seed, "episode": pa.episode}),
            StepKind::Path {
                name: pa.name.clone(),
                checkpoint,
                policy: pa.policy.clone(),
                scene,
                seed,
                episode: pa.episode,
            },
        );
    }
    // Upstream runs of other experiments were planned on demand; run all training first.
    let (mut train, mut rest): (Vec<_>, Vec<_>) = p
        .steps
        .into_iter()
        .partition(|s| matches!(s.kind, StepKind::Train { .. }));
    order_trains(&mut train);
    train.append(&mut rest);
    Ok(train)
}

/// Train steps that start from another train step must come after it.
fn order_trains(train: &mut Vec<Step>) {
    let mut ordered: Vec<Step> = Vec::with_capacity(train.len());
    let mut pending = std::mem::take(train);
    while !pending.is_empty() {
        let before = pending.len();
        let mut keep = Vec::new();
        for s in pending {
            let needs = s.identity["step"]["init"]["run"]
                .as_str()
                .map(str::to_string);
            match needs {
                Some(id) if !ordered.iter().any(|o| o.id == id) => keep.push(s),
                _ => ordered.push(s),
            }
        }
        pending = keep;
        if pending.len() == before {
            // Cannot happen (init targets are planned first); keep them rather than loop.
            ordered.append(&mut pending);
        }
    }
    *train = ordered;
}

/// The hash of a checkpoint's `meta.json` text: which model it is.
fn meta_hash(path: &Path) -> Result<String> {
    let p = checkpoint::resolve(path)
        .map_err(AgentError::from)?
        .join(checkpoint::META);
    let meta = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
    Ok(config_hash(&serde_json::Value::String(meta)))
}

fn run_seeds(exp: &Experiment, run: &str, smoke: bool) -> Result<Vec<u64>> {
    exp.run_spec(run)
        .map(|r| exp.seeds_of(r, smoke))
        .ok_or_else(|| exp.err(format!("no run named `{run}`")))
}

fn first_seed(exp: &Experiment, run: &str, smoke: bool) -> Result<u64> {
    run_seeds(exp, run, smoke)?
        .first()
        .copied()
        .ok_or_else(|| exp.err(format!("run `{run}` has no seeds")))
}

/// FNV-1a over canonical JSON (serde_json maps are sorted): stable across builds and
/// platforms, unlike `std`'s hasher.
pub fn config_hash(v: &serde_json::Value) -> String {
    // `Value`'s Display is its compact JSON, as `serde_json::to_string` writes it.
    let text = v.to_string();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}
