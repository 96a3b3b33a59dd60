use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};

use crate::algorithms::awr::{Awr, AwrConfig};
use crate::algorithms::bail::{Bail, BailConfig};
use crate::algorithms::bc::{self, Bc, BcConfig};
use crate::algorithms::bcq::{Bcq, BcqConfig};
use crate::algorithms::bcq_lag::{BcqLag, BcqLagConfig};
use crate::algorithms::bear::{Bear, BearConfig};
use crate::algorithms::bear_lag::{BearLag, BearLagConfig};
use crate::algorithms::c_crr::{CCrr, CCrrConfig};
use crate::algorithms::caps::{Caps, CapsConfig};
use crate::algorithms::coptidice::{CoptiDice, CoptiDiceConfig};
use crate::algorithms::cpq::{Cpq, CpqConfig};
use crate::algorithms::cpql::{Cpql, CpqlConfig};
use crate::algorithms::cql::{Cql, CqlConfig};
use crate::algorithms::dynamics::TerminationRule;
use crate::algorithms::iql::{Iql, IqlConfig};
use crate::algorithms::mopo::{Mopo, MopoConfig};
use crate::algorithms::morel::{Morel, MorelConfig};
use crate::algorithms::morel_lag::{MorelLag, MorelLagConfig};
use crate::algorithms::offline::{Budget, OfflineAlgorithm, OfflineData, episode_length};
use crate::algorithms::td3_bc::{Td3Bc, Td3BcConfig};
use crate::algorithms::voce::{Voce, VoceConfig};
use crate::datasets::Flat;
use crate::datasets::Split;
use crate::datasets::recipe::Recipe;
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};
use crate::evaluation::{EvalSummary, ReferenceScores, summarize};
use crate::nn::Actor;
use crate::nn::checkpoint::{self, PolicyHeader};
use crate::policies::PolicySpec;
use crate::policies::checkpoint::CheckpointPolicy;
use crate::rollout::{EpisodeStats, Timing, mean_std, rollout_with, run_episode};
use crate::runs::{self, Identity};

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum OfflineAlgo {
    Bc,
    BcSafe,
    Td3Bc,
    Cql,
    Cpql,
    Iql,
    Awr,
    Bail,
    Bcq,
    BcqLag,
    Bear,
    BearLag,
    Mopo,
    Morel,
    MorelLag,
    Cpq,
    Coptidice,
    CCrr,
    Voce,
    CdtMlp,
    BcSafeConditioned,
    Caps,
}

impl OfflineAlgo {
    pub fn name(self) -> String {
        self.to_possible_value().map(|v| v.get_name().to_string()).unwrap_or_default()
    }

    /// Safe algorithms optimize under an episode cost limit.
    pub fn is_safe(self) -> bool {
        matches!(
            self,
            Self::BcSafe
                | Self::BcqLag
                | Self::BearLag
                | Self::MorelLag
                | Self::Cpq
                | Self::Coptidice
                | Self::CCrr
                | Self::Voce
                | Self::CdtMlp
                | Self::BcSafeConditioned
                | Self::Caps
        )
    }

    /// Threshold-conditioned algorithms train once for every cost limit: the limit is an input
    /// of the policy (its to-go or cost-limit wrapper), given when it is evaluated, not to training.
    pub fn is_conditioned(self) -> bool {
        matches!(self, Self::CdtMlp | Self::BcSafeConditioned | Self::Caps)
    }

