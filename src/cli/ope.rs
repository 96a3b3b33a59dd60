//! `offsafe ope`: off-policy evaluation of a pool of checkpoints on one dataset (FQE for return
//! and cost), scored against each policy's true value from simulation.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::datasets::{Dataset, Split, read_flat};
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};
use crate::evaluation::leaderboard::CellScore;
use crate::evaluation::ope::{
    FqeConfig, FqeEstimate, IsEstimate, OPE_SEED, RankingMetrics, SafetyMetrics, TrueValue, WeightedEpisode, fqe,
    importance_sampling, ranking_metrics, safety_metrics, true_value,
};
use crate::output::{self, Overwrite};
use crate::policies::PolicySpec;
use crate::policies::checkpoint::CheckpointPolicy;

#[derive(clap::Args, Debug, Clone)]
pub struct OpeArgs {
    /// Checkpoint folders to judge (policy.json + actor.safetensors), e.g. a benchmark's
    /// `cells/*/run/final`; at least two, all for the dataset's env.
    #[arg(long, num_args = 1.., required = true)]
    pub policies: Vec<PathBuf>,
    /// The dataset FQE learns from (its train split).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Ground-truth episodes per policy in simulation (seeds --seed, --seed + 1, …).
    #[arg(long, default_value_t = 100, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// First ground-truth episode seed (the default is disjoint from every other range).
    #[arg(long, default_value_t = OPE_SEED)]
    pub seed: u64,
    /// Cost limits κ for the safety metrics (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = [20.0, 40.0, 80.0], value_parser = super::parse_cost_limit)]
    pub cost_limits: Vec<f64>,
    /// TOML file with FQE's hyperparameters (hidden, lr, gamma, tau, batch_size, updates,
    /// normalize_observations; unknown keys are rejected).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// FQE's gradient updates per policy, instead of the config's.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub updates: Option<u64>,
    /// Seed of FQE's networks and minibatches.
    #[arg(long, default_value_t = 0)]
    pub fqe_seed: u64,
    /// Worker threads (0 = all cores; the results do not depend on it).
    #[arg(long, default_value_t = 0, value_parser = super::parse_threads)]
    pub threads: usize,
    /// Write `ope.md` (the tables printed) and `ope.json` (every number) into this folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace `ope.md` and `ope.json` in --out.
    #[arg(long)]
    pub force: bool,
}

#[derive(Serialize)]
struct PolicyRow {
    policy: String,
    label: String,
    estimate: FqeEstimate,
    truth: TrueValue,
    /// Where the dataset records the behaviour's log-densities: WIS and PDWIS of the policy's
    /// stochastic form, and that form's true value.
    importance_sampling: Option<SampledRow>,
}

#[derive(Serialize)]
struct SampledRow {
    estimate: IsEstimate,
    truth: TrueValue,
}

/// WIS's and PDWIS's metrics against the stochastic forms' true values.
#[derive(Serialize)]
struct IsMetrics {
    wis_return: RankingMetrics,
    wis_cost: RankingMetrics,
    pdwis_return: RankingMetrics,
    pdwis_cost: RankingMetrics,
}

#[derive(Serialize)]
struct OpeReport {
    format: &'static str,
    dataset: String,
    dataset_sha256: String,
    env: String,
    fqe: FqeConfig,
    fqe_seed: u64,
    policies: Vec<PolicyRow>,
    /// FQE's discounted return against the true discounted return.
    return_metrics: RankingMetrics,
    /// FQE's discounted cost against the true discounted cost.
    cost_metrics: RankingMetrics,
    safety: Vec<SafetyMetrics>,
    episode_len: usize,
    /// Train episodes the importance weights are over (0 when the dataset records no
    /// behaviour log-densities).
    weighted_episodes: usize,
    importance_sampling: Option<IsMetrics>,
}

/// The train episodes' rows for importance sampling, if the dataset records the behaviour's
/// log-density of every action of every train episode.
fn behaviour_episodes(path: &Path) -> Result<Option<Vec<crate::datasets::Episode>>> {
    let d = Dataset::read(path)?;
    let train: Vec<_> = d.episodes.into_iter().filter(|e| e.split == Split::Train).collect();
    let recorded = train.iter().filter(|e| !e.behaviour_log_probs.is_empty()).count();
    match recorded {
        0 => Ok(None),
        n if n == train.len() => Ok(Some(train)),
        n => Err(Error::Dataset(format!(
            "{}: {n} of {} train episodes record the behaviour's log-densities; importance sampling needs all",
            path.display(),
            train.len()
        ))),
    }
}

