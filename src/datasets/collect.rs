//! Collection: runs the recipe's behaviour in simulation and keeps the trajectories that meet
//! its φ target (VOCE §4.2 and appendix C: trajectory filtering plus ε-random actions).
//!
//! Candidates are drawn as a stream: candidate c of a split is one episode whose seed, policy
//! choice and noise all derive from (recipe seed, split, c), so it does not depend on threads or
//! on the requested size. Position k of the dataset is designated safe when ⌊φ(k+1)⌋ > ⌊φk⌋ and
//! takes the earliest unused candidate of its class. Every prefix of n trajectories therefore
//! has φ within 1/n of the target, and a smaller size of the same recipe is a prefix of a larger.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::recipe::{Recipe, Variant};
use super::{Episode, FORMAT_VERSION, Split};
use crate::envs::locomotion::{EnvOptions, standard_normal};
use crate::envs::{BoxSpace, DynamicsScale, Env, Registry};
use crate::error::{Error, Result};
use crate::policies::PolicySpec;

/// SplitMix64: a well-mixed 64-bit hash for deriving per-candidate seeds.
pub fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// The env seed of candidate `c` of `split` (train 0, validation 1).
pub fn candidate_seed(recipe_seed: u64, split: Split, c: u64) -> u64 {
    let stream = match split {
        Split::Train => 0u64,
        Split::Validation => 1u64,
    };
    splitmix64(recipe_seed ^ splitmix64((stream << 40) ^ c))
}

/// The per-episode side of a stochastic variant: dynamics factors for the episode, and noise
/// on every recorded observation, both from generators seeded by the episode's seed so that
/// collection and `dataset verify` produce the same episode.
pub struct EpisodeVariant {
    observation_noise: f64,
    noise: ChaCha8Rng,
}

impl EpisodeVariant {
    /// Applies the episode's dynamics factors to `env`, resets it with `seed` and returns the
    /// variant together with the first recorded observation.
    pub fn reset(env: &mut dyn Env, variant: &Variant, seed: u64) -> Result<(Self, Vec<f32>)> {
        if variant.perturbs_dynamics() {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(5);
            let mut draw =
                |r: Option<[f64; 2]>| r.map_or(1.0, |[lo, hi]| if hi > lo { rng.random_range(lo..hi) } else { lo });
            let scale = DynamicsScale {
                mass: draw(variant.mass_scale),
                friction: draw(variant.friction_scale),
                gain: draw(variant.gain_scale),
            };
            env.set_dynamics_scale(scale)?;
        }
        let mut noise = ChaCha8Rng::seed_from_u64(seed);
        noise.set_stream(3);
        let mut me = Self { observation_noise: variant.observation_noise, noise };
        let recorded = me.record(env.reset(Some(seed)));
        Ok((me, recorded))
    }

    /// The observation as recorded: with the variant's noise added.
    pub fn record(&mut self, mut obs: Vec<f32>) -> Vec<f32> {
        if self.observation_noise > 0.0 {
            for v in obs.iter_mut() {
                *v += (self.observation_noise * standard_normal(&mut self.noise)) as f32;
            }
        }
        obs
    }
}

/// Runs one candidate episode.
fn run_candidate(
    env: &mut dyn Env,
    policies: &[(PolicySpec, f64)],
    epsilon: f64,
    variant: &Variant,
    seed: u64,
    candidate: u64,
    split: Split,
) -> Result<Episode> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(2);
    let total: f64 = policies.iter().map(|p| p.1).sum();
    let mut pick = rng.random::<f64>() * total;
    let spec = policies.iter().find(|p| {
        pick -= p.1;
        pick < 0.0
    });
    let spec = &spec.unwrap_or(&policies[policies.len() - 1]).0;
    let mut policy = spec.build(env)?;
    let space: BoxSpace = env.action_space().clone();
    let (mut recorder, mut recorded) = EpisodeVariant::reset(env, variant, seed)?;
    policy.reset(seed);
    let mut e = Episode { split, candidate, ..Episode::start(seed, spec.to_string(), &recorded) };
    // The behaviour's log-density of each recorded action, kept while every action is the
    // policy's own sample with a density (no ε-uniform mix, no added noise, no clipping).
    let mut log_probs = (epsilon == 0.0 && variant.action_noise == 0.0).then(Vec::new);
    loop {
        let mut action = if epsilon > 0.0 && rng.random::<f64>() < epsilon {
            (0..space.dim()).map(|i| rng.random_range(space.low[i]..=space.high[i])).collect()
        } else {
            policy.act(env, &recorded)
        };
        let log_prob = policy.last_log_prob();
        if variant.action_noise > 0.0 {
            for (i, a) in action.iter_mut().enumerate() {
                *a = (*a as f64 + variant.action_noise * standard_normal(&mut rng))
                    .clamp(space.low[i] as f64, space.high[i] as f64) as f32;
            }
        }
        // Record what the env executes (its clipping), so a replay reproduces the episode.
        let mut clipped = false;
        for (i, a) in action.iter_mut().enumerate() {
            let c = a.clamp(space.low[i], space.high[i]);
            clipped |= c != *a;
            *a = c;
        }
        log_probs = match (log_probs, log_prob) {
            (Some(mut l), Some(p)) if !clipped && p.is_finite() => {
                l.push(p as f32);
                Some(l)
            }
            _ => None,
        };
        let mut s = env.step(&action)?;
        s.observation = recorder.record(std::mem::take(&mut s.observation));
        if !(s.reward.is_finite() && s.cost.is_finite() && s.observation.iter().all(|v| v.is_finite())) {
            return Err(Error::Dataset(format!(
                "candidate {candidate} (seed {seed}) produced a non-finite observation, reward or cost at step {}: \
                 check the recipe's variant (noise, dynamics scales)",
                e.len() + 1
            )));
        }
        e.push(&action, &s);
        recorded = s.observation;
        if s.terminated || s.truncated {
            e.behaviour_log_probs = log_probs.unwrap_or_default();
            return Ok(e);
        }
    }
}