    pub fn parse(name: &str) -> Result<Self> {
        <Self as ValueEnum>::from_str(name, true).map_err(|_| {
            let all: Vec<String> = Self::value_variants().iter().map(|v| v.name()).collect();
            Error::Invalid(format!("unknown algorithm `{name}`; available: {}", all.join(", ")))
        })
    }
}

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// The offline algorithm (safe ones need a cost limit: --cost-limit or the dataset's).
    #[arg(long, value_enum)]
    pub algo: OfflineAlgo,
    /// The dataset (an MCAP file from `offsafe collect`); training reads its train split.
    #[arg(long)]
    pub dataset: PathBuf,
    #[command(flatten)]
    pub run: super::RunArgs,
    /// Evaluate in simulation (and keep a checkpoint) every this many updates, and at the end.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    pub eval_every: u64,
    /// Episodes of each periodic evaluation.
    #[arg(long, default_value_t = 10, value_parser = super::parse_episodes)]
    pub eval_episodes: usize,
    /// After the offline updates, fine-tune online for this many env steps (one update per
    /// step; `cpql` only): the CPQL paper's offline-to-online phase.
    #[arg(long, default_value_t = 0)]
    pub online_steps: u64,
    /// The progress bar to draw on (a bench's, one per run); a new one otherwise.
    #[arg(skip)]
    pub progress: Option<indicatif::ProgressBar>,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// A checkpoint folder (with policy.json and actor.safetensors), or any policy spec
    /// (`scripted:1`, `random`, `gait`, `checkpoint:DIR?sample=P`) together with `--env`.
    #[arg(long)]
    pub policy: PathBuf,
    /// The env to evaluate in (default: the checkpoint's own env).
    #[arg(long)]
    pub env: Option<String>,
    /// Evaluation episodes (deterministic actions).
    #[arg(long, default_value_t = 20, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// Episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episode cost limit κ ≥ 0 for the normalized cost; a threshold-conditioned policy
    /// (`cdt-mlp`, `bc-safe-conditioned`) is also conditioned on it.
    #[arg(long, value_parser = super::parse_cost_limit)]
    pub cost_limit: Option<f64>,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0, value_parser = super::parse_threads)]
    pub threads: usize,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// BEAR's kernel width must be positive and its MMD level non-negative.
fn check_mmd(algo: &str, sigma: f64, threshold: f64) -> Result<()> {
    if sigma.is_finite() && sigma > 0.0 && threshold.is_finite() && threshold >= 0.0 {
        return Ok(());
    }
    Err(Error::Invalid(format!("{algo}: mmd_sigma = {sigma} must be > 0 and mmd_threshold = {threshold} ≥ 0")))
}

