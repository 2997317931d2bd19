//! The report of an experiment: experiment.json (every step, its hash and result, and the
//! aggregates over seeds) and table.md (Table 2 style tables, steps to thresholds, wall times).

use super::cache::StepStatus;
use super::cache::{read_marker, Marker};
use super::plan::{Options, Step, StepKind};
use super::spec::Experiment;
use super::{io, Result};
use crate::error::AgentError;
use crate::run;
use auv_bridge::eval::wilson95;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;
use std::path::PathBuf;

/// The load average over 1, 5 and 15 minutes; None where the system does not report one.
pub(super) fn loadavg() -> Option<String> {
    let text = std::fs::read_to_string("/proc/loadavg").ok()?;
    Some(
        text.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" "),
    )
}

/// Mean and sample standard deviation (None for fewer than two values).
pub fn mean_sd(xs: &[f64]) -> (Option<f64>, Option<f64>) {
    if xs.is_empty() {
        return (None, None);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (Some(m), None);
    }
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (Some(m), Some(v.sqrt()))
}

/// One row of a Table 2: an evaluation over every training seed of its source.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub label: String,
    pub scene: String,
    pub sonar: String,
    /// Number of evaluated models (training seeds; 1 for a policy or a checkpoint).
    pub models: usize,
    pub episodes_per_model: u64,
    /// Pooled over models.
    pub success: u64,
    pub collision: u64,
    pub out_of_bounds: u64,
    pub time_limit: u64,
    /// Ends of the paper's alternative readings; written only when some episode ended so.
    #[serde(skip_serializing_if = "is_zero")]
    pub return_limit: u64,
    #[serde(skip_serializing_if = "is_zero")]
    pub time_limit_failure: u64,
    pub episodes: u64,
    /// Wilson 95 % interval of the pooled success rate.
    pub ci95: [f64; 2],
    /// Mean and standard deviation over models.
    pub success_rate_mean: Option<f64>,
    pub success_rate_sd: Option<f64>,
    pub avg_steps_mean: Option<f64>,
    pub avg_steps_sd: Option<f64>,
    pub path_efficiency_mean: Option<f64>,
    pub path_efficiency_sd: Option<f64>,
    /// Models without a single success (excluded from the step means).
    pub models_without_success: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct ThresholdRow {
    pub run: String,
    pub threshold: f64,
    /// First global step whose last-100-episode training success rate reached the threshold,
    /// per seed (None: not within the budget).
    pub per_seed: Vec<(u64, Option<u64>)>,
    pub mean_of_reached: Option<f64>,
    pub budget: u64,
}

/// The first global step of a run whose training success rate reached `threshold` (None: not
/// within its log).
fn steps_to_threshold(run_dir: &Path, threshold: f64) -> Result<Option<u64>> {
    let p = run_dir.join("updates.jsonl");
    let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
    for l in text.lines() {
        let v: serde_json::Value = serde_json::from_str(l).map_err(|e| AgentError::json(&p, e))?;
        let sr = v.get("recent_success_rate").and_then(|x| x.as_f64());
        if sr.is_some_and(|sr| sr >= threshold) {
            return Ok(v.get("global_step").and_then(|g| g.as_u64()));
        }
    }
    Ok(None)
}

fn fmt_opt(x: Option<f64>, prec: usize) -> String {
    x.map(|v| format!("{v:.prec$}"))
        .unwrap_or_else(|| "–".into())
}

fn fmt_pm(m: Option<f64>, sd: Option<f64>, prec: usize, scale: f64) -> String {
    match (m, sd) {
        (Some(m), Some(s)) => format!("{:.prec$} ± {:.prec$}", m * scale, s * scale),
        (Some(m), None) => format!("{:.prec$}", m * scale),
        _ => "–".into(),
    }
}

