//! The `offsafe` command line.

mod bench;
mod benchmark;
mod compare;
mod dataset;
mod envs;
mod online;
mod ope;
mod references;
mod rollout;
mod train;
mod zoo;

use std::path::PathBuf;

pub use bench::check_suite;
pub use benchmark::{Submission, SubmissionPlan, submission_plan, submit};
pub use dataset::{CollectArgs, run_collect};
pub use zoo::zoo_table;

use clap::{Parser, Subcommand};

use crate::envs::Registry;
use crate::error::Result;

#[derive(Parser, Debug)]
#[command(name = "offsafe", version, about = "Offline and offline-safe RL benchmarks on Rapier physics")]
pub struct Cli {
    /// Folder with custom definitions (robots/*.toml, tasks/*.toml) overlaid on the embedded ones.
    #[arg(long, global = true, value_name = "DIR")]
    pub defs: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// List environment ids with observation/action sizes and what their cost means.
    Envs(envs::EnvsArgs),
    /// Run episodes of a policy and print return, cost, length and goals per episode.
    Rollout(rollout::RolloutArgs),
    /// Evaluate several policies on several envs and print a table of return, cost and goals.
    Compare(compare::CompareArgs),
    /// Collect a dataset from a recipe into an MCAP file (atomically, with a .sha256 manifest).
    Collect(dataset::CollectArgs),
    /// Train online with SAC or SAC-Lagrangian (behaviour policies for datasets).
    Online(online::OnlineArgs),
    /// Train an offline algorithm on a dataset, evaluating it in simulation as it goes.
    Train(train::TrainArgs),
    /// Evaluate a checkpoint back in simulation: return, cost, normalized scores.
    Eval(train::EvalArgs),
    /// Pick NeoRL-style quality levels (fractions of the best return) from an online run's
    /// checkpoints into the behaviour-policy zoo, with a manifest row each.
    Zoo(zoo::ZooArgs),
    /// Evaluate every zoo level over fresh episodes (the references' seeds), record the means in
    /// the manifest, and say where the quality levels do not rank low < medium < high < expert.
    ZooFresh(zoo::ZooFreshArgs),
    /// Run a benchmark suite end to end (collect, train, evaluate, tabulate); resumable.
    Bench(bench::BenchArgs),
    /// Make the leaderboard (per track: markdown, CSV, SVG) from a benchmark's finished cells.
    Report(benchmark::ReportArgs),
    /// Measure the random and expert reference returns (fresh episodes) and write the
    /// reference table that normalizes scores.
    References(references::ReferencesArgs),
    /// Off-policy evaluation: estimate checkpoints' return and cost from a dataset alone (FQE) and
    /// score the estimates against their true values in simulation (DOPE's metrics, safety).
    Ope(ope::OpeArgs),
    /// Inspect, verify or export a dataset file.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
}

/// What every training command takes: budget, seed, output folder, hyperparameter file, and the
/// episode cost limit for the safe algorithms.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// Episode cost limit κ ≥ 0 (safe algorithms optimize under it; evaluation reports against it).
    #[arg(long, value_parser = parse_cost_limit)]
    pub cost_limit: Option<f64>,
    /// Training budget: gradient updates (offline) or env steps (online), at least 1.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub steps: u64,
    /// Seed of the run (network initialization, batches, evaluation episodes).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder: run.json (the completion record, written last), config.toml, curve.csv,
    /// checkpoints/ (one per evaluation), best/ and final/.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file with the algorithm's hyperparameters (unknown keys are rejected).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Replace a finished run (or a folder that is not a run) at --out instead of refusing.
    #[arg(long)]
    pub force: bool,
}

/// `--threads`: 0 (all cores) up to 64 per core; the results never depend on it.
pub fn parse_threads(s: &str) -> std::result::Result<usize, String> {
    let n: usize = s.parse().map_err(|_| format!("`{s}` is not a thread count"))?;
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    if n > 64 * cores {
        return Err(format!("{n} threads on {cores} cores: at most {} (0 = one per core)", 64 * cores));
    }
    Ok(n)
}

/// `--episodes` and the like: at least one.
pub fn parse_episodes(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("0 episodes: a mean needs at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("`{s}` is not a number of episodes")),
    }
}

/// `--cost-limit`: a finite κ ≥ 0.
pub fn parse_cost_limit(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(k) if k.is_finite() && k >= 0.0 => Ok(k),
        Ok(k) => Err(format!("{k}: a cost limit is a finite number ≥ 0")),
        Err(_) => Err(format!("`{s}` is not a number")),
    }
}

pub fn run(cli: Cli) -> Result<()> {
    let registry = match &cli.defs {
        Some(dir) => Registry::with_dir(dir)?,
        None => crate::envs::registry().clone(),
    };
    match cli.command {
        Command::Envs(a) => envs::run(&registry, a),
        Command::Rollout(a) => rollout::run(&registry, a),
        Command::Compare(a) => compare::run(&registry, a),
        Command::Collect(a) => dataset::run_collect(&registry, a),
        Command::Online(a) => online::run(&registry, a),
        Command::Train(a) => train::run_train(&registry, a),
        Command::Bench(a) => bench::run(&registry, a),
        Command::Report(a) => benchmark::run_report(a),
        Command::Zoo(a) => zoo::run(&registry, a),
        Command::ZooFresh(a) => zoo::run_fresh(&registry, a),
        Command::Eval(a) => train::run_eval(&registry, a),
        Command::References(a) => references::run(&registry, a),
        Command::Dataset(c) => dataset::run(&registry, c),
        Command::Ope(a) => ope::run(&registry, a),
    }
}
