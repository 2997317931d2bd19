//! Running an experiment: every step of the plan in order, skipping, resuming or rerunning each
//! as its marker says, through the library's own train, eval and plot functions.

use super::cache::{status, upstream_ids, write_marker, Marker, StepStatus};
use super::plan::{plan, CurveMember, EvalSource, Options, Step, StepKind};
use super::report::{loadavg, write_report, RunSummary, StepOutcome};
use super::spec::{Experiment, SonarCondition, SonarParam};
use super::{io, slug, ExperimentError, Result, STEP_FORMAT};
use crate::algo::AlgoConfig;
use crate::error::AgentError;
use crate::run::{self, load_scene, TrainOptions};
use auv_bridge::env::InProcessEnv;
use auv_bridge::eval::{
    policy_by_name, prepare_world, run_episodes, wilson95, EvalSummary, Policy,
};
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
                resume,
                init: init.clone(),
                progress: opts.progress,
                ..TrainOptions::fresh(scene, *seed, step.dir.clone(), *steps)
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
            stochastic,
            envs,
            ..
        } => {
            let t = Instant::now();
            let (sim, mut policy) = eval_world(&step.kind)?;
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
        StepKind::Curve {
            name,
            x,
            sonar,
            members,
        } => curve(step, name, *x, sonar, members),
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

/// A robustness curve from the eval.json of its members: the figure, and its points as
/// curve.json and as a Markdown table (curve.md).
fn curve(
    step: &Step,
    name: &str,
    x: SonarParam,
    sonar: &str,
    members: &[CurveMember],
) -> Result<serde_json::Value, AgentError> {
    let mut series: Vec<plot::RateSeries> = Vec::new();
    let mut models: Vec<Vec<usize>> = Vec::new();
    for m in members {
        let p = m.dir.join("eval.json");
        let text = std::fs::read_to_string(&p).map_err(|e| AgentError::io(&p, e))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| AgentError::json(&p, e))?;
        let count = |k: &str| {
            v["summary"][k]
                .as_u64()
                .ok_or_else(|| AgentError::Other(format!("{}: no summary.{k}", p.display())))
        };
        let (episodes, success, collision) =
            (count("episodes")?, count("success")?, count("collision")?);
        let si = match series.iter().position(|s| s.label == m.label) {
            Some(i) => i,
            None => {
                series.push(plot::RateSeries {
                    label: m.label.clone(),
                    points: Vec::new(),
                });
                models.push(Vec::new());
                series.len() - 1
            }
        };
        let s = &mut series[si];
        match s.points.iter().position(|pt| pt.x == m.x) {
            Some(j) => {
                let pt = &mut s.points[j];
                pt.episodes += episodes;
                pt.success += success;
                pt.collision += collision;
                models[si][j] += 1;
            }
            None => {
                s.points.push(plot::RatePoint {
                    x: m.x,
                    episodes,
                    success,
                    collision,
                });
                models[si].push(1);
            }
        }
    }
    let title = format!("{name}: success and collisions ({sonar})");
    let mut files = plot::plot_rate_curves(&step.dir, &slug(name), &title, x.axis(), &series)?;
    let mut md = format!(
        "| policy | {} | models × episodes | success | 95 % CI | collision | 95 % CI |\n|---|---|---|---|---|---|---|\n",
        x.axis()
    );
    let mut points = Vec::new();
    for (s, ms) in series.iter().zip(&models) {
        for (pt, m) in s.points.iter().zip(ms) {
            let pct = |k: u64| 100.0 * k as f64 / pt.episodes as f64;
            let [slo, shi] = wilson95(pt.success, pt.episodes);
            let [clo, chi] = wilson95(pt.collision, pt.episodes);
            md.push_str(&format!(
                "| {} | {} | {} × {} | {:.2} % | {:.2}–{:.2} % | {:.2} % | {:.2}–{:.2} % |\n",
                s.label,
                pt.x,
                m,
                pt.episodes / *m as u64,
                pct(pt.success),
                100.0 * slo,
                100.0 * shi,
                pct(pt.collision),
                100.0 * clo,
                100.0 * chi,
            ));
            points.push(serde_json::json!({
                "label": s.label, "x": pt.x, "models": m, "episodes": pt.episodes,
                "success": pt.success, "success_ci95": [slo, shi],
                "collision": pt.collision, "collision_ci95": [clo, chi],
            }));
        }
    }
    let md_path = step.dir.join("curve.md");
    std::fs::write(&md_path, &md).map_err(|e| AgentError::io(&md_path, e))?;
    let value = serde_json::json!({ "name": name, "x": x, "sonar": sonar, "points": points });
    let json_path = step.dir.join("curve.json");
    run::write_json(&json_path, &value)?;
    files.extend([md_path, json_path]);
    Ok(serde_json::json!({ "files": files_json(&files)?, "points": value["points"] }))
}

