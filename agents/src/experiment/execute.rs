//! Running an experiment: every step of the plan in order, skipping, resuming or rerunning each
//! as its marker says, through the library's own train, eval and plot functions.

use super::cache::{status, upstream_ids, write_marker, Marker, StepStatus};
use super::plan::{plan, EvalSource, Options, Step, StepKind};
use super::report::{loadavg, write_report, RunSummary, StepOutcome};
use super::spec::{Experiment, SonarCondition};
use super::{io, slug, ExperimentError, Result, STEP_FORMAT};
use crate::algo::AlgoConfig;
use crate::error::AgentError;
use crate::run::{self, load_scene, TrainOptions};
use auv_bridge::env::InProcessEnv;
use auv_bridge::eval::{policy_by_name, prepare_world, run_episodes, EvalSummary, Policy};
use auv_bridge::SimConfig;
use auv_plot::{self as plot, PathFigure, PathSource};
use std::path::PathBuf;
use std::time::Instant;

/// Runs (or, with `dry_run`, lists) every step of `exp`; writes experiment.json and table.md.
pub fn run(exp: &Experiment, opts: &Options) -> Result<RunSummary> {
    let t0 = Instant::now();
    let load_start = loadavg();
    let steps = plan(exp, opts)?;
    let n = steps.len();
    let mut outcomes = Vec::with_capacity(n);
    // Train steps (re)made now: whatever reads them is stale even if its own hash matches.
    let mut refreshed: Vec<String> = Vec::new();
    for (i, step) in steps.iter().enumerate() {
        let mut st = status(step)?;
        let mut ups = Vec::new();
        upstream_ids(&step.identity, &mut ups);
        if st == StepStatus::Skipped && ups.iter().any(|u| refreshed.contains(u)) {
            st = StepStatus::Ran;
        }
        let verb = match (opts.dry_run, st) {
            (_, StepStatus::Skipped) => "skip",
            (true, StepStatus::Resumed) => "would resume",
            (true, _) => "would run",
            (false, StepStatus::Resumed) => "resume",
            (false, _) => "run",
        };
        if opts.dry_run {
            println!("[{}/{n}] {verb:<12} {} ({})", i + 1, step.id, step.hash);
        } else if opts.progress {
            eprintln!("[{}/{n}] {verb:<6} {} ({})", i + 1, step.id, step.hash);
        }
        if opts.dry_run || st == StepStatus::Skipped {
            if st != StepStatus::Skipped {
                refreshed.push(step.id.clone());
            }
            outcomes.push(StepOutcome {
                id: step.id.clone(),
                status: if opts.dry_run && st != StepStatus::Skipped {
                    StepStatus::Pending
                } else {
                    st
                },
                hash: step.hash.clone(),
                wall_s: 0.0,
            });
            continue;
        }
        let resume = st == StepStatus::Resumed;
        if !resume && step.dir.exists() {
            // Stale or foreign outputs: they were made with another config.
            std::fs::remove_dir_all(&step.dir).map_err(|e| io(&step.dir, e))?;
        }
        let mut marker = Marker {
            format: STEP_FORMAT,
            training: super::cache::PPO_TRAINING,
            id: step.id.clone(),
            hash: step.hash.clone(),
            status: "running".into(),
            identity: step.identity.clone(),
            wall_s: 0.0,
            result: serde_json::Value::Null,
        };
        write_marker(&step.dir, &marker)?;
        let ts = Instant::now();
        let result = execute(step, resume, opts).map_err(|source| ExperimentError::Step {
            step: step.id.clone(),
            source,
        })?;
        refreshed.push(step.id.clone());
        marker.status = "done".into();
        marker.wall_s = ts.elapsed().as_secs_f64();
        marker.result = result;
        write_marker(&step.dir, &marker)?;
        outcomes.push(StepOutcome {
            id: step.id.clone(),
            status: st,
            hash: step.hash.clone(),
            wall_s: marker.wall_s,
        });
    }
    let out = opts.out.join(&exp.name);
    let summary = RunSummary {
        experiment: exp.name.clone(),
        file: exp.file.clone(),
        out: out.clone(),
        smoke: opts.smoke,
        steps: outcomes,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    if !opts.dry_run {
        write_report(exp, opts, &steps, &summary, load_start)?;
    }
    Ok(summary)
}

fn execute(step: &Step, resume: bool, opts: &Options) -> Result<serde_json::Value, AgentError> {
    match &step.kind {
        StepKind::Train {
            algo,
            scene,
            seed,
            steps,
            sets,
            init,
            ..
        } => {
            let topts = TrainOptions {
                scene: scene.clone(),
                seed: *seed,
                out: step.dir.clone(),
                total_steps: *steps,
                resume,
                init: init.clone(),
                progress: opts.progress,
                bus: None,
                distributed: None,
                step_delay: std::time::Duration::ZERO,
            };
            let report = AlgoConfig::resolve(algo, None, sets, None)?.train(&topts)?;
            serde_json::to_value(&report).map_err(|e| AgentError::json("train report", e))
        }
        StepKind::Eval {
            label,
            source,
            scene,
            episodes,
            seed,
            sonar,
            cpm_tracker,
            stochastic,
            fixed_phase,
            envs,
            ..
        } => {
            let t = Instant::now();
            let (mut sim, mut policy) = eval_policy(source, scene, *sonar, *envs, *stochastic)?;
            sim.scene.fixed_phase |= *fixed_phase;
            sonar.apply(&mut sim);
            if let Some(t) = cpm_tracker {
                sim.cpm.tracker = *t;
            }
            sim.validate()
                .map_err(|e| AgentError::Other(e.to_string()))?;
            let min_steps = sim.scene.min_steps();
            let mut env = InProcessEnv::new(sim, *envs);
            let bar = if opts.progress {
                let b = indicatif::ProgressBar::new(*episodes);
                b.set_style(
                    indicatif::ProgressStyle::with_template(
                        "{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}",
                    )
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
                );
                b.set_message(label.clone());
                b
            } else {
                indicatif::ProgressBar::hidden()
            };
            let results =
                run_episodes(&mut env, policy.as_mut(), *episodes, *seed, |_| bar.inc(1))?;
            bar.finish_and_clear();
            let summary = EvalSummary::from_results(&results, min_steps);
            let summary =
                serde_json::to_value(&summary).map_err(|e| AgentError::json("eval summary", e))?;
            let source =
                serde_json::to_value(source).map_err(|e| AgentError::json("eval source", e))?;
            let value = serde_json::json!({
                "label": label, "scene": scene, "sonar": sonar.name(), "seed": seed,
                "stochastic": stochastic, "wall_s": t.elapsed().as_secs_f64(),
                "source": source, "summary": summary,
            });
            run::write_json(&step.dir.join("eval.json"), &value)?;
            Ok(value)
        }
        StepKind::Plot { runs, .. } => {
            let files = plot::plot_runs(runs, &step.dir)?;
            Ok(serde_json::json!({ "files": files_json(&files)? }))
        }
        StepKind::Path {
            name,
            checkpoint,
            policy,
            scene,
            seed,
            episode,
        } => {
            let source = match (checkpoint, policy) {
                (Some(ck), _) => PathSource::Checkpoint(ck),
                (None, Some(p)) => PathSource::Policy(p),
                (None, None) => {
                    return Err(AgentError::Other("a path needs a run or a policy".into()))
                }
            };
            let files = plot::plot_episode_path(&PathFigure {
                source,
                scene: scene.as_deref(),
                seed: *seed,
                episode: *episode,
                stochastic: false,
                out: &step.dir,
                name: &slug(name),
            })?;
            Ok(serde_json::json!({ "files": files_json(&files)? }))
        }
    }
}

fn files_json(files: &[PathBuf]) -> Result<serde_json::Value, AgentError> {
    serde_json::to_value(files).map_err(|e| AgentError::json("figure paths", e))
}

/// The evaluated policy of an `[[eval]]` step and the environment it runs in: a checkpoint's
/// own, or the scene's with the `sonar` condition for a scripted policy.
fn eval_policy(
    source: &EvalSource,
    scene: &str,
    sonar: SonarCondition,
    envs: usize,
    stochastic: bool,
) -> Result<(SimConfig, Box<dyn Policy>), AgentError> {
    match source {
        EvalSource::Run(ck) | EvalSource::Checkpoint(ck) => {
            // Without libtorch, like `auv eval --checkpoint`.
            let setup = auv_policy::eval::eval_setup(ck, Some(scene), envs, stochastic)?;
            Ok((setup.sim, setup.policy))
        }
        EvalSource::Policy(name) => {
            let mut sim = SimConfig::new(load_scene(scene)?);
            sim.cpm.action_conditioned = true;
            sonar.apply(&mut sim);
            prepare_world(name, &mut sim).map_err(AgentError::policy("eval policy"))?;
            let pol =
                policy_by_name(name, &sim, envs).map_err(AgentError::policy("eval policy"))?;
            Ok((sim, pol))
        }
    }
}
