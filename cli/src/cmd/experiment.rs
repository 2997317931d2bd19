//! `auv experiment NAME|PATH [--smoke] [--out DIR] [--dry-run]` and `auv experiment list`:
//! one command per experiment file of `experiments/`.

use anyhow::Result;
use auv_agents::experiment::{self, Experiment, Options, StepStatus};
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
    #[arg(long)]
    pub smoke: bool,
    /// Output root; the experiment writes to OUT/NAME (default runs/experiments, or
    /// runs/experiments-smoke with --smoke).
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
    let exp = Experiment::load(&file)?;
    let out = a.out.unwrap_or_else(|| {
        // Keep smoke outputs apart so they never satisfy (or clobber) a full run's steps.
        PathBuf::from(if a.smoke {
            "runs/experiments-smoke"
        } else {
            "runs/experiments"
        })
    });
    let opts = Options {
        out,
        smoke: a.smoke,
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