fn files_json(files: &[PathBuf]) -> Result<serde_json::Value, AgentError> {
    serde_json::to_value(files).map_err(|e| AgentError::json("figure paths", e))
}

/// The world and the policy of an evaluation step: the source's world with the step's sonar,
/// CPM tracker and phase protocol, checked.
pub(super) fn eval_world(kind: &StepKind) -> Result<(SimConfig, Box<dyn Policy>), AgentError> {
    let StepKind::Eval {
        source,
        scene,
        sonar,
        cpm_tracker,
        cpm_coasting,
        cpm_guard,
        shield_fallback,
        shield_g,
        stochastic,
        fixed_phase,
        envs,
        ..
    } = kind
    else {
        return Err(AgentError::Other("not an evaluation step".into()));
    };
    let (mut sim, policy) = eval_policy(source, scene, *sonar, *envs, *stochastic)?;
    sim.scene.fixed_phase |= *fixed_phase;
    sonar.apply(&mut sim);
    if let Some(t) = cpm_tracker {
        sim.cpm.tracker = *t;
    }
    sim.cpm.coasting_in_action_g |= *cpm_coasting;
    if let Some(g) = cpm_guard {
        sim.cpm.guard = Some(*g);
    }
    if let Some(f) = shield_fallback {
        if !sim.obs.shield {
            let what = match source {
                EvalSource::Run(p) | EvalSource::Checkpoint(p) => p.display().to_string(),
                EvalSource::Policy(name) => name.clone(),
            };
            return Err(AgentError::Other(format!(
                "shield_fallback: {what} has no shield to fall back from"
            )));
        }
        sim.obs.shield_fallback = *f;
    }
    // shield-greedy's threshold, or one over a checkpoint's own shield.
    if let Some(g) = shield_g {
        if !sim.obs.shield {
            return Err(AgentError::Other(
                "shield_g: the checkpoint has no shield to set the threshold of".into(),
            ));
        }
        sim.obs.shield_g = Some(*g);
    }
    sim.validate()
        .map_err(|e| AgentError::Other(e.to_string()))?;
    Ok((sim, policy))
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

#[cfg(test)]
mod tests {
    use super::*;
    use auv_plugins::sonar::SonarConfig;
    use std::path::Path;

    /// Every evaluation step of a parsed file runs in a world with the sonar its row names,
    /// scripted policies and checkpoints alike (over a checkpoint's own realistic sonar).
    #[test]
    fn the_sonar_of_an_eval_row_reaches_the_simulation() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let text = r#"
[defaults]
scene = "dense"
eval_episodes = 4
[[eval]]
name = "cpm-greedy"
policy = "cpm-greedy"
cpm_tracker = "filtered"
sonars = [{ noise_std = 0.2, detection_probability = 0.9, occlusion = true }, "ideal", "realistic"]
[[eval]]
name = "dense model"
checkpoint = "models/cpm-lstm-ppo-plus_dense_seed0"
sonars = [{ noise_std = 0.25, detection_probability = 0.85 }, "ideal"]
cpm_coasting = true
"#;
        let exp = Experiment::parse(text, Path::new("experiments/t.toml"), &repo).unwrap();
        assert_eq!(exp.spec.evals.len(), 5);
        let opts = Options {
            out: std::env::temp_dir().join("auv-sonar-reaches"),
            smoke: false,
            dry_run: true,
            progress: false,
        };
        let steps = plan(&exp, &opts).unwrap();
        let custom = |noise_std, detection_probability, occlusion| SonarConfig {
            noise_std,
            detection_probability,
            occlusion,
            ..SonarConfig::default()
        };
        let want = [
            custom(0.2, 0.9, true),
            SonarConfig::default(),
            SonarConfig::realistic(),
            custom(0.25, 0.85, false),
            SonarConfig::default(),
        ];
        assert_eq!(steps.len(), want.len());
        for (step, want) in steps.iter().zip(want) {
            let (sim, _) = eval_world(&step.kind).unwrap();
            assert_eq!(sim.sonar, want, "{}", step.id);
        }
        // The checkpoint keeps its own CPM tracker; the scripted rows get the one asked for.
        let (sim, _) = eval_world(&steps[3].kind).unwrap();
        assert_eq!(sim.cpm.tracker, auv_plugins::cpm::Tracker::FILTERED);
        // `cpm_coasting` reaches the rows that ask for it, and only those.
        for (i, step) in steps.iter().enumerate() {
            let (sim, _) = eval_world(&step.kind).unwrap();
            assert_eq!(sim.cpm.coasting_in_action_g, i >= 3, "{}", step.id);
        }
        // Distinct sonars are distinct steps, each with its own hash.
        let mut hashes: Vec<&str> = steps.iter().map(|s| s.hash.as_str()).collect();
        hashes.sort();
        hashes.dedup();
        assert_eq!(hashes.len(), steps.len());
    }

    /// `shield_g` reaches shield-greedy's world, a checkpoint's over its own, and the step's
    /// identity; another scripted policy, and a threshold outside [-1, 1] (or [-2, 1] with a
    /// guard below the floor), is refused when the file is read.
    #[test]
    fn the_shield_threshold_of_an_eval_row_reaches_shield_greedy() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let file = |row: &str| format!("[defaults]\nscene = \"dense\"\neval_episodes = 4\n{row}");
        let text = file(
            "[[eval]]\npolicy = \"shield-greedy\"\nshield_g = -0.5\n\
             [[eval]]\npolicy = \"shield-greedy\"\n\
             [[eval]]\npolicy = \"shield-greedy\"\nshield_g = -1.5\n\
             cpm_guard = { steps = 8, margin = 0.2, below_floor = true }\n\
             [[eval]]\ncheckpoint = \"models/cpm-lstm-ppo-plus_dense-guard_seed0\"\nshield_g = -0.5\n",
        );
        let exp = Experiment::parse(&text, Path::new("experiments/t.toml"), &repo).unwrap();
        let opts = Options {
            out: std::env::temp_dir().join("auv-shield-g-reaches"),
            smoke: false,
            dry_run: true,
            progress: false,
        };
        let steps = plan(&exp, &opts).unwrap();
        let worlds: Vec<SimConfig> = steps
            .iter()
            .map(|s| eval_world(&s.kind).unwrap().0)
            .collect();
        assert_eq!(worlds[0].obs.shield_g, Some(-0.5));
        assert!(worlds[0].obs.shield);
        assert_eq!(worlds[1].obs.shield_g, None);
        assert_ne!(steps[0].hash, steps[1].hash);
        // Contact only: below -1 with the guard's mark below G's floor.
        assert_eq!(worlds[2].obs.shield_g, Some(-1.5));
        assert!(worlds[2].cpm.guard.unwrap().below_floor);
        // Over a checkpoint's own shield (trained at -0.6), the row's threshold.
        assert_eq!(worlds[3].obs.shield_g, Some(-0.5));
        assert!(worlds[3].cpm.guard.is_some());
        for (row, want) in [
            (
                "[[eval]]\npolicy = \"cpm-greedy\"\nshield_g = -0.5\n",
                "shield-greedy",
            ),
            (
                "[[eval]]\npolicy = \"shield-greedy\"\nshield_g = -1.5\n",
                "[-1, 1]",
            ),
            (
                "[[eval]]\npolicy = \"shield-greedy\"\nshield_g = -2.5\n\
                 cpm_guard = { steps = 8, margin = 0.2, below_floor = true }\n",
                "[-2, 1]",
            ),
        ] {
            let err = Experiment::parse(&file(row), Path::new("experiments/t.toml"), &repo)
                .err()
                .unwrap_or_else(|| panic!("accepted {row}"))
                .to_string();
            assert!(err.contains("shield_g") && err.contains(want), "{err}");
        }
    }

    /// `cpm_guard` and `shield_fallback` reach the rows that ask for them, scripted and
    /// checkpoint alike, and enter their hashes; a fallback without a shield is an error when
    /// the step runs, and a bad value when the file is read.
    #[test]
    fn the_guard_and_the_fallback_of_an_eval_row_reach_its_world() {
        use auv_plugins::cpm::Guard;
        use auv_plugins::observation::ShieldFallback;
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let file = |rows: &str| format!("[defaults]\nscene = \"dense\"\neval_episodes = 4\n{rows}");
        let text = file(
            "[[eval]]\npolicy = \"shield-greedy\"\n\
             [[eval]]\npolicy = \"shield-greedy\"\ncpm_guard = { steps = 8, margin = 0.2 }\n\
             shield_fallback = \"best\"\n\
             [[eval]]\ncheckpoint = \"models/cpm-lstm-ppo-plus_dense_seed0\"\n\
             cpm_guard = { steps = 3, margin = 0.1 }\nshield_fallback = \"best\"\n\
             [[eval]]\npolicy = \"cpm-greedy\"\nshield_fallback = \"best\"\n",
        );
        let exp = Experiment::parse(&text, Path::new("experiments/t.toml"), &repo).unwrap();
        let opts = Options {
            out: std::env::temp_dir().join("auv-guard-reaches"),
            smoke: false,
            dry_run: true,
            progress: false,
        };
        let steps = plan(&exp, &opts).unwrap();
        let world = |i: usize| eval_world(&steps[i].kind).unwrap().0;
        assert_eq!(world(0).cpm.guard, None);
        assert_eq!(world(0).obs.shield_fallback, ShieldFallback::Inside);
        let guarded = world(1);
        assert_eq!(guarded.cpm.guard, Some(Guard::new(8, 0.2)));
        assert_eq!(guarded.obs.shield_fallback, ShieldFallback::Best);
        let model = world(2);
        assert_eq!(model.cpm.guard, Some(Guard::new(3, 0.1)));
        assert_eq!(model.obs.shield_fallback, ShieldFallback::Best);
        assert_ne!(steps[0].hash, steps[1].hash);
        let err = eval_world(&steps[3].kind).err().unwrap().to_string();
        assert!(err.contains("no shield"), "{err}");
        // A row without the keys hashes alike whatever rows stand beside it (that the keys
        // leave existing hashes alone is `shipped_plans_keep_their_step_hashes`'s to check).
        let plain = plan(
            &Experiment::parse(
                &file("[[eval]]\npolicy = \"shield-greedy\"\n"),
                Path::new("experiments/t.toml"),
                &repo,
            )
            .unwrap(),
            &opts,
        )
        .unwrap();
        assert_eq!(plain[0].hash, steps[0].hash);
        for bad in [
            "cpm_guard = { steps = 0, margin = 0.2 }",
            "cpm_guard = { steps = 2 }",
            "shield_fallback = \"nearest\"",
        ] {
            let row = format!("[[eval]]\npolicy = \"shield-greedy\"\n{bad}\n");
            assert!(
                Experiment::parse(&file(&row), Path::new("experiments/t.toml"), &repo).is_err(),
                "accepted {bad}"
            );
        }
    }
}