/// The policy's WIS/PDWIS estimates over `episodes`, weighting each action by its stochastic
/// form's density against the recorded behaviour density.
fn weigh(
    policy: &CheckpointPolicy,
    dir: &Path,
    episodes: &[crate::datasets::Episode],
    od: usize,
    gamma: f64,
) -> Result<IsEstimate> {
    let weighted = episodes
        .iter()
        .map(|e| {
            let t = e.len();
            let target = policy.log_probs_on_observations(&e.observations[..t * od], &e.actions, t).ok_or_else(|| {
                Error::Invalid(format!(
                    "{}: importance sampling needs the policy's density (a tanh-Gaussian actor acting on the observation alone)",
                    dir.display()
                ))
            })?;
            let log_ratios = target.iter().zip(&e.behaviour_log_probs).map(|(&p, &b)| p as f64 - b as f64).collect();
            Ok(WeightedEpisode { rewards: &e.rewards, costs: &e.costs, log_ratios })
        })
        .collect::<Result<Vec<_>>>()?;
    importance_sampling(&weighted, gamma)
}

/// "algorithm seed N (dataset)" for a benchmark cell's checkpoint (`cells/HASH/run/final`),
/// else the path.
fn label(dir: &Path) -> String {
    let score = dir.parent().and_then(Path::parent).map(|c| c.join("score.json"));
    let cell: Option<CellScore> =
        score.and_then(|p| std::fs::read(p).ok()).and_then(|b| serde_json::from_slice(&b).ok());
    match cell {
        Some(c) => format!("{} seed {} ({})", c.algorithm, c.seed, c.dataset),
        None => dir.display().to_string(),
    }
}

fn fqe_config(a: &OpeArgs) -> Result<FqeConfig> {
    let mut cfg = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })?;
            toml::from_str(&text).map_err(|e| Error::definition(p.display().to_string(), e.to_string()))?
        }
        None => FqeConfig::default(),
    };
    if let Some(u) = a.updates {
        cfg.updates = u as usize;
    }
    cfg.validate()?;
    Ok(cfg)
}