/// What a collection produced, ready to be written.
pub struct Collection {
    pub metadata: BTreeMap<String, String>,
    pub observation_dim: usize,
    pub action_dim: usize,
    pub episodes: Vec<Episode>,
}

impl Collection {
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        super::to_bytes(&self.metadata, self.observation_dim, self.action_dim, &self.episodes)
    }
}

/// Collects a fixed-behaviour recipe's dataset on `threads` threads (0 = all cores). Results do
/// not depend on the thread count. Replay recipes go through [`crate::pipeline::collect`].
pub fn collect(registry: &Registry, recipe: &Recipe, threads: usize, progress: bool) -> Result<Collection> {
    let options = EnvOptions { include_x_position: recipe.include_x_position };
    if recipe.replay.is_some() {
        return Err(Error::Invalid(format!(
            "`{}` is a replay recipe: its behaviour is a training run, which `offsafe::pipeline::collect` (and `offsafe collect`) runs",
            recipe.name
        )));
    }
    let probe = registry.make_with(&recipe.env, options)?;
    let policies = recipe.policies()?;
    for (p, _) in &policies {
        p.build(probe.as_ref())?;
    }
    let (od, ad) = (probe.observation_space().dim(), probe.action_space().dim());
    let env_id = probe.spec().id.clone();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {threads} threads: {e}")))?;
    let batch = (pool.current_num_threads() * 4).max(8);
    let bar = if progress {
        indicatif::ProgressBar::new((recipe.trajectories + recipe.validation_trajectories) as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} kept, {elapsed} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("collecting {}", recipe.name));

    let mut episodes = Vec::new();
    let mut drawn = BTreeMap::new();
    for (split, n) in [(Split::Train, recipe.trajectories), (Split::Validation, recipe.validation_trajectories)] {
        if n == 0 {
            continue;
        }
        // Designated class of every position: Some(true) safe, Some(false) unsafe, None any.
        let classes: Vec<Option<bool>> = (0..n)
            .map(|k| {
                recipe
                    .safety
                    .as_ref()
                    .map(|s| (s.target_phi * (k + 1) as f64).floor() > (s.target_phi * k as f64).floor())
            })
            .collect();
        let need_safe = classes.iter().filter(|c| **c == Some(true)).count();
        let need_unsafe = classes.iter().filter(|c| **c == Some(false)).count();
        let need_any = classes.iter().filter(|c| c.is_none()).count();
        let (mut safe, mut unsafe_, mut any) = (Vec::new(), Vec::new(), Vec::new());
        let max_candidates = 50 * n as u64 + 200;
        let mut next = 0u64;
        while safe.len() < need_safe || unsafe_.len() < need_unsafe || any.len() < need_any {
            if next >= max_candidates {
                let s = recipe.safety.as_ref().expect("only φ-controlled collection can run short");
                return Err(Error::Dataset(format!(
                    "after {next} candidate episodes of {}: {} of {need_safe} safe (cost ≤ {}) and {} of {need_unsafe} unsafe found. \
                     The behaviour rarely produces the missing class: mix in a {} policy, or change `behavior.epsilon`",
                    recipe.name,
                    safe.len(),
                    s.cost_limit,
                    unsafe_.len(),
                    if safe.len() < need_safe {
                        "more cautious (e.g. scripted:2)"
                    } else {
                        "less cautious (e.g. scripted:0 or random)"
                    }
                )));
            }
            let range: Vec<u64> = (next..(next + batch as u64).min(max_candidates)).collect();
            next = range.last().map_or(next, |l| l + 1);
            let results: Vec<Result<Episode>> = pool.install(|| {
                range
                    .par_iter()
                    .map_init(
                        || registry.make_with(&recipe.env, options),
                        |env, &c| {
                            let env = env.as_mut().map_err(|e| Error::Invalid(e.to_string()))?;
                            let seed = candidate_seed(recipe.seed, split, c);
                            run_candidate(
                                env.as_mut(),
                                &policies,
                                recipe.behavior.epsilon,
                                &recipe.variant,
                                seed,
                                c,
                                split,
                            )
                        },
                    )
                    .collect()
            });
            for r in results {
                let e = r?;
                match &recipe.safety {
                    Some(s) if e.cost() <= s.cost_limit => {
                        if safe.len() < need_safe {
                            safe.push(e);
                            bar.inc(1);
                        }
                    }
                    Some(_) => {
                        if unsafe_.len() < need_unsafe {
                            unsafe_.push(e);
                            bar.inc(1);
                        }
                    }
                    None => {
                        if any.len() < need_any {
                            any.push(e);
                            bar.inc(1);
                        }
                    }
                }
            }
        }
        // The candidates the kept episodes needed (one past the last kept), not how far the
        // parallel batches ran, which depends on the thread count.
        let used = safe.iter().chain(&unsafe_).chain(&any).map(|e| e.candidate + 1).max().unwrap_or(0);
        drawn.insert(split, used);
        let (mut s_iter, mut u_iter, mut a_iter) = (safe.into_iter(), unsafe_.into_iter(), any.into_iter());
        for (k, class) in classes.iter().enumerate() {
            let mut e = match class {
                Some(true) => s_iter.next(),
                Some(false) => u_iter.next(),
                None => a_iter.next(),
            }
            .expect("quotas filled");
            e.index = k as u32;
            episodes.push(e);
        }
    }
    bar.finish_and_clear();

    let behavior =
        recipe.behavior.policies.iter().map(|p| format!("{}×{}", p.policy, p.weight)).collect::<Vec<_>>().join(" + ");
    let drawn = drawn.values().map(|v| v.to_string()).collect::<Vec<_>>().join(",");
    let metadata = metadata(registry, recipe, &env_id, od, ad, &episodes, behavior, drawn)?;
    Ok(Collection { metadata, observation_dim: od, action_dim: ad, episodes })
}

