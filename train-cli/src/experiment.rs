//! `auv experiment NAME|PATH [--smoke | --seeds S --steps N --eval-episodes E] [--out DIR]
//! [--dry-run]` and `auv experiment list`: one command per experiment file of `experiments/`.

use anyhow::Result;
use auv_agents::experiment::{self, Experiment, Options, SmokeSpec, StepStatus};
use auv_train_args::{ExperimentArgs, ExperimentCommand};
use std::path::PathBuf;

pub fn run(a: ExperimentArgs) -> Result<()> {
    let dir = experiment::default_dir();
    if let Some(ExperimentCommand::List) = a.command {
        for (name, description) in experiment::list(&dir)? {
            println!("{name:<22} {}", description.lines().next().unwrap_or(""));
        }
        return Ok(());
    }
    let name = a.name.unwrap_or_default();
    let file = experiment::find(&name, &dir)?;
    let mut exp = Experiment::load(&file)?;
    let reduced = a.seeds.is_some() || a.steps.is_some() || a.eval_episodes.is_some();
    let mut tag = String::new();
    if reduced {
        let b = SmokeSpec {
            steps: a.steps,
            seeds: a.seeds.clone(),
            eval_episodes: a.eval_episodes,
            set: Default::default(),
        };
        let seeds = a.seeds.as_ref().map(|s| {
            let v: Vec<String> = s.iter().map(u64::to_string).collect();
            v.join("-")
        });
        tag = [
            seeds.map(|s| format!("seeds{s}")),
            a.steps.map(|n| format!("steps{n}")),
            a.eval_episodes.map(|n| format!("eval{n}")),
        ]
        .into_iter()
        .flatten()
        .collect::<Vec<_>>()
        .join("_");
        exp = exp.with_budget(b)?;
    }
    let out = a.out.unwrap_or_else(|| {
        // Keep smoke and reduced outputs apart so they never satisfy (or clobber) a full
        // run's steps.
        if a.smoke {
            PathBuf::from("runs/experiments-smoke")
        } else if reduced {
            PathBuf::from("runs/experiments-budget").join(&tag)
        } else {
            PathBuf::from("runs/experiments")
        }
    });
    let opts = Options {
        out,
        smoke: a.smoke || reduced,
        dry_run: a.dry_run,
        progress: !a.quiet,
    };
    let s = experiment::run(&exp, &opts)?;
    let count = |st: StepStatus| s.steps.iter().filter(|o| o.status == st).count();
    if a.dry_run {
        println!(
            "{}: {} steps, {} to run or resume, {} up to date",
            s.experiment,
            s.steps.len(),
            count(StepStatus::Pending),
            count(StepStatus::Skipped)
        );
    } else {
        println!(
            "{}: {} steps in {:.1} s ({} ran, {} resumed, {} skipped); {} and {}",
            s.experiment,
            s.steps.len(),
            s.wall_s,
            count(StepStatus::Ran),
            count(StepStatus::Resumed),
            count(StepStatus::Skipped),
            s.out.join("table.md").display(),
            s.out.join("experiment.json").display()
        );
    }
    Ok(())
}