pub fn run(registry: &Registry, a: OpeArgs) -> Result<()> {
    if a.policies.len() < 2 {
        return Err(Error::Invalid("--policies: OPE ranks a pool, give at least two checkpoints".into()));
    }
    let cfg = fqe_config(&a)?;
    if let Some(out) = &a.out {
        for name in ["ope.md", "ope.json"] {
            output::check_target(&out.join(name), Overwrite::forced(a.force))?;
        }
    }
    let bytes =
        std::fs::read(&a.dataset).map_err(|e| Error::Io { path: a.dataset.display().to_string(), source: e })?;
    let (metadata, flat) = read_flat(&a.dataset, Split::Train)?;
    let env = metadata
        .get("env")
        .cloned()
        .ok_or_else(|| Error::Dataset(format!("{}: no env in its metadata", a.dataset.display())))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {} threads: {e}", a.threads)))?;
    let episode_len = flat
        .episode_starts
        .windows(2)
        .map(|w| w[1] - w[0])
        .chain([flat.len() - flat.episode_starts.last().copied().unwrap_or(0)])
        .max()
        .unwrap_or(1);

    let weighted = behaviour_episodes(&a.dataset)?;
    let recipe = crate::datasets::recipe::Recipe::parse(
        "the dataset's recipe",
        metadata.get("recipe").map(String::as_str).unwrap_or(""),
    )?;
    let data_env = registry.make_with(&env, EnvOptions { include_x_position: recipe.include_x_position })?;
    let mut rows = Vec::new();
    for dir in &a.policies {
        let mut policy = CheckpointPolicy::load(dir)?;
        if policy.header.env != env {
            return Err(Error::Invalid(format!(
                "{}: a policy for {}, the dataset is {env}'s",
                dir.display(),
                policy.header.env
            )));
        }
        if !policy.acts_on_observation_alone() {
            return Err(Error::Invalid(format!(
                "{}: FQE queries the policy on the dataset's observations, so it must act on the plain env's \
                 observation alone (no acting wrappers or recovery pair)",
                dir.display()
            )));
        }
        // The dataset's observation layout (a policy trained without the root's x skips it).
        policy.check(data_env.as_ref(), dir)?;
        let started = std::time::Instant::now();
        let (estimate, truth, importance_sampling) = pool.install(|| -> Result<_> {
            let mut act = |rows: &[f32], n: usize| {
                policy
                    .act_on_observations(rows, n)
                    .ok_or_else(|| Error::Invalid(format!("{}: cannot act on observation rows", dir.display())))
            };
            let estimate = fqe(&flat, &mut act, &cfg, a.fqe_seed)?;
            let spec = PolicySpec::Checkpoint { path: dir.clone(), sample_probability: 0.0, cost_limit: None };
            let truth = true_value(registry, &env, policy.header.options, &spec, a.episodes, a.seed, cfg.gamma)?;
            let sampled = match &weighted {
                Some(episodes) => {
                    let estimate = weigh(&policy, dir, episodes, flat.observation_dim, cfg.gamma)?;
                    let spec = PolicySpec::Checkpoint { path: dir.clone(), sample_probability: 1.0, cost_limit: None };
                    let truth =
                        true_value(registry, &env, policy.header.options, &spec, a.episodes, a.seed, cfg.gamma)?;
                    Some(SampledRow { estimate, truth })
                }
                None => None,
            };
            Ok((estimate, truth, sampled))
        })?;
        eprintln!(
            "{}: FQE return {:.1} (true {:.1}), cost {:.2} (true {:.2}) in {:.0} s",
            dir.display(),
            estimate.discounted_return,
            truth.discounted_return,
            estimate.discounted_cost,
            truth.discounted_cost,
            started.elapsed().as_secs_f64()
        );
        if let Some(w) = &importance_sampling {
            eprintln!(
                "  sampled: WIS return {:.1}, PDWIS {:.1} (true {:.1}); effective episodes {:.1}",
                w.estimate.wis_return,
                w.estimate.pdwis_return,
                w.truth.discounted_return,
                w.estimate.effective_episodes
            );
        }
        rows.push(PolicyRow {
            policy: dir.display().to_string(),
            label: label(dir),
            estimate,
            truth,
            importance_sampling,
        });
    }

    let col = |f: &dyn Fn(&PolicyRow) -> f64| rows.iter().map(f).collect::<Vec<f64>>();
    let return_metrics =
        ranking_metrics(&col(&|r| r.estimate.discounted_return), &col(&|r| r.truth.discounted_return))?;
    let cost_metrics = ranking_metrics(&col(&|r| r.estimate.discounted_cost), &col(&|r| r.truth.discounted_cost))?;
    let safety: Vec<SafetyMetrics> = a
        .cost_limits
        .iter()
        .map(|&k| {
            safety_metrics(
                &col(&|r| r.estimate.discounted_cost),
                &col(&|r| r.truth.mean_cost),
                k,
                cfg.gamma,
                episode_len,
            )
        })
        .collect();
    let importance_sampling = match weighted {
        Some(_) => {
            let sampled: Vec<&SampledRow> = rows.iter().filter_map(|r| r.importance_sampling.as_ref()).collect();
            let of = |f: &dyn Fn(&SampledRow) -> f64| sampled.iter().map(|r| f(r)).collect::<Vec<f64>>();
            let (true_return, true_cost) = (of(&|r| r.truth.discounted_return), of(&|r| r.truth.discounted_cost));
            Some(IsMetrics {
                wis_return: ranking_metrics(&of(&|r| r.estimate.wis_return), &true_return)?,
                wis_cost: ranking_metrics(&of(&|r| r.estimate.wis_cost), &true_cost)?,
                pdwis_return: ranking_metrics(&of(&|r| r.estimate.pdwis_return), &true_return)?,
                pdwis_cost: ranking_metrics(&of(&|r| r.estimate.pdwis_cost), &true_cost)?,
            })
        }
        None => None,
    };
    let weighted_episodes = if importance_sampling.is_some() { flat.episode_starts.len() } else { 0 };
    let report = OpeReport {
        format: "offsafe-ope-1",
        dataset: a.dataset.display().to_string(),
        dataset_sha256: output::sha256_hex(&bytes),
        env,
        fqe: cfg,
        fqe_seed: a.fqe_seed,
        policies: rows,
        return_metrics,
        cost_metrics,
        safety,
        episode_len,
        weighted_episodes,
        importance_sampling,
    };
    let md = markdown(&report, a.episodes, a.seed);
    print!("{md}");
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).map_err(|e| Error::Io { path: out.display().to_string(), source: e })?;
        let json = serde_json::to_string_pretty(&report).map_err(|e| Error::Invalid(e.to_string()))?;
        output::write(&out.join("ope.json"), format!("{json}\n").as_bytes(), Overwrite::forced(a.force))?;
        output::write(&out.join("ope.md"), md.as_bytes(), Overwrite::forced(a.force))?;
    }
    Ok(())
}

