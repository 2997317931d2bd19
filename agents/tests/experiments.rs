//! The shipped experiment files, end to end at their smoke budget (real training, tiny
//! budget): every step runs, a second invocation skips everything, a changed config reruns
//! exactly what depends on it, an interrupted PPO run resumes, and bad files are clear errors.

use auv_agents::experiment::{self, Experiment, ExperimentError, Options, StepStatus};
use std::path::{Path, PathBuf};

fn shipped_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments")
}

fn shipped() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(shipped_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("auv-exp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn opts(out: &Path) -> Options {
    Options {
        out: out.to_path_buf(),
        smoke: true,
        dry_run: false,
        progress: false,
    }
}

fn statuses(s: &experiment::RunSummary, st: StepStatus) -> Vec<String> {
    s.steps
        .iter()
        .filter(|o| o.status == st)
        .map(|o| o.id.clone())
        .collect()
}

#[test]
fn shipped_experiments_run_skip_rerun_and_resume() {
    let files = shipped();
    let names: Vec<String> = files
        .iter()
        .map(|f| f.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    for want in [
        "exp1-basic",
        "exp2-multi-dynamic",
        "exp3-random",
        "hard-dense-sonar",
        "dense-realistic",
        "dense-coast",
        "baselines-plus",
        "paper-readings",
        "paper-table2",
        "sonar-robustness",
        "sonar-randomised",
        "exp1-basic-paper",
        "guarded-paths",
        "guarded-paths-contact",
        "sonar-robustness-guarded",
    ] {
        assert!(names.iter().any(|n| n == want), "missing {want}.toml");
    }
    // Copies, so that a file can be edited without touching the shipped ones; relative paths
    // (the shipped model) still resolve against the repository.
    let exp_dir = tmp("files").join("experiments");
    std::fs::create_dir_all(&exp_dir).unwrap();
    for f in &files {
        std::fs::copy(f, exp_dir.join(f.file_name().unwrap())).unwrap();
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let load = |name: &str| {
        let p = exp_dir.join(format!("{name}.toml"));
        Experiment::parse(&std::fs::read_to_string(&p).unwrap(), &p, &repo).unwrap()
    };
    let out = tmp("out");
    let t = std::time::Instant::now();

    // 1. Every experiment runs end to end. exp3 reuses the exp2 runs it transfers from.
    for name in &names {
        let exp = load(name);
        let s = experiment::run(&exp, &opts(&out)).unwrap();
        let skipped = statuses(&s, StepStatus::Skipped);
        // Runs an experiment earlier in this loop trained as its upstream (guarded-paths-contact
        // sorts before guarded-paths and trains its runs).
        let upstream = |id: &str| match name.as_str() {
            "exp3-random" => id.starts_with("exp2-multi-dynamic/train/"),
            "guarded-paths" => id.starts_with("guarded-paths/train/"),
            _ => false,
        };
        for id in &skipped {
            assert!(upstream(id), "{id} skipped on a first run");
        }
        assert!(s.steps.len() > skipped.len());
        let dir = out.join(name);
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("experiment.json")).unwrap())
                .unwrap();
        // One table row per evaluation, each with the smoke episode count per model (the
        // file's, or the row's own for a slow policy).
        let rows = doc["table"].as_array().unwrap();
        assert_eq!(rows.len(), exp.spec.evals.len(), "{name}");
        for (r, e) in rows.iter().zip(&exp.spec.evals) {
            assert_eq!(
                r["episodes_per_model"],
                e.smoke_episodes.unwrap_or(16),
                "{name}: {r}"
            );
            let counts = ["success", "collision", "out_of_bounds", "time_limit"]
                .iter()
                .map(|k| r[k].as_u64().unwrap())
                .sum::<u64>()
                + ["return_limit", "time_limit_failure"]
                    .iter()
                    .filter_map(|k| r[k].as_u64())
                    .sum::<u64>();
            assert_eq!(counts, r["episodes"].as_u64().unwrap());
        }
        let md = std::fs::read_to_string(dir.join("table.md")).unwrap();
        assert!(md.contains("| policy | models × episodes | success | fail |"));
        for e in &exp.spec.evals {
            let label = e
                .name
                .clone()
                .or(e.run.clone())
                .or(e.policy.clone())
                .unwrap();
            assert!(
                md.contains(&format!("| {label} |")),
                "{name}: no row {label}"
            );
        }
        // Every training run finished its budget and left a final checkpoint.
        for st in doc["steps"].as_array().unwrap() {
            assert_eq!(st["status"], "done", "{st}");
        }
        for r in &exp.spec.runs {
            let d = dir.join("train").join(format!("{}-seed0", r.name));
            assert!(d.join("final/meta.json").is_file(), "{}", d.display());
            assert!(
                std::fs::read_to_string(d.join("episodes.jsonl"))
                    .unwrap()
                    .lines()
                    .count()
                    > 0
            );
        }
        // Figures exist.
        for p in doc["plots"].as_array().unwrap() {
            for f in p.as_array().unwrap() {
                assert!(Path::new(f.as_str().unwrap()).is_file(), "{f}");
            }
        }
    }
    // The paper's figures are shown beside ours, labelled as such.
    let md = std::fs::read_to_string(out.join("exp2-multi-dynamic/table.md")).unwrap();
    assert!(
        md.contains("| CPM-LSTM-PPO (paper, Table 2) | 5000 episodes | – | – | 567.29 | 70.76 % |")
    );
    // The realistic sonar is a separate table in the harder tier.
    let md = std::fs::read_to_string(out.join("hard-dense-sonar/table.md")).unwrap();
    assert!(md.contains("## Evaluation: dense, ideal sonar"));
    assert!(md.contains("## Evaluation: dense, realistic sonar"));
    // The transfer run started from exp2's checkpoint of the same seed.
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            out.join("exp3-random/train/cpm-lstm-ppo-transfer-seed0/config.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert!(cfg["init"]
        .as_str()
        .unwrap()
        .ends_with("exp2-multi-dynamic/train/cpm-lstm-ppo-seed0/final"));
    eprintln!("first pass: {:.1} s", t.elapsed().as_secs_f64());

    // 2. A second invocation skips every step.
    for name in &names {
        let s = experiment::run(&load(name), &opts(&out)).unwrap();
        assert_eq!(
            statuses(&s, StepStatus::Skipped).len(),
            s.steps.len(),
            "{name}: {:?}",
            s.steps
        );
    }

    // 3. A changed config reruns that run and what reads it, nothing else.
    let p = exp_dir.join("exp1-basic.toml");
    let text = std::fs::read_to_string(&p).unwrap();
    let changed = text.replace(
        "set.\"lstm-ppo\" = [\"envs=4\"",
        "set.\"lstm-ppo\" = [\"lr=1e-4\", \"envs=4\"",
    );
    assert_ne!(changed, text);
    std::fs::write(&p, changed).unwrap();
    let s = experiment::run(&load("exp1-basic"), &opts(&out)).unwrap();
    let mut ran = statuses(&s, StepStatus::Ran);
    ran.sort();
    assert_eq!(
        ran,
        [
            "exp1-basic/eval/01-lstm-ppo-seed0",
            "exp1-basic/plots/fig10-reward-ablation",
            "exp1-basic/train/lstm-ppo-seed0",
        ]
    );
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("exp1-basic/train/lstm-ppo-seed0/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg["config"]["lr"], 1e-4);
    // A change in an upstream experiment reruns the transfer run that starts from it.
    let p2 = exp_dir.join("exp2-multi-dynamic.toml");
    let text = std::fs::read_to_string(&p2).unwrap();
    std::fs::write(
        &p2,
        text.replace(
            "set.\"cpm-lstm-ppo\" = [\"envs=4\"",
            "set.\"cpm-lstm-ppo\" = [\"lr=1e-4\", \"envs=4\"",
        ),
    )
    .unwrap();
    let s = experiment::run(&load("exp3-random"), &opts(&out)).unwrap();
    let ran = statuses(&s, StepStatus::Ran);
    assert!(ran.contains(&"exp2-multi-dynamic/train/cpm-lstm-ppo-seed0".to_string()));
    assert!(ran.contains(&"exp3-random/train/cpm-lstm-ppo-transfer-seed0".to_string()));
    // The from-scratch runs and their evaluations do not read exp2.
    assert!(
        !ran.iter()
            .any(|r| r.contains("scratch") && !r.contains("/plots/")),
        "{ran:?}"
    );
    assert!(ran.contains(&"exp3-random/plots/fig15-16-transfer-vs-scratch".to_string()));

    // 4. An interrupted PPO run (marker still `running`, no final checkpoint) resumes from
    //    its newest periodic checkpoint and reaches its budget.
    let run = out.join("exp1-basic/train/cpm-lstm-ppo-seed0");
    let marker = run.join("step.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&marker).unwrap()).unwrap();
    m["status"] = "running".into();
    std::fs::write(&marker, m.to_string()).unwrap();
    std::fs::remove_dir_all(run.join("final")).unwrap();
    let ckpts = run.join("checkpoints");
    let mut all: Vec<PathBuf> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    all.sort();
    assert!(all.len() >= 2, "{all:?}");
    std::fs::remove_dir_all(all.pop().unwrap()).unwrap(); // as if killed before the last one
    let s = experiment::run(&load("exp1-basic"), &opts(&out)).unwrap();
    assert_eq!(
        statuses(&s, StepStatus::Resumed),
        ["exp1-basic/train/cpm-lstm-ppo-seed0"]
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&marker).unwrap()).unwrap();
    assert_eq!(report["status"], "done");
    assert_eq!(report["result"]["global_step"], 8192);
    assert!(run.join("final/meta.json").is_file());
    // The resumed run's final weights are new, so what reads them is redone.
    let mut ran = statuses(&s, StepStatus::Ran);
    ran.sort();
    assert_eq!(
        ran,
        [
            "exp1-basic/eval/00-cpm-lstm-ppo-seed0",
            "exp1-basic/plots/fig10-reward-ablation",
            "exp1-basic/plots/fig7-8-cpm-lstm-ppo",
            "exp1-basic/plots/fig9-path-cpm-lstm-ppo",
        ]
    );

    eprintln!("total: {:.1} s", t.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(exp_dir.parent().unwrap());
}

fn parse_err(text: &str) -> String {
    let p = PathBuf::from("experiments/broken.toml");
    match Experiment::parse(text, &p, Path::new(".")) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => {
            assert!(matches!(e, ExperimentError::File { .. }), "{e:?}");
            e.to_string()
        }
    }
}

#[test]
fn bad_experiment_files_name_the_file_and_the_field() {
    let base = "[defaults]\nscene = \"basic\"\nsteps = 100\n";
    let cases: &[(&str, &[&str])] = &[
        // A misspelt key.
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\nstpes = 5\n",
            &["stpes"],
        ),
        ("[[run]]\nname = \"a\"\nalgo = \"ppo9\"\n", &["run[0]", ".algo", "ppo9"]),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\nset = [\"nonsense=1\"]\n",
            &["run[0]", ".set", "nonsense"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"dqn\"\nset = [\"lr=abc\"]\n",
            &["run[0]", ".set"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\nscene = \"atlantis\"\n",
            &["run[0]", ".scene"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\n[[eval]]\nrun = \"b\"\n",
            &["eval[0]", ".run", "`b`"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\nseeds = [1000003]\n[[eval]]\nrun = \"a\"\n",
            &["eval[0]", ".seed", "training seed"],
        ),
        (
            "[[eval]]\npolicy = \"cpm-greedy\"\ncheckpoint = \"x\"\n",
            &["eval[0]", "exactly one"],
        ),
        (
            "[[eval]]\npolicy = \"telepathy\"\n",
            &["eval[0]", ".policy", "telepathy", "shield-greedy", "oracle"],
        ),
        (
            "[[eval]]\npolicy = \"oracle\"\n[[path]]\nname = \"p\"\npolicy = \"telepathy\"\n",
            &["path[0]", ".policy", "telepathy", "cpm-lookahead", "random"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\n[[plot]]\nname = \"p\"\nruns = [\"a\", \"z\"]\n",
            &["plot[0]", ".runs", "`z`"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\ninit = { run = \"a\" }\n",
            &["run[0]", ".init"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"dqn\"\ninit = { checkpoint = \"m\" }\n",
            &["run[0]", ".init"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\n[smoke]\nset.trpo = [\"envs=1\"]\n",
            &["smoke.set.trpo"],
        ),
        (
            "[[run]]\nname = \"a\"\nalgo = \"cpm-lstm-ppo\"\nsteps = \"many\"\n",
            &["steps"],
        ),
    ];
    for (body, needles) in cases {
        let msg = parse_err(&format!("{base}{body}"));
        assert!(msg.starts_with("experiments/broken.toml: "), "{msg}");
        for n in *needles {
            assert!(msg.contains(n), "`{n}` not in: {msg}");
        }
    }
    // A run without any step budget.
    let msg = parse_err("[[run]]\nname = \"a\"\nalgo = \"lstm-ppo\"\nscene = \"basic\"\n");
    assert!(msg.contains("run[0] (`a`).steps"), "{msg}");
    // A missing file, by name.
    let e = experiment::find("no-such-experiment", &shipped_dir()).unwrap_err();
    assert!(e.to_string().contains("no-such-experiment"), "{e}");
    // Every shipped file parses (the cheap check, for a fast failure).
    for f in shipped() {
        Experiment::load(&f).unwrap();
    }
}

/// A sonar given by its parameters is checked when the file is read: out-of-range values,
/// unknown names and fields are errors that name the file, the row and the field.
#[test]
fn bad_sonar_parameters_name_the_row_and_the_field() {
    let base = "[defaults]\nscene = \"dense\"\n[[eval]]\npolicy = \"cpm-greedy\"\n";
    let cases: &[(&str, &[&str])] = &[
        (
            "sonar = { noise_std = -0.1 }\n",
            &[
                "eval[0] (`cpm-greedy`).sonar",
                "sonar noise -0.1 must be >= 0",
            ],
        ),
        (
            "sonar = { detection_probability = 1.2 }\n",
            &[
                "eval[0] (`cpm-greedy`).sonar",
                "detection probability 1.2 must be in [0, 1]",
            ],
        ),
        (
            "sonars = [\"ideal\", { noise_std = 0.1, detection_probability = -0.5 }]\n",
            &["eval[1] (`cpm-greedy`).sonar", "detection probability -0.5"],
        ),
        ("sonar = { range = 0.0 }\n", &["sonar range 0 must be > 0"]),
        (
            "sonar = \"foggy\"\n",
            &["foggy", "\"ideal\", \"realistic\""],
        ),
        ("sonar = { noise = 0.1 }\n", &["unknown field `noise`"]),
        ("sonar = { noise_std = \"lots\" }\n", &["noise_std"]),
        (
            "sonar = \"realistic\"\nsonars = [\"ideal\"]\n",
            &["eval[0]", "give `sonar` or `sonars`, not both"],
        ),
        (
            "[[curve]]\nname = \"c\"\nx = \"noise_std\"\nsonar = { detection_probability = 0.5 }\n",
            &["curve[0] (`c`)", "no [[eval]] row has this sonar"],
        ),
        ("[[curve]]\nname = \"c\"\nx = \"range\"\n", &["x", "range"]),
    ];
    for (body, needles) in cases {
        let msg = parse_err(&format!("{base}{body}"));
        assert!(msg.starts_with("experiments/broken.toml: "), "{msg}");
        for n in *needles {
            assert!(msg.contains(n), "`{n}` not in: {msg}");
        }
    }
}

/// Sonar sweeps: one row per sonar, the rows of a sweep on the same episodes (greedy reads no
/// sonar, so its counts do not move; cpm-greedy does), checkpoints pooled into one row, and a
/// curve per swept parameter with every row's points, drawn as PNG and SVG. The shipped
/// `sonar-robustness` file runs at its smoke budget with the others above.
#[test]
fn sonar_sweeps_make_one_row_per_sonar_and_their_curves() {
    let sweep = r#"[
    { noise_std = 0.0, detection_probability = 0.95, occlusion = true },
    { noise_std = 0.3, detection_probability = 0.95, occlusion = true },
    { noise_std = 0.1, detection_probability = 0.8, occlusion = true },
    { noise_std = 0.1, detection_probability = 0.95, occlusion = true },
]"#;
    let text = format!(
        r#"
[defaults]
scene = "dense"
eval_episodes = 6
[[eval]]
name = "dense models"
checkpoints = ["models/cpm-lstm-ppo-plus_dense_seed0", "models/cpm-lstm-ppo-plus_dense_seed1"]
sonars = {sweep}
[[eval]]
name = "greedy"
policy = "greedy"
sonars = {sweep}
[[eval]]
name = "cpm-greedy"
policy = "cpm-greedy"
sonars = {sweep}
[[curve]]
name = "noise"
x = "noise_std"
sonar = {{ detection_probability = 0.95, occlusion = true }}
[[curve]]
name = "detection"
x = "detection_probability"
sonar = {{ noise_std = 0.1, occlusion = true }}
"#
    );
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let exp = Experiment::parse(&text, Path::new("experiments/sweep.toml"), &repo).unwrap();
    let out = tmp("sonar-sweep");
    let o = Options {
        smoke: false,
        ..opts(&out)
    };
    let s = experiment::run(&exp, &o).unwrap();
    assert!(s.steps.iter().all(|o| o.status == StepStatus::Ran));
    let dir = out.join("sweep");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("experiment.json")).unwrap())
            .unwrap();
    let rows = doc["table"].as_array().unwrap();
    assert_eq!(rows.len(), 3 * 4);
    assert_eq!(rows[0]["sonar"], "σ 0 m, detection 0.95, occlusion");
    assert_eq!(rows[2]["sonar"], "σ 0.1 m, detection 0.8, occlusion");
    // The checkpoints pool into one row per sonar.
    assert_eq!(rows[0]["models"], 2);
    assert_eq!(rows[0]["episodes"], 12);
    let of = |label: &str| -> Vec<&serde_json::Value> {
        rows.iter().filter(|r| r["label"] == label).collect()
    };
    let greedy = of("greedy");
    for r in &greedy {
        for k in ["success", "collision", "time_limit", "avg_steps_mean"] {
            assert_eq!(r[k], greedy[0][k], "{k}: {r}");
        }
    }
    let cg = of("cpm-greedy");
    assert_ne!(
        (&cg[0]["success"], &cg[0]["avg_steps_mean"]),
        (&cg[1]["success"], &cg[1]["avg_steps_mean"]),
        "σ = 0 and σ = 0.3 m gave cpm-greedy the same episodes"
    );
    for (curve, xs) in [
        ("noise", vec![0.0, 0.1, 0.3]),
        ("detection", vec![0.8, 0.95]),
    ] {
        let d = dir.join("plots").join(curve);
        assert!(d.join(format!("{curve}.png")).is_file());
        assert!(d.join(format!("{curve}.svg")).is_file());
        let c: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("curve.json")).unwrap()).unwrap();
        let pts = c["points"].as_array().unwrap();
        assert_eq!(pts.len(), 3 * xs.len(), "{curve}");
        for label in ["dense models", "greedy", "cpm-greedy"] {
            let mut got: Vec<f64> = pts
                .iter()
                .filter(|p| p["label"] == label)
                .map(|p| p["x"].as_f64().unwrap())
                .collect();
            got.sort_by(f64::total_cmp);
            assert_eq!(got, xs, "{curve}: {label}");
        }
        for p in pts {
            let n = p["episodes"].as_u64().unwrap();
            assert_eq!(n, 6 * p["models"].as_u64().unwrap());
            for (k, ci) in [("success", "success_ci95"), ("collision", "collision_ci95")] {
                let rate = p[k].as_u64().unwrap() as f64 / n as f64;
                let ci = p[ci].as_array().unwrap();
                assert!(ci[0].as_f64().unwrap() <= rate && rate <= ci[1].as_f64().unwrap());
            }
        }
        let md = std::fs::read_to_string(dir.join("table.md")).unwrap();
        assert!(md.contains(&format!("## Curve: {curve}")));
    }
    // A second invocation skips every step, curves included.
    let s = experiment::run(&exp, &o).unwrap();
    assert!(s.steps.iter().all(|o| o.status == StepStatus::Skipped));
    let _ = std::fs::remove_dir_all(&out);
}

/// `[[eval]]` and `[[path]]` take every scripted policy of the registry.
#[test]
fn every_scripted_policy_is_an_eval_and_a_path_policy() {
    for name in auv_bridge::eval::POLICY_NAMES {
        let text = format!(
            "[defaults]\nscene = \"basic\"\nsteps = 100\n[[eval]]\npolicy = \"{name}\"\n\
             [[path]]\nname = \"p\"\npolicy = \"{name}\"\n"
        );
        let p = PathBuf::from("experiments/policies.toml");
        if let Err(e) = Experiment::parse(&text, &p, Path::new(".")) {
            panic!("{name}: {e}");
        }
    }
}

#[test]
fn a_missing_checkpoint_fails_before_anything_runs() {
    let p = PathBuf::from("experiments/broken.toml");
    let e = Experiment::parse(
        "[[eval]]\nscene = \"basic\"\ncheckpoint = \"models/no-such-model\"\n",
        &p,
        Path::new("."),
    )
    .unwrap();
    let out = tmp("missing");
    let mut o = opts(&out);
    o.dry_run = true;
    let msg = experiment::run(&e, &o).unwrap_err().to_string();
    assert!(msg.starts_with("experiments/broken.toml: "), "{msg}");
    assert!(
        msg.contains("eval[0]") && msg.contains(".checkpoint"),
        "{msg}"
    );
    assert!(std::fs::read_dir(&out).unwrap().next().is_none());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn hashes_are_fnv1a_of_sorted_json_and_spread_is_the_sample_sd() {
    // Key order in the source does not matter (serde_json sorts maps); the value is FNV-1a 64
    // of `{"a":1,"b":[2,3]}`, computed independently.
    let v: serde_json::Value = serde_json::from_str(r#"{"b":[2,3],"a":1}"#).unwrap();
    assert_eq!(experiment::config_hash(&v), "55bed68470220de4");
    assert_ne!(
        experiment::config_hash(&serde_json::json!({"a": 1, "b": [3, 2]})),
        "55bed68470220de4"
    );
    let (m, sd) = experiment::mean_sd(&[0.5, 0.7, 0.9]);
    assert!((m.unwrap() - 0.7).abs() < 1e-12);
    assert!((sd.unwrap() - 0.2).abs() < 1e-12);
    assert_eq!(experiment::mean_sd(&[0.3]), (Some(0.3), None));
    assert_eq!(experiment::mean_sd(&[]), (None, None));
}

/// A reduced budget (`auv experiment NAME --seeds .. --steps .. --eval-episodes ..`) replaces
/// the file's seeds, steps and episode counts, also in the experiment it transfers from, and
/// drops the smoke section's per-algorithm overrides; an empty budget is an error.
#[test]
fn a_reduced_budget_replaces_seeds_steps_and_episodes() {
    use auv_agents::experiment::{SmokeSpec, StepKind};
    let file = shipped_dir().join("exp3-random.toml");
    let budget = SmokeSpec {
        steps: Some(1234),
        seeds: Some(vec![7]),
        eval_episodes: Some(9),
        set: Default::default(),
    };
    let e = Experiment::load(&file)
        .unwrap()
        .with_budget(budget)
        .unwrap();
    let out = tmp("budget");
    let steps = experiment::plan(&e, &opts(&out)).unwrap();
    let _ = std::fs::remove_dir_all(&out);
    let (mut trains, mut evals) = (0, 0);
    for s in &steps {
        match &s.kind {
            StepKind::Train {
                seed, steps, sets, ..
            } => {
                trains += 1;
                assert_eq!((*seed, *steps), (7, 1234), "{}", s.id);
                assert!(
                    !sets.iter().any(|x| x == "checkpoint_every=2"),
                    "{}: {sets:?}",
                    s.id
                );
            }
            StepKind::Eval { episodes, .. } => {
                evals += 1;
                assert_eq!(*episodes, 9, "{}", s.id);
            }
            _ => {}
        }
    }
    // exp3 trains from exp2's checkpoints: those runs are in the plan, under the budget too.
    assert!(
        steps
            .iter()
            .any(|s| s.id.starts_with("exp2-multi-dynamic/train/")),
        "{:?}",
        steps.iter().map(|s| &s.id).collect::<Vec<_>>()
    );
    assert!(trains >= 3 && evals >= 2, "{trains} {evals}");
    let empty = SmokeSpec {
        seeds: Some(vec![]),
        ..Default::default()
    };
    let err = Experiment::load(&file)
        .unwrap()
        .with_budget(empty)
        .unwrap_err()
        .to_string();
    assert!(err.contains("seed list is empty"), "{err}");
}

/// Experiment caches key on the step hashes: refactoring how configurations are resolved or
/// serialised must not move them. One FNV-1a digest per shipped file and budget over every
/// step's `id hash`, pinned from the planner before the experiment module was split (the paper-protocol
/// files since they were added).
#[test]
fn shipped_plans_keep_their_step_hashes() {
    let pinned = [
        ("baselines-plus", false, "1b106e5bfddda21f"),
        ("baselines-plus", true, "7a09d341c0aa4a76"),
        ("dense-coast", false, "5cd0e09988c92ef3"),
        ("dense-coast", true, "d84d8cfb03fb399e"),
        ("dense-realistic", false, "abe926b15e17b3bb"),
        ("dense-realistic", true, "78f06a2732feab31"),
        ("exp1-basic-paper", false, "a2508e55f684f11c"),
        ("exp1-basic-paper", true, "8c95ae4e9adaa477"),
        ("exp1-basic", false, "d00b19e01ccd1a10"),
        ("exp1-basic", true, "07f3dccb228b14e8"),
        ("exp2-multi-dynamic", false, "362614c06ea13cf1"),
        ("exp2-multi-dynamic", true, "ac0fe2c745f407bb"),
        ("exp3-random", false, "d0e0aaa07be6eeb7"),
        ("exp3-random", true, "164fe58a3dc219fc"),
        ("guarded-paths-contact", false, "f34019d1320466a6"),
        ("guarded-paths-contact", true, "859158e2efa408ce"),
        ("guarded-paths", false, "4d5c214de20cab48"),
        ("guarded-paths", true, "42512a2804fbca55"),
        ("hard-dense-sonar", false, "d3e6a3094cdb1d99"),
        ("hard-dense-sonar", true, "8fb73bf1fa5fab00"),
        ("paper-readings", false, "3333982952f8432b"),
        ("paper-readings", true, "1e1438d69bf5d0a0"),
        ("paper-table2", false, "963cb0c68cc079b3"),
        ("paper-table2", true, "0b2adcc4eb26a3e6"),
        ("sonar-randomised", false, "d28eeedffcec24b0"),
        ("sonar-randomised", true, "fa8ffbdbc9c98b7a"),
        ("sonar-robustness-guarded", false, "fea38e021e996217"),
        ("sonar-robustness-guarded", true, "79b12257cb30d9e5"),
        ("sonar-robustness", false, "56276baf198f7056"),
        ("sonar-robustness", true, "61b22f5b6505b266"),
    ];
    let out = tmp("pinned-hashes");
    let mut got = Vec::new();
    for f in shipped() {
        let e = Experiment::load(&f).unwrap();
        for smoke in [false, true] {
            let o = Options {
                smoke,
                ..opts(&out)
            };
            let steps = experiment::plan(&e, &o).unwrap();
            let listing: Vec<String> = steps
                .iter()
                .map(|s| format!("{} {}", s.id, s.hash))
                .collect();
            let digest = experiment::config_hash(&serde_json::Value::String(listing.join("\n")));
            got.push((e.name.clone(), smoke, digest));
        }
    }
    let _ = std::fs::remove_dir_all(&out);
    let got: Vec<(&str, bool, &str)> = got
        .iter()
        .map(|(n, s, d)| (n.as_str(), *s, d.as_str()))
        .collect();
    assert_eq!(got, pinned);
}

/// `protocol = "paper"`: every run trains in the fixed scene (its resolved configuration says
/// so, and so does its hash), every evaluation runs in it with sampled actions, and the
/// held-out experiments' plans are untouched (their hashes are pinned above).
#[test]
fn the_paper_protocol_fixes_the_scene_and_samples_actions() {
    use auv_agents::experiment::StepKind;
    let e = Experiment::load(&shipped_dir().join("paper-readings.toml")).unwrap();
    let out = tmp("protocol");
    let steps = experiment::plan(&e, &opts(&out)).unwrap();
    let _ = std::fs::remove_dir_all(&out);
    let (mut trains, mut evals) = (0, 0);
    for s in &steps {
        match &s.kind {
            StepKind::Train { .. } => {
                trains += 1;
                let world = &s.identity["step"]["config"]["world"];
                assert_eq!(world["fixed_phase"], true, "{}", s.id);
            }
            StepKind::Eval {
                stochastic,
                fixed_phase,
                ..
            } => {
                evals += 1;
                assert!(*stochastic && *fixed_phase, "{}", s.id);
                assert_eq!(s.identity["step"]["protocol"], "paper", "{}", s.id);
            }
            _ => {}
        }
    }
    assert!(trains == 17 && evals == 18, "{trains} {evals}");
    // The readings reach the trained world.
    let cum = steps
        .iter()
        .find(|s| s.id.contains("cpm-lstm-ppo-cumulative"))
        .unwrap();
    assert_eq!(
        cum.identity["step"]["config"]["world"]["reward"]["termination"],
        "cumulative"
    );
    let det = steps
        .iter()
        .find(|s| s.id.contains("lstm-ppo-detached") && matches!(s.kind, StepKind::Train { .. }))
        .unwrap();
    assert_eq!(det.identity["step"]["config"]["heads"], "detached");
    let own = steps
        .iter()
        .find(|s| s.id.contains("lstm-ppo-critic-lstm") && matches!(s.kind, StepKind::Train { .. }))
        .unwrap();
    assert_eq!(own.identity["step"]["config"]["heads"], "critic-lstm");
}