pub(super) fn write_report(
    exp: &Experiment,
    opts: &Options,
    steps: &[Step],
    summary: &RunSummary,
    load_start: Option<String>,
) -> Result<()> {
    let out = opts.out.join(&exp.name);
    std::fs::create_dir_all(&out).map_err(|e| io(&out, e))?;
    let markers = steps
        .iter()
        .map(|s| Ok((s, read_marker(&s.dir)?)))
        .collect::<Result<Vec<(&Step, Option<Marker>)>>>()?;

    // Evaluation rows, grouped by (scene, sonar) in file order.
    let mut rows: Vec<Row> = Vec::new();
    for (row_idx, e) in exp.spec.evals.iter().enumerate() {
        let sums = markers
            .iter()
            .filter(|(s, _)| matches!(s.kind, StepKind::Eval { row, .. } if row == row_idx))
            .filter_map(|(s, m)| Some((s, m.as_ref()?)))
            .map(|(s, m)| {
                serde_json::from_value(m.result["summary"].clone())
                    .map_err(|e| AgentError::json(s.dir.join("step.json"), e).into())
            })
            .collect::<Result<Vec<EvalSummaryLite>>>()?;
        if sums.is_empty() {
            continue;
        }
        let rates: Vec<f64> = sums.iter().map(|s| s.success_rate).collect();
        let avg: Vec<f64> = sums.iter().filter_map(|s| s.avg_steps_success).collect();
        let eff: Vec<f64> = sums.iter().filter_map(|s| s.path_efficiency).collect();
        let sum = |f: fn(&EvalSummaryLite) -> u64| sums.iter().map(f).sum::<u64>();
        let (success, episodes) = (sum(|s| s.success), sum(|s| s.episodes));
        let (rm, rsd) = mean_sd(&rates);
        let (am, asd) = mean_sd(&avg);
        let (em, esd) = mean_sd(&eff);
        rows.push(Row {
            label: Experiment::eval_label(e),
            scene: exp.eval_scene(e).unwrap_or_default(),
            sonar: e.sonar.name(),
            models: sums.len(),
            episodes_per_model: sums[0].episodes,
            success,
            collision: sum(|s| s.collision),
            out_of_bounds: sum(|s| s.out_of_bounds),
            time_limit: sum(|s| s.time_limit),
            return_limit: sum(|s| s.return_limit),
            time_limit_failure: sum(|s| s.time_limit_failure),
            episodes,
            ci95: wilson95(success, episodes),
            success_rate_mean: rm,
            success_rate_sd: rsd,
            avg_steps_mean: am,
            avg_steps_sd: asd,
            path_efficiency_mean: em,
            path_efficiency_sd: esd,
            models_without_success: sums.iter().filter(|s| s.success == 0).count(),
        });
    }

    // Training runs: wall time and steps-to-threshold.
    let mut train_rows = Vec::new();
    let mut thresholds = Vec::new();
    for r in &exp.spec.runs {
        let mine: Vec<&(&Step, Option<Marker>)> = markers
            .iter()
            .filter(|(s, _)| {
                matches!(&s.kind, StepKind::Train { run, .. } if run == &r.name)
                    && s.id.starts_with(&format!("{}/", exp.name))
            })
            .collect();
        let walls: Vec<f64> = mine
            .iter()
            .filter_map(|(_, m)| m.as_ref()?.result.get("wall_s")?.as_f64())
            .collect();
        let budget = exp.steps_of(r, opts.smoke).unwrap_or(0);
        train_rows.push(serde_json::json!({
            "run": r.name, "algo": r.algo, "scene": exp.scene_of(r), "seeds": exp.seeds_of(r, opts.smoke),
            "steps": budget, "init": r.init, "wall_s_per_seed": walls,
            "dirs": mine.iter().map(|(s, _)| s.dir.clone()).collect::<Vec<_>>(),
        }));
        for &th in &exp.spec.report.thresholds {
            let mut per_seed: Vec<(u64, Option<u64>)> = Vec::new();
            for (s, m) in &mine {
                if let StepKind::Train { seed, .. } = &s.kind {
                    // A run that has not finished (or failed) has no log to read yet.
                    let reached = match m {
                        Some(m) if m.status == "done" => steps_to_threshold(&s.dir, th)?,
                        _ => None,
                    };
                    per_seed.push((*seed, reached));
                }
            }
            let reached: Vec<f64> = per_seed
                .iter()
                .filter_map(|(_, x)| x.map(|v| v as f64))
                .collect();
            thresholds.push(ThresholdRow {
                run: r.name.clone(),
                threshold: th,
                per_seed,
                mean_of_reached: mean_sd(&reached).0,
                budget,
            });
        }
    }
    let plots: Vec<serde_json::Value> = markers
        .iter()
        .filter(|(s, _)| {
            matches!(
                s.kind,
                StepKind::Plot { .. } | StepKind::Path { .. } | StepKind::Curve { .. }
            )
        })
        .filter_map(|(_, m)| m.as_ref().map(|m| m.result["files"].clone()))
        .collect();
    // (name, table) of every robustness curve drawn.
    let mut curves: Vec<(String, String)> = Vec::new();
    for (st, m) in &markers {
        if let (StepKind::Curve { name, .. }, Some(m)) = (&st.kind, m) {
            if m.status == "done" {
                let p = st.dir.join("curve.md");
                curves.push((
                    name.clone(),
                    std::fs::read_to_string(&p).map_err(|e| io(&p, e))?,
                ));
            }
        }
    }
    let machine = serde_json::json!({
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "loadavg_start": load_start, "loadavg_end": loadavg(),
    });
    let doc = serde_json::json!({
        "experiment": exp.name, "description": exp.spec.description, "file": exp.file,
        "smoke": opts.smoke && exp.budget.is_none(), "budget": exp.budget, "wall_s_this_invocation": summary.wall_s, "machine": machine,
        "steps": markers.iter().map(|(s, m)| serde_json::json!({
            "id": s.id, "dir": s.dir, "hash": s.hash,
            "status": m.as_ref().map(|m| m.status.clone()),
            "this_invocation": summary.steps.iter().find(|o| o.id == s.id).map(|o| o.status),
            "wall_s": m.as_ref().map(|m| m.wall_s),
        })).collect::<Vec<_>>(),
        "training": train_rows, "table": rows, "steps_to_threshold": thresholds, "plots": plots,
    });
    run::write_json(&out.join("experiment.json"), &doc)?;

    let md = Markdown {
        exp,
        opts,
        rows: &rows,
        train_rows: &train_rows,
        thresholds: &thresholds,
        plots: &plots,
        curves: &curves,
        machine: &machine,
    };
    let p = out.join("table.md");
    std::fs::write(&p, md.to_string()).map_err(|e| io(&p, e))
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// The "time limit" cell, with the ends of the paper's alternative readings when there are any.
fn other_ends(r: &Row) -> String {
    let mut s = r.time_limit.to_string();
    if r.time_limit_failure > 0 {
        s += &format!(" (+ {} as failure)", r.time_limit_failure);
    }
    if r.return_limit > 0 {
        s += &format!(", return limit {}", r.return_limit);
    }
    s
}

#[derive(Debug, Clone, Deserialize)]
struct EvalSummaryLite {
    episodes: u64,
    success: u64,
    collision: u64,
    out_of_bounds: u64,
    time_limit: u64,
    #[serde(default)]
    return_limit: u64,
    #[serde(default)]
    time_limit_failure: u64,
    success_rate: f64,
    avg_steps_success: Option<f64>,
    path_efficiency: Option<f64>,
}

/// table.md: the evaluation tables by scene and sonar, steps to thresholds, the training
/// runs and the figures.
struct Markdown<'a> {
    exp: &'a Experiment,
    opts: &'a Options,
    rows: &'a [Row],
    train_rows: &'a [serde_json::Value],
    thresholds: &'a [ThresholdRow],
    plots: &'a [serde_json::Value],
    curves: &'a [(String, String)],
    machine: &'a serde_json::Value,
}