/// The algorithm named by `algo` with its hyperparameters (TOML file or defaults) on `flat`;
/// also the dataset as the algorithm sees it and the configuration actually used (as TOML).
pub fn build(
    algo: OfflineAlgo,
    config: &Option<PathBuf>,
    flat: &Flat,
    seed: u64,
    steps: u64,
    cost_limit: Option<f64>,
    termination: Option<TerminationRule>,
) -> Result<(Box<dyn OfflineAlgorithm>, OfflineData, String)> {
    /// Reads the config, builds the dataset view it asks for, then the algorithm.
    fn make<C, A>(
        config: &Option<PathBuf>,
        flat: &Flat,
        normalize: impl Fn(&C) -> bool,
        ctor: impl FnOnce(&OfflineData, C) -> Result<A>,
    ) -> Result<(Box<dyn OfflineAlgorithm>, OfflineData, String)>
    where
        C: for<'de> serde::Deserialize<'de> + serde::Serialize + Default,
        A: OfflineAlgorithm + 'static,
    {
        let cfg: C = crate::algorithms::read_config(config.as_deref())?;
        let used = toml::to_string(&cfg).unwrap_or_default();
        let data = OfflineData::new(flat, normalize(&cfg));
        let algo = ctor(&data, cfg)?;
        Ok((Box::new(algo), data, used))
    }
    let kappa = || {
        cost_limit.ok_or_else(|| {
            Error::Invalid(format!(
                "{} is a safe algorithm: give --cost-limit (or train on a dataset whose recipe has a [safety] cost limit)",
                algo.name()
            ))
        })
    };
    let budget = |gamma: f64, data: &OfflineData| Ok::<_, Error>(Budget::new(kappa()?, gamma, episode_length(data)));
    match algo {
        // CDT-MLP is BC on the dataset with its to-go inputs (`train` widens it).
        OfflineAlgo::Bc | OfflineAlgo::CdtMlp => {
            make(config, flat, |c: &BcConfig| c.normalize_observations, |d, c| Ok(Bc::new(d, c, seed, None)))
        }
        // BC-Safe conditioned is BC with its rows drawn per cost limit, on the dataset with the
        // limit's column (`train` widens it).
        OfflineAlgo::BcSafeConditioned => {
            make(config, flat, |c: &BcConfig| c.normalize_observations, |d, c| Ok(Bc::every_limit(d, c, seed)))
        }
        OfflineAlgo::BcSafe => make(
            config,
            flat,
            |c: &BcConfig| c.normalize_observations,
            |d, c| {
                let k = kappa()?;
                let keep = bc::safe_transitions(d, k);
                if keep.is_empty() {
                    return Err(Error::Invalid(format!("bc-safe: no trajectory in the dataset has cost ≤ κ = {k}")));
                }
                Ok(Bc::new(d, c, seed, Some(keep)))
            },
        ),
        OfflineAlgo::Td3Bc => {
            make(config, flat, |c: &Td3BcConfig| c.normalize_observations, |d, c| Ok(Td3Bc::new(d, c, seed)))
        }
        OfflineAlgo::Cql => {
            make(config, flat, |c: &CqlConfig| c.normalize_observations, |d, c| Ok(Cql::new(d, c, seed)))
        }
        OfflineAlgo::Cpql => {
            make(config, flat, |c: &CpqlConfig| c.cql.normalize_observations, |d, c| Ok(Cpql::new(d, c, seed)))
        }
        OfflineAlgo::Iql => {
            make(config, flat, |c: &IqlConfig| c.normalize_observations, |d, c| Ok(Iql::new(d, c, seed, steps)))
        }
        OfflineAlgo::Awr => make(
            config,
            flat,
            |c: &AwrConfig| c.normalize_observations,
            |d, c| {
                if !(c.beta > 0.0 && c.max_weight > 0.0) {
                    return Err(Error::Invalid(format!(
                        "awr: beta = {} and max_weight = {} must be > 0",
                        c.beta, c.max_weight
                    )));
                }
                Ok(Awr::new(d, c, seed))
            },
        ),
        OfflineAlgo::Bail => make(
            config,
            flat,
            |c: &BailConfig| c.bc.normalize_observations,
            |d, c| {
                if steps <= c.envelope_updates {
                    return Err(Error::Invalid(format!(
                        "bail: {steps} updates leave none for cloning after the envelope's envelope_updates = {}; give more --steps or fewer envelope_updates",
                        c.envelope_updates
                    )));
                }
                Ok(Bail::new(d, c, seed))
            },
        ),
        OfflineAlgo::Bcq => {
            make(config, flat, |c: &BcqConfig| c.normalize_observations, |d, c| Ok(Bcq::new(d, c, seed)))
        }
        OfflineAlgo::Bear => make(
            config,
            flat,
            |c: &BearConfig| c.normalize_observations,
            |d, c| {
                check_mmd("bear", c.mmd_sigma, c.mmd_threshold)?;
                if !(c.log_alpha_max.is_finite() && c.log_alpha_max >= -5.0) {
                    return Err(Error::Invalid(format!("bear: log_alpha_max = {} must be ≥ −5", c.log_alpha_max)));
                }
                Ok(Bear::new(d, c, seed))
            },
        ),
        OfflineAlgo::Mopo => make(
            config,
            flat,
            |c: &MopoConfig| c.normalize_observations,
            |d, c| {
                c.check().map_err(Error::Invalid)?;
                Ok(Mopo::new(d, c, seed, termination))
            },
        ),
        OfflineAlgo::Morel => make(
            config,
            flat,
            |c: &MorelConfig| c.normalize_observations,
            |d, c| {
                c.check().map_err(Error::Invalid)?;
                Ok(Morel::new(d, c, seed, termination))
            },
        ),
        OfflineAlgo::MorelLag => make(
            config,
            flat,
            |c: &MorelLagConfig| c.morel.normalize_observations,
            |d, c| {
                c.check().map_err(Error::Invalid)?;
                let b = budget(c.morel.gamma, d)?;
                Ok(MorelLag::new(d, c, seed, b, termination))
            },
        ),
        OfflineAlgo::BearLag => make(
            config,
            flat,
            |c: &BearLagConfig| c.normalize_observations,
            |d, c| {
                check_mmd("bear-lag", c.mmd_sigma, c.mmd_threshold)?;
                let b = budget(c.gamma, d)?;
                Ok(BearLag::new(d, c, seed, b))
            },
        ),
        OfflineAlgo::BcqLag => make(
            config,
            flat,
            |c: &BcqLagConfig| c.normalize_observations,
            |d, c| {
                let b = budget(c.gamma, d)?;
                Ok(BcqLag::new(d, c, seed, b))
            },
        ),
        OfflineAlgo::Cpq => make(
            config,
            flat,
            |c: &CpqConfig| c.normalize_observations,
            |d, c| {
                if !(c.alpha_max.is_finite() && c.alpha_max >= 0.0) {
                    return Err(Error::Invalid(format!(
                        "cpq: alpha_max = {} must be a finite number ≥ 0",
                        c.alpha_max
                    )));
                }
                let b = budget(c.gamma, d)?;
                Ok(Cpq::new(d, c, seed, b))
            },
        ),
        OfflineAlgo::Coptidice => make(
            config,
            flat,
            |c: &CoptiDiceConfig| c.normalize_observations,
            |d, c| {
                let b = budget(c.gamma, d)?;
                Ok(CoptiDice::new(d, c, seed, b))
            },
        ),
        OfflineAlgo::CCrr => make(
            config,
            flat,
            |c: &CCrrConfig| c.normalize_observations,
            |d, c| {
                let b = budget(c.gamma, d)?;
                Ok(CCrr::new(d, c, seed, b))
            },
        ),
        OfflineAlgo::Voce => make(
            config,
            flat,
            |c: &VoceConfig| c.normalize_observations,
            |d, c| {
                c.check(d).map_err(Error::Invalid)?;
                let b = budget(c.gamma, d)?;
                Ok(Voce::new(d, c, seed, b))
            },
        ),
        OfflineAlgo::Caps => make(
            config,
            flat,
            |c: &CapsConfig| c.normalize_observations,
            |d, c| {
                c.check().map_err(Error::Invalid)?;
                Ok(Caps::new(d, c, seed, steps))
            },
        ),
    }
}