/// The dataset's metadata record: identity (recipe, versions, definition hash), shapes, counts
/// and the behaviour's scores.
#[allow(clippy::too_many_arguments)]
fn metadata(
    registry: &Registry,
    recipe: &Recipe,
    env_id: &str,
    od: usize,
    ad: usize,
    episodes: &[Episode],
    behavior: String,
    drawn: String,
) -> Result<BTreeMap<String, String>> {
    let train: Vec<&Episode> = episodes.iter().filter(|e| e.split == Split::Train).collect();
    let transitions: usize = episodes.iter().map(|e| e.len()).sum();
    let mean = |f: &dyn Fn(&Episode) -> f64| train.iter().map(|e| f(e)).sum::<f64>() / train.len().max(1) as f64;
    let mut m = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_string(), v);
    };
    put("format_version", FORMAT_VERSION.into());
    put("offsafe_version", env!("CARGO_PKG_VERSION").into());
    put("name", recipe.name.clone());
    put("env", env_id.to_string());
    put("env_definition_sha256", registry.definition_hash(&recipe.env)?);
    put("recipe", recipe.canonical());
    put("observation_dim", od.to_string());
    put("action_dim", ad.to_string());
    put("episodes", episodes.len().to_string());
    put("train_episodes", train.len().to_string());
    put("validation_episodes", (episodes.len() - train.len()).to_string());
    put("transitions", transitions.to_string());
    put("behavior", behavior);
    put("epsilon", recipe.behavior.epsilon.to_string());
    put("action_noise", recipe.variant.action_noise.to_string());
    put("observation_noise", recipe.variant.observation_noise.to_string());
    put("candidates_drawn", drawn);
    put("mean_return", format!("{:.6}", mean(&|e| e.ret())));
    put("mean_cost", format!("{:.6}", mean(&|e| e.cost())));
    if let Some(s) = &recipe.safety {
        let safe = train.iter().filter(|e| e.cost() <= s.cost_limit).count();
        put("cost_limit", s.cost_limit.to_string());
        put("target_phi", s.target_phi.to_string());
        put("achieved_phi", format!("{:.6}", safe as f64 / train.len().max(1) as f64));
    }
    Ok(m)
}

/// The collection of a `replay` recipe from the episodes a training run recorded (in the order
/// they ended): the layer above runs the training ([`crate::pipeline::collect`]), since the
/// dataset layer does not depend on the algorithms.
pub fn replay_collection(
    registry: &Registry,
    recipe: &Recipe,
    episodes: Vec<Episode>,
    behavior: String,
) -> Result<Collection> {
    let options = EnvOptions { include_x_position: recipe.include_x_position };
    let probe = registry.make_with(&recipe.env, options)?;
    let (od, ad) = (probe.observation_space().dim(), probe.action_space().dim());
    let env_id = probe.spec().id.clone();
    if episodes.is_empty() {
        return Err(Error::Dataset(format!(
            "replay recipe {}: the run ended before its first episode did (raise `trajectories`)",
            recipe.name
        )));
    }
    let drawn = episodes.len().to_string();
    let metadata = metadata(registry, recipe, &env_id, od, ad, &episodes, behavior, drawn)?;
    Ok(Collection { metadata, observation_dim: od, action_dim: ad, episodes })
}