impl fmt::Display for Markdown<'_> {
    fn fmt(&self, s: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Markdown {
            exp,
            opts,
            rows,
            train_rows,
            thresholds,
            plots,
            curves,
            machine,
        } = *self;
        // How the budget reads in the title and in the command line.
        let (title, flags) = match &exp.budget {
            Some(b) => {
                let mut flags = String::new();
                let mut parts = Vec::new();
                if let Some(seeds) = &b.seeds {
                    let v: Vec<String> = seeds.iter().map(u64::to_string).collect();
                    flags += &format!(" --seeds {}", v.join(","));
                    parts.push(format!("seeds {}", v.join(", ")));
                }
                if let Some(n) = b.steps {
                    flags += &format!(" --steps {n}");
                    parts.push(format!("{n} steps"));
                }
                if let Some(n) = b.eval_episodes {
                    flags += &format!(" --eval-episodes {n}");
                    parts.push(format!("{n} episodes per evaluation"));
                }
                (format!(" (reduced budget: {})", parts.join(", ")), flags)
            }
            None if opts.smoke => (" (smoke budget)".to_string(), " --smoke".to_string()),
            None => (String::new(), String::new()),
        };
        writeln!(s, "# {}{title}\n", exp.name)?;
        if !exp.spec.description.is_empty() {
            writeln!(s, "{}\n", exp.spec.description.trim())?;
        }
        writeln!(
        s,
        "Generated by `auv experiment {}{}` from `{}`. Machine: {} cores, load average {} at the start, {} at the end.\n",
        exp.name,
        flags,
        exp.file.display(),
        machine["cores"],
        machine["loadavg_start"].as_str().unwrap_or("?"),
        machine["loadavg_end"].as_str().unwrap_or("?"),
    )?;
        let mut groups: Vec<(String, String)> = Vec::new();
        let refs = exp
            .spec
            .references
            .iter()
            .map(|r| (r.scene.clone(), r.sonar.name().to_string()));
        for g in rows
            .iter()
            .map(|r| (r.scene.clone(), r.sonar.clone()))
            .chain(refs)
        {
            if !groups.contains(&g) {
                groups.push(g);
            }
        }
        for (scene, sonar) in &groups {
            if sonar.contains(' ') {
                writeln!(s, "## Evaluation: {scene}, sonar {sonar}\n")?;
            } else {
                writeln!(s, "## Evaluation: {scene}, {sonar} sonar\n")?;
            }
            writeln!(
            s,
            "Success, fail and the outcome split are pooled over the models (one per training seed); \
             the CI is the Wilson 95 % interval of the pooled rate; ± is the standard deviation over models.\n"
        )?;
            writeln!(s, "| policy | models × episodes | success | fail | average steps (success) | success rate | 95 % CI | collision | out of bounds | time limit | path efficiency |")?;
            writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|")?;
            for r in rows
                .iter()
                .filter(|r| &r.scene == scene && &r.sonar == sonar)
            {
                writeln!(
                    s,
                    "| {} | {} × {} | {} | {} | {}{} | {} % | {:.2}–{:.2} % | {} | {} | {} | {} |",
                    r.label,
                    r.models,
                    r.episodes_per_model,
                    r.success,
                    r.episodes - r.success,
                    fmt_pm(r.avg_steps_mean, r.avg_steps_sd, 1, 1.0),
                    if r.models_without_success > 0 && r.models > 1 {
                        format!(
                            " ({} of {} models had no success)",
                            r.models_without_success, r.models
                        )
                    } else {
                        String::new()
                    },
                    fmt_pm(r.success_rate_mean, r.success_rate_sd, 2, 100.0),
                    100.0 * r.ci95[0],
                    100.0 * r.ci95[1],
                    r.collision,
                    r.out_of_bounds,
                    other_ends(r),
                    fmt_pm(r.path_efficiency_mean, r.path_efficiency_sd, 3, 1.0),
                )?;
            }
            for r in exp
                .spec
                .references
                .iter()
                .filter(|r| &r.scene == scene && &r.sonar.name() == sonar)
            {
                writeln!(
                    s,
                    "| {} ({}) | {} | – | – | {} | {:.2} % | – | – | – | – | – |",
                    r.name,
                    r.source,
                    r.episodes
                        .map(|n| format!("{n} episodes"))
                        .unwrap_or_else(|| "–".into()),
                    fmt_opt(r.avg_steps, 2),
                    100.0 * r.success_rate
                )?;
            }
            writeln!(s)?;
        }
        for (name, table) in curves {
            writeln!(
                s,
                "## Curve: {name}\n\nPooled over the models of each row; Wilson 95 % intervals.\n\n{table}"
            )?;
        }
        if !thresholds.is_empty() {
            writeln!(
                s,
                "## Steps to a training success rate (over the last 100 training episodes)\n"
            )?;
            writeln!(
                s,
                "| run | threshold | per seed | mean of the seeds that reached it | budget |"
            )?;
            writeln!(s, "|---|---|---|---|---|")?;
            for t in thresholds {
                let per: Vec<String> = t
                    .per_seed
                    .iter()
                    .map(|(seed, x)| {
                        format!(
                            "s{seed}: {}",
                            x.map(|v| v.to_string())
                                .unwrap_or_else(|| "not reached".into())
                        )
                    })
                    .collect();
                let reached = t.per_seed.iter().filter(|(_, x)| x.is_some()).count();
                writeln!(
                    s,
                    "| {} | {:.0} % | {} | {} ({reached} of {}) | {} |",
                    t.run,
                    100.0 * t.threshold,
                    per.join(", "),
                    fmt_opt(t.mean_of_reached, 0),
                    t.per_seed.len(),
                    t.budget
                )?;
            }
            writeln!(s)?;
        }
        if !train_rows.is_empty() {
            writeln!(s, "## Training runs\n")?;
            writeln!(
                s,
                "| run | algo | scene | seeds | steps | init | wall time per seed (s) |"
            )?;
            writeln!(s, "|---|---|---|---|---|---|---|")?;
            for t in train_rows {
                let walls: Vec<String> = t["wall_s_per_seed"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .filter_map(|v| v.as_f64())
                            .map(|v| format!("{v:.1}"))
                            .collect()
                    })
                    .unwrap_or_default();
                let init = match &t["init"] {
                    serde_json::Value::Null => "–".to_string(),
                    v => {
                        let run = v["run"].as_str().map(|r| match v["experiment"].as_str() {
                            Some(e) => format!("{e}/{r}"),
                            None => r.to_string(),
                        });
                        run.or_else(|| v["checkpoint"].as_str().map(str::to_string))
                            .unwrap_or_default()
                    }
                };
                let seeds: Vec<String> = t["seeds"]
                    .as_array()
                    .map(|a| a.iter().map(|v| v.to_string()).collect())
                    .unwrap_or_default();
                writeln!(
                    s,
                    "| {} | {} | {} | {} | {} | {} | {} |",
                    t["run"].as_str().unwrap_or(""),
                    t["algo"].as_str().unwrap_or(""),
                    t["scene"].as_str().unwrap_or(""),
                    seeds.join(", "),
                    t["steps"],
                    init,
                    walls.join(", ")
                )?;
            }
            writeln!(s)?;
        }
        let files: Vec<String> = plots
            .iter()
            .filter_map(|v| v.as_array())
            .flatten()
            .filter_map(|f| f.as_str())
            .filter(|f| f.ends_with(".png"))
            .map(|f| {
                let rel = Path::new(f)
                    .strip_prefix(opts.out.join(&exp.name))
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|_| f.to_string());
                format!("- [{rel}]({rel})")
            })
            .collect();
        if !files.is_empty() {
            writeln!(s, "## Figures\n\n{}\n", files.join("\n"))?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StepOutcome {
    pub id: String,
    pub status: StepStatus,
    pub hash: String,
    pub wall_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub experiment: String,
    pub file: PathBuf,
    pub out: PathBuf,
    pub smoke: bool,
    pub steps: Vec<StepOutcome>,
    pub wall_s: f64,
}