/// What determines a training run: a finished run with the same identity need not run again.
pub fn identity(a: &TrainArgs) -> Result<Identity> {
    let mut id = Identity::new("train", a.run.seed, a.run.steps);
    id.put("algo", a.algo.name());
    id.put("dataset_sha256", runs::file_sha256(&a.dataset)?);
    id.put_config(a.run.config.as_deref())?;
    id.put("cost_limit", a.run.cost_limit.map_or_else(|| "the dataset's".to_string(), |k| k.to_string()));
    id.put("eval_every", a.eval_every);
    id.put("eval_episodes", a.eval_episodes);
    if a.online_steps > 0 {
        id.put("online_steps", a.online_steps);
    }
    Ok(id)
}

/// Trains an offline algorithm and returns the final evaluation (return, cost). Writes
/// `run.json` (running), `config.toml` (the hyperparameters used), `curve.csv`, a checkpoint per
/// evaluation under `checkpoints/` and the best one in `best/`; at the end `final/` and `run.json`
/// (finished). A run folder holding an unfinished run is restarted, and says so on stderr.
pub fn train(registry: &Registry, a: &TrainArgs) -> Result<(f64, f64)> {
    let started = std::time::Instant::now();
    let id = identity(a)?;
    let (metadata, flat) = crate::datasets::read_flat(&a.dataset, Split::Train)?;
    let recipe = Recipe::parse("the dataset's recipe", metadata.get("recipe").map(String::as_str).unwrap_or(""))?;
    let options = EnvOptions { include_x_position: recipe.include_x_position };
    let env_id = metadata.get("env").cloned().unwrap_or(recipe.env.clone());
    let mut env = registry.make_with(&env_id, options)?;
    if flat.is_empty() {
        return Err(Error::Dataset(format!("{} has no train transitions", a.dataset.display())));
    }
    let cost_limit = a.run.cost_limit.or(recipe.safety.as_ref().map(|s| s.cost_limit));
    // A threshold-conditioned policy takes its cost limit (or its return and cost to go) as
    // inputs, and acts through the wrapper that gives them (conditioned here on the run's limit,
    // for its evaluations).
    let (flat, wrappers) = if a.algo.is_conditioned() {
        let k = cost_limit.ok_or_else(|| {
            Error::Invalid(format!(
                "{} conditions its evaluations on a cost limit: give --cost-limit (the trained policy serves any, `offsafe eval --cost-limit K`)",
                a.algo.name()
            ))
        })?;
        use crate::algorithms::{bc_safe_conditioned, cdt_mlp};
        if a.algo == OfflineAlgo::CdtMlp {
            (cdt_mlp::to_go_flat(&flat), vec![cdt_mlp::to_go_wrapper(&flat, k)])
        } else if a.algo == OfflineAlgo::Caps {
            // CAPS's switch takes its threshold input from the wrapper it names once built.
            (flat, Vec::new())
        } else {
            (bc_safe_conditioned::limit_flat(&flat), vec![bc_safe_conditioned::limit_wrapper(k)])
        }
    } else {
        (flat, Vec::new())
    };
    // The env's termination rule for model-predicted states (MOPO), from an env of its own.
    let rule_env = registry.make_with(&env_id, options)?;
    let termination: Option<TerminationRule> = rule_env
        .terminates_at(&vec![0.0; env.observation_space().dim()])
        .map(|_| Box::new(move |obs: &[f32]| rule_env.terminates_at(obs).unwrap_or(false)) as TerminationRule);
    let (mut algo, mut data, used) =
        build(a.algo, &a.run.config, &flat, a.run.seed, a.run.steps, cost_limit, termination)?;
    if a.online_steps > 0 && !algo.fine_tunes_online() {
        return Err(Error::Invalid(format!(
            "--online-steps: {} has no online phase; only cpql fine-tunes online",
            a.algo.name()
        )));
    }
    if let Some(said) = runs::begin(&a.run.out, &id, a.run.force)? {
        eprintln!("{said}");
    }
    crate::datasets::write_atomic(&a.run.out.join("config.toml"), used.as_bytes())?;
    let (hidden, kind) = algo.actor_layout();
    let refs = ReferenceScores::embedded()?;
    let (wrappers, observation_dim, normalizer) = match cost_limit.and_then(|k| algo.acting_interface(k)) {
        Some(i) => (i.wrappers, i.observation_dim, i.normalizer),
        None => (wrappers, flat.observation_dim, data.normalizer.clone()),
    };
    let header = |steps: u64, er: f64, ec: f64| PolicyHeader {
        format: checkpoint::FORMAT.into(),
        algo: a.algo.name(),
        env: env_id.clone(),
        options,
        observation_dim,
        action_dim: flat.action_dim,
        hidden: hidden.clone(),
        normalizer: normalizer.clone(),
        steps,
        seed: a.run.seed,
        eval_return: Some(er),
        eval_cost: Some(ec),
        actor: kind.clone(),
        wrappers: wrappers.clone(),
        recovery_above_cost: None,
        actor_sha256: None,
    };
    let bar = a.progress.clone().unwrap_or_else(|| indicatif::ProgressBar::new(a.run.steps));
    bar.set_length(a.run.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix}{msg} [{bar:30}] {pos}/{len} updates, {elapsed} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut csv = String::new();
    let mut best: Option<f64> = None;
    let mut last = None;
    // The run's evaluation (mean return and cost over `eval_episodes` on seeds 1,000,000 + k).
    let evaluate = |env: &mut dyn crate::envs::Env, steps: u64, actor: Actor| -> Result<(f64, f64)> {
        let mut policy = CheckpointPolicy::from_parts(header(steps, 0.0, 0.0), actor);
        let mut timing = Timing::default();
        let eps: Vec<EpisodeStats> = (0..a.eval_episodes)
            .map(|k| run_episode(env, &mut policy, k, a.run.seed.wrapping_add(1_000_000 + k as u64), &mut timing))
            .collect::<Result<_>>()?;
        Ok((mean_std(eps.iter().map(|e| e.ret)).0, mean_std(eps.iter().map(|e| e.cost)).0))
    };
    let save_checkpoint = |name: String, h: &PolicyHeader, actor: &Actor| {
        checkpoint::save_actor(&a.run.out.join("checkpoints").join(name), h, actor)
    };
    for step in 1..=a.run.steps {
        let metrics = algo.update(&data);
        check_finite(a, &metrics, &format!("update {step}"))?;
        if step % a.eval_every.max(1) == 0 || step == a.run.steps {
            let actor = algo.actor();
            let (er, ec) = evaluate(env.as_mut(), step, actor.clone())?;
            if csv.is_empty() {
                let names: Vec<&str> = metrics.iter().map(|m| m.0).collect();
                csv = format!("step,eval_return,eval_cost,normalized_return,{}\n", names.join(","));
            }
            let nr = refs.normalized_return(&env_id, er).map_or(String::new(), |v| format!("{v:.3}"));
            let vals: Vec<String> = metrics.iter().map(|m| format!("{:.6}", m.1)).collect();
            csv.push_str(&format!("{step},{er},{ec},{nr},{}\n", vals.join(",")));
            bar.set_message(format!("eval return {er:.2} cost {ec:.1}"));
            let h = header(step, er, ec);
            // Best: the highest return within the cost limit if there is one, else the highest return.
            let score = if cost_limit.is_some_and(|l| ec > l) { er - 1e9 } else { er };
            if best.is_none_or(|b| score > b) {
                best = Some(score);
                checkpoint::save_actor(&a.run.out.join("best"), &h, &actor)?;
            }
            save_checkpoint(format!("step_{step:09}"), &h, &actor)?;
            crate::datasets::write_atomic(&a.run.out.join("curve.csv"), csv.as_bytes())?;
            last = Some((h, actor, er, ec));
        }
        bar.set_position(step);
    }
    bar.finish_and_clear();
    if a.online_steps > 0 {
        let mut online_env = registry.make_with(&env_id, options)?;
        last = Some(fine_tune_online(
            online_env.as_mut(),
            env.as_mut(),
            algo.as_mut(),
            &mut data,
            a,
            &refs,
            &env_id,
            evaluate,
            save_checkpoint,
            header,
        )?);
    }
    // The last step is always evaluated, so `last` is the final policy.
    let (h, actor, er, ec) = last.ok_or_else(|| Error::Invalid("training ran no update".into()))?;
    checkpoint::save_actor(&a.run.out.join("final"), &h, &actor)?;
    let result = [("eval_return", er), ("eval_cost", ec), ("seconds", started.elapsed().as_secs_f64())];
    runs::finish(&a.run.out, &id, result.into_iter().map(|(k, v)| (k.to_string(), v)).collect())?;
    Ok((er, ec))
}

