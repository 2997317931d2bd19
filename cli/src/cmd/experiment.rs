//! `auv experiment NAME|PATH [--smoke | --seeds S --steps N --eval-episodes E] [--out DIR]
//! [--dry-run]` and `auv experiment list`: one command per experiment file of `experiments/`.

use anyhow::Result;
use auv_agents::experiment::{self, Experiment, Options, SmokeSpec, StepStatus};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub command: Option<ExperimentCommand>,
    /// Experiment name (a file `experiments/NAME.toml`) or a path to an experiment file.
    #[arg(required = true)]
    pub name: Option<String>,
    /// The tiny budget of the file's [smoke] section (what CI runs).
    #[arg(long, conflicts_with_all = ["seeds", "steps", "eval_episodes"])]
    pub smoke: bool,
    /// A reduced budget: these training seeds instead of the file's (e.g. 0 or 0,1).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// A reduced budget: training steps per run instead of the file's.
    #[arg(long)]
    pub steps: Option<u64>,
    /// A reduced budget: episodes per evaluation instead of the file's.
    #[arg(long)]
    pub eval_episodes: Option<u64>,
    /// Output root; the experiment writes to OUT/NAME (default runs/experiments,
    /// runs/experiments-smoke with --smoke, runs/experiments-budget/<budget> with a reduced
    /// budget).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the steps and whether each would run, resume or be skipped; run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Subcommand)]
pub enum ExperimentCommand {
    /// The experiment files shipped in experiments/.
    List,
}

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
