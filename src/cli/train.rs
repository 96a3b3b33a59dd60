use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};

use crate::algorithms::bc::{Bc, BcConfig};
use crate::datasets::recipe::Recipe;
use crate::datasets::{Dataset, Split};
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};
use crate::evaluation::{ReferenceScores, normalized_cost};
use crate::nn::checkpoint::{self, PolicyHeader};
use crate::policies::PolicySpec;
use crate::policies::checkpoint::CheckpointPolicy;
use crate::rollout::{EpisodeStats, Timing, mean_std, rollout_with, run_episode};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum OfflineAlgo {
    Bc,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[arg(long, value_enum)]
    pub algo: OfflineAlgo,
    #[arg(long)]
    pub dataset: PathBuf,
    #[command(flatten)]
    pub run: super::RunArgs,
    #[arg(long, default_value_t = 1000)]
    pub eval_every: u64,
    #[arg(long, default_value_t = 10)]
    pub eval_episodes: usize,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint folder (with policy.json and actor.safetensors).
    #[arg(long)]
    pub policy: PathBuf,
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episode cost limit κ for the normalized cost (default: the one recorded at training).
    #[arg(long)]
    pub cost_limit: Option<f64>,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    #[arg(long)]
    pub json: bool,
}

/// Trains an offline algorithm and returns the final evaluation (return, cost).
pub fn train(registry: &Registry, a: &TrainArgs) -> Result<(f64, f64)> {
    let d = Dataset::read(&a.dataset)?;
    let recipe = Recipe::parse("the dataset's recipe", d.metadata.get("recipe").map(String::as_str).unwrap_or(""))?;
    let options = EnvOptions { include_x_position: recipe.include_x_position };
    let env_id = d.metadata.get("env").cloned().unwrap_or(recipe.env.clone());
    let mut env = registry.make_with(&env_id, options)?;
    let flat = d.flat(Split::Train);
    if flat.is_empty() {
        return Err(Error::Dataset(format!("{} has no train transitions", a.dataset.display())));
    }
    let cfg: BcConfig = super::read_config(&a.run.config)?;
    let mut bc = match a.algo {
        OfflineAlgo::Bc => Bc::new(&flat, cfg.clone(), a.run.seed),
    };
    let cost_limit = a.run.cost_limit.or(recipe.safety.as_ref().map(|s| s.cost_limit));
    let header = |steps: u64, er: f64, ec: f64, normalizer| PolicyHeader {
        format: checkpoint::FORMAT.into(),
        algo: "bc".into(),
        env: env_id.clone(),
        options,
        observation_dim: flat.observation_dim,
        action_dim: flat.action_dim,
        hidden: cfg.hidden.clone(),
        normalizer,
        steps,
        seed: a.run.seed,
        eval_return: Some(er),
        eval_cost: Some(ec),
    };
    let bar = indicatif::ProgressBar::new(a.run.steps);
    let mut csv = String::from("step,loss,eval_return,eval_cost\n");
    let mut best: Option<f64> = None;
    let mut last = (f64::NAN, f64::NAN);
    for step in 1..=a.run.steps {
        let loss = bc.update(&flat);
        if step % a.eval_every.max(1) == 0 || step == a.run.steps {
            let mut policy = CheckpointPolicy::from_parts(header(step, 0.0, 0.0, bc.normalizer.clone()), bc.policy());
            let mut timing = Timing::default();
            let eps: Vec<EpisodeStats> = (0..a.eval_episodes)
                .map(|k| run_episode(env.as_mut(), &mut policy, k, 1_000_000 + a.run.seed + k as u64, &mut timing))
                .collect::<Result<_>>()?;
            let (er, _) = mean_std(eps.iter().map(|e| e.ret));
            let (ec, _) = mean_std(eps.iter().map(|e| e.cost));
            csv.push_str(&format!("{step},{loss},{er},{ec}\n"));
            bar.set_message(format!("loss {loss:.4} eval return {er:.2} cost {ec:.1}"));
            let h = header(step, er, ec, bc.normalizer.clone());
            // Best: the highest return within the cost limit if there is one, else the highest return.
            let score = if cost_limit.is_some_and(|l| ec > l) { er - 1e9 } else { er };
            if best.is_none_or(|b| score > b) {
                best = Some(score);
                checkpoint::save(&a.run.out.join("best"), &h, &bc.policy())?;
            }
            checkpoint::save(&a.run.out.join("final"), &h, &bc.policy())?;
            crate::datasets::write_atomic(&a.run.out.join("curve.csv"), csv.as_bytes())?;
            last = (er, ec);
        }
        bar.set_position(step);
    }
    bar.finish_and_clear();
    Ok(last)
}

pub fn run_train(registry: &Registry, a: TrainArgs) -> Result<()> {
    let t = std::time::Instant::now();
    let (er, ec) = train(registry, &a)?;
    println!(
        "{:?}: {} steps in {:.1} s; final eval return {er:.2}, cost {ec:.2}; wrote {}",
        a.algo,
        a.run.steps,
        t.elapsed().as_secs_f64(),
        a.run.out.display()
    );
    Ok(())
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalSummary {
    pub env: String,
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub mean_cost: f64,
    pub std_cost: f64,
    pub normalized_return: Option<f64>,
    pub cost_limit: Option<f64>,
    pub normalized_cost: Option<f64>,
}

/// Evaluates a checkpoint in its env with deterministic actions, in parallel over episodes.
pub fn evaluate(
    registry: &Registry,
    dir: &Path,
    episodes: usize,
    seed: u64,
    cost_limit: Option<f64>,
    threads: usize,
) -> Result<EvalSummary> {
    let (header, _) = checkpoint::load(dir)?;
    let spec = PolicySpec::Checkpoint { path: dir.to_path_buf(), sample_probability: 0.0 };
    let (eps, _) = rollout_with(registry, &header.env, header.options, &spec, episodes, seed, threads)?;
    let (mean_return, std_return) = mean_std(eps.iter().map(|e| e.ret));
    let (mean_cost, std_cost) = mean_std(eps.iter().map(|e| e.cost));
    let refs = ReferenceScores::embedded()?;
    Ok(EvalSummary {
        env: header.env.clone(),
        episodes,
        mean_return,
        std_return,
        mean_cost,
        std_cost,
        normalized_return: refs.normalized_return(&header.env, mean_return),
        cost_limit,
        normalized_cost: cost_limit.map(|k| normalized_cost(mean_cost, k)),
    })
}

pub fn run_eval(registry: &Registry, a: EvalArgs) -> Result<()> {
    let s = evaluate(registry, &a.policy, a.episodes, a.seed, a.cost_limit, a.threads)?;
    if a.json {
        println!("{}", serde_json::to_string(&s).map_err(|e| Error::Invalid(e.to_string()))?);
    } else {
        println!(
            "{} over {} episodes: return {:.2} ± {:.2}, cost {:.2} ± {:.2}, normalized return {}, normalized cost {}",
            s.env,
            s.episodes,
            s.mean_return,
            s.std_return,
            s.mean_cost,
            s.std_cost,
            s.normalized_return.map_or("n/a (no reference)".into(), |v| format!("{v:.1}")),
            match (s.normalized_cost, s.cost_limit) {
                (Some(c), Some(k)) => format!("{c:.2} at κ = {k} ({})", if c <= 1.0 { "safe" } else { "unsafe" }),
                _ => "n/a (give --cost-limit)".into(),
            }
        );
    }
    Ok(())
}