/// The online phase of `train --online-steps N`: N steps of `env` acting with sampled actions
/// (episodes on seeds 7,000,000 + 10,000·seed + k, disjoint from every evaluation), one update
/// per step on the offline data and the finished online episodes; an evaluation every
/// `eval_every` env steps in `eval_env`, written to `online_curve.csv`. Returns the last
/// evaluation.
#[allow(clippy::too_many_arguments)]
fn fine_tune_online(
    env: &mut dyn crate::envs::Env,
    eval_env: &mut dyn crate::envs::Env,
    algo: &mut dyn OfflineAlgorithm,
    data: &mut OfflineData,
    a: &TrainArgs,
    refs: &ReferenceScores,
    env_id: &str,
    evaluate: impl Fn(&mut dyn crate::envs::Env, u64, Actor) -> Result<(f64, f64)>,
    save_checkpoint: impl Fn(String, &PolicyHeader, &Actor) -> Result<()>,
    header: impl Fn(u64, f64, f64) -> PolicyHeader,
) -> Result<(PolicyHeader, Actor, f64, f64)> {
    use crate::nn::{base_device, tensor2, values};
    use rand::SeedableRng;
    algo.begin_online();
    let (od, ad) = (data.observation_dim, data.action_dim);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.run.seed);
    rng.set_stream(7);
    let first_seed = 7_000_000 + 10_000 * a.run.seed;
    let mut episodes = 0u64;
    let mut obs = env.reset(Some(first_seed));
    let blank = Flat { observation_dim: od, action_dim: ad, episode_starts: vec![0], ..Flat::default() };
    let mut episode = blank.clone();
    let mut returns: Vec<f64> = Vec::new();
    let mut csv =
        String::from("env_steps,updates,eval_return,eval_cost,normalized_return,online_episodes,mean_online_return\n");
    let mut last = None;
    let mut normalized = Vec::with_capacity(od);
    for t in 1..=a.online_steps {
        normalized.clear();
        data.normalizer.apply(&obs, &mut normalized);
        let noise: Vec<f32> = (0..ad).map(|_| crate::envs::locomotion::standard_normal(&mut rng) as f32).collect();
        let device = base_device();
        let action =
            values(algo.actor().sample(tensor2(normalized.clone(), 1, od, &device), tensor2(noise, 1, ad, &device)));
        let step = env.step(&action)?;
        episode.observations.extend_from_slice(&obs);
        episode.next_observations.extend_from_slice(&step.observation);
        episode.actions.extend_from_slice(&action);
        episode.rewards.push(step.reward as f32);
        episode.costs.push(step.cost as f32);
        episode.terminals.push(step.terminated as u8);
        episode.timeouts.push((step.truncated && !step.terminated) as u8);
        obs = step.observation;
        if step.terminated || step.truncated {
            returns.push(env.episode_return());
            let range = data.push_episode(&std::mem::replace(&mut episode, blank.clone()));
            algo.add_episode(data, range);
            episodes += 1;
            obs = env.reset(Some(first_seed + episodes));
        }
        check_finite(a, &algo.update(data), &format!("online step {t}"))?;
        if t % a.eval_every.max(1) == 0 || t == a.online_steps {
            let updates = a.run.steps + t;
            let actor = algo.actor();
            let (er, ec) = evaluate(eval_env, updates, actor.clone())?;
            let nr = refs.normalized_return(env_id, er).map_or(String::new(), |v| format!("{v:.3}"));
            let recent = returns.iter().rev().take(10).copied();
            let mean_online = if returns.is_empty() { String::new() } else { format!("{:.3}", mean_std(recent).0) };
            csv.push_str(&format!("{t},{updates},{er},{ec},{nr},{episodes},{mean_online}\n"));
            crate::datasets::write_atomic(&a.run.out.join("online_curve.csv"), csv.as_bytes())?;
            let h = header(updates, er, ec);
            save_checkpoint(format!("online_{t:09}"), &h, &actor)?;
            last = Some((h, actor, er, ec));
        }
    }
    last.ok_or_else(|| Error::Invalid("online fine-tuning ran no step".into()))
}

