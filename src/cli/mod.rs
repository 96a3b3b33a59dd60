//! The `offsafe` command line.

mod compare;
mod dataset;
mod envs;
mod online;
mod rollout;

use std::path::PathBuf;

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
    /// Inspect, verify or export a dataset file.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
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
        Command::Dataset(c) => dataset::run(&registry, c),
    }
}