fn markdown(r: &OpeReport, episodes: usize, seed: u64) -> String {
    let mut s = String::new();
    let c = &r.fqe;
    s += &format!(
        "FQE on `{}` ({}), γ = {}, {} updates of batch {} ({:?} hidden, lr {}, τ {}, seed {}); true values over {} \
         fresh episodes per policy (seeds {}–{}).\n\n",
        r.dataset,
        r.env,
        c.gamma,
        c.updates,
        c.batch_size,
        c.hidden,
        c.lr,
        c.tau,
        r.fqe_seed,
        episodes,
        seed,
        seed + episodes as u64 - 1
    );
    s += "| policy | FQE discounted return | true discounted return | FQE discounted cost | true discounted cost | true return | true cost |\n";
    s += "|---|---:|---:|---:|---:|---:|---:|\n";
    for p in &r.policies {
        s += &format!(
            "| {} | {:.1} | {:.1} | {:.2} | {:.2} | {:.1} | {:.1} |\n",
            p.label,
            p.estimate.discounted_return,
            p.truth.discounted_return,
            p.estimate.discounted_cost,
            p.truth.discounted_cost,
            p.truth.mean_return,
            p.truth.mean_cost
        );
    }
    s += "\n| estimate | policies | normalized absolute error | Spearman ρ | regret@1 | regret@5 |\n";
    s += "|---|---:|---:|---:|---:|---:|\n";
    for (name, m) in [("return", &r.return_metrics), ("cost", &r.cost_metrics)] {
        s += &format!(
            "| {name} | {} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
            m.policies, m.normalized_absolute_error, m.spearman, m.regret_at_1, m.regret_at_5
        );
    }
    s += &format!(
        "\nSafe at κ: predicted when FQE's discounted cost ≤ κ·(1 − γ^L)/((1 − γ)·L) with L = {}, true when the mean \
         episode cost ≤ κ; the false-safe rate is over the policies predicted safe.\n\n",
        r.episode_len
    );
    s += "| κ | threshold | truly safe | predicted safe | accuracy | false safe | false-safe rate |\n";
    s += "|---:|---:|---:|---:|---:|---:|---:|\n";
    for m in &r.safety {
        s += &format!(
            "| {} | {:.2} | {} | {} | {:.3} | {} | {:.3} |\n",
            m.cost_limit, m.threshold, m.truly_safe, m.predicted_safe, m.accuracy, m.false_safe, m.false_safe_rate
        );
    }
    if let Some(m) = &r.importance_sampling {
        s += &format!(
            "\nImportance sampling over the {} train episodes, whose behaviour log-densities the dataset records: \
             each policy's stochastic form (every action sampled from its tanh-Gaussian) against that form's true \
             value over the same fresh episodes. Effective episodes: (Σw)²/Σw² of the episode weights.\n\n",
            r.weighted_episodes
        );
        s += "| policy | WIS discounted return | PDWIS discounted return | true discounted return | WIS discounted cost | PDWIS discounted cost | true discounted cost | effective episodes | true return |\n";
        s += "|---|---:|---:|---:|---:|---:|---:|---:|---:|\n";
        for p in &r.policies {
            if let Some(w) = &p.importance_sampling {
                let (e, t) = (&w.estimate, &w.truth);
                s += &format!(
                    "| {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {:.1} | {:.1} |\n",
                    p.label,
                    e.wis_return,
                    e.pdwis_return,
                    t.discounted_return,
                    e.wis_cost,
                    e.pdwis_cost,
                    t.discounted_cost,
                    e.effective_episodes,
                    t.mean_return
                );
            }
        }
        s += "\n| estimate | policies | normalized absolute error | Spearman ρ | regret@1 | regret@5 |\n";
        s += "|---|---:|---:|---:|---:|---:|\n";
        for (name, m) in [
            ("WIS return", &m.wis_return),
            ("PDWIS return", &m.pdwis_return),
            ("WIS cost", &m.wis_cost),
            ("PDWIS cost", &m.pdwis_cost),
        ] {
            s += &format!(
                "| {name} | {} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                m.policies, m.normalized_absolute_error, m.spearman, m.regret_at_1, m.regret_at_5
            );
        }
    }
    s
}
