//! `auv plot RUN_DIR... --out DIR` and `auv plot path ...`: clap arguments and entry point.

use crate::error::{PlotError, Result};
use crate::PathSource;
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// `auv plot RUN_DIR... --out DIR` or `auv plot path ...`.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct PlotArgs {
    #[command(subcommand)]
    pub command: Option<PlotCommand>,
    /// Run directories to overlay (each holds episodes.jsonl).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    #[arg(long, default_value = "plots")]
    pub out: PathBuf,
}

#[derive(Debug, Clone, Subcommand)]
pub enum PlotCommand {
    /// 3D path diagram of one episode with the obstacles' tracks.
    Path(PlotPathArgs),
}

#[derive(Debug, Clone, Args)]
pub struct PlotPathArgs {
    /// Policy from a checkpoint (or run directory)...
    #[arg(long, conflicts_with_all = ["policy", "record"])]
    pub checkpoint: Option<PathBuf>,
    /// ...or a scripted policy (greedy, cpm-greedy, random, shield-greedy, cpm-lookahead or
    /// oracle)...
    #[arg(long, conflicts_with = "record")]
    pub policy: Option<String>,
    /// ...or an episode recorded as JSON (`EpisodeRecord`).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Scene (default: the checkpoint's; required with --policy or --record).
    #[arg(long)]
    pub scene: Option<String>,
    /// Base seed and episode index: the episode seed is `episode_seed(seed, episode)`.
    #[arg(long, default_value_t = 1_000_003)]
    pub seed: u64,
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    #[arg(long)]
    pub stochastic: bool,
    #[arg(long, default_value = "plots")]
    pub out: PathBuf,
    /// File stem of the figure.
    #[arg(long, default_value = "path")]
    pub name: String,
}

/// Draws the figures and prints each file written, one a line.
pub fn plot(args: &PlotArgs) -> Result<Vec<PathBuf>> {
    let files = match &args.command {
        Some(PlotCommand::Path(p)) => plot_path(p)?,
        None => crate::plot_runs(&args.runs, &args.out)?,
    };
    for f in &files {
        println!("{}", f.display());
    }
    Ok(files)
}

fn plot_path(a: &PlotPathArgs) -> Result<Vec<PathBuf>> {
    let source = match (&a.checkpoint, &a.policy, &a.record) {
        (Some(ck), _, _) => PathSource::Checkpoint(ck),
        (_, Some(p), _) => PathSource::Policy(p),
        (_, _, Some(r)) => PathSource::Record(r),
        _ => {
            return Err(PlotError::Other(
                "give --checkpoint, --policy or --record".into(),
            ))
        }
    };
    crate::plot_episode_path(&crate::PathFigure {
        source,
        scene: a.scene.as_deref(),
        seed: a.seed,
        episode: a.episode,
        stochastic: a.stochastic,
        out: &a.out,
        name: &a.name,
    })
}