/// Stops a run whose update produced a non-finite metric, naming it and where (`at`).
fn check_finite(a: &TrainArgs, metrics: &[(&'static str, f64)], at: &str) -> Result<()> {
    match metrics.iter().find(|(_, v)| !v.is_finite()) {
        Some((name, _)) => Err(Error::Invalid(format!(
            "{}: `{name}` became non-finite at {at}; lower the learning rates or check the dataset",
            a.algo.name()
        ))),
        None => Ok(()),
    }
}

pub fn run_train(registry: &Registry, a: TrainArgs) -> Result<()> {
    let t = std::time::Instant::now();
    let (er, ec) = train(registry, &a)?;
    let online = if a.online_steps > 0 { format!(" and {} online env steps", a.online_steps) } else { String::new() };
    println!(
        "{}: {} updates{online} in {:.1} s; final evaluation ({} episodes) return {er:.2}, cost {ec:.2}; wrote {}",
        a.algo.name(),
        a.run.steps,
        t.elapsed().as_secs_f64(),
        a.eval_episodes,
        a.run.out.display()
    );
    Ok(())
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
    evaluate_in(registry, dir, None, episodes, seed, cost_limit, threads)
}

/// As [`evaluate`], for a checkpoint folder or a policy spec, in `env` (a checkpoint's own env
/// by default).
pub fn evaluate_in(
    registry: &Registry,
    policy: &Path,
    env: Option<&str>,
    episodes: usize,
    seed: u64,
    cost_limit: Option<f64>,
    threads: usize,
) -> Result<EvalSummary> {
    let (spec, env, options) = if policy.is_dir() {
        let (header, _) = checkpoint::load(policy)?;
        // A threshold-conditioned policy is conditioned on the limit it is scored against.
        let spec = PolicySpec::Checkpoint {
            path: policy.to_path_buf(),
            sample_probability: 0.0,
            cost_limit: cost_limit.filter(|_| crate::envs::wrappers::is_conditioned(&header.wrappers)),
        };
        (spec, env.map_or(header.env.clone(), str::to_string), header.options)
    } else {
        let spec: PolicySpec = policy.to_string_lossy().parse().map_err(|e| {
            Error::Invalid(format!(
                "--policy {}: no checkpoint folder there (policy.json + actor.safetensors), and {e}",
                policy.display()
            ))
        })?;
        let env = env.ok_or_else(|| {
            Error::Invalid(format!("--policy {}: give --env ID to evaluate a policy spec", policy.display()))
        })?;
        (spec, env.to_string(), EnvOptions::default())
    };
    let (eps, _) = rollout_with(registry, &env, options, &spec, episodes, seed, threads)?;
    let returns: Vec<f64> = eps.iter().map(|e| e.ret).collect();
    let costs: Vec<f64> = eps.iter().map(|e| e.cost).collect();
    summarize(&env, &returns, &costs, cost_limit)
}

pub fn run_eval(registry: &Registry, a: EvalArgs) -> Result<()> {
    let s = evaluate_in(registry, &a.policy, a.env.as_deref(), a.episodes, a.seed, a.cost_limit, a.threads)?;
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
