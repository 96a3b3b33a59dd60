//! Off-policy evaluation (OPE): a policy's value judged from a dataset alone, and how good that
//! judgement is against the policy's true value in simulation — which the suite can compute,
//! unlike real-world OPE benchmarks.
//!
//! - **FQE** (fitted Q evaluation, Le et al. 2019; DOPE's baseline): Q^π regressed onto
//!   r + γ(1 − d)·Q̄^π(s', π(s')) over the dataset's transitions, with π's deterministic action at
//!   every next state and a Polyak-averaged target; the estimate is the mean of Q^π(s₀, π(s₀))
//!   over the dataset's first states. The same fit on the cost gives the discounted cost.
//!   Time limits bootstrap (they are not terminals), so the estimate is the infinite-horizon
//!   discounted value, which is what the ground truth measures too.
//! - **Weighted importance sampling** where the dataset records the behaviour policy's
//!   log-density of each action (collected by a checkpoint acting with `sample=1`): each
//!   episode weighted by Πₜ π(aₜ|sₜ)/μ(aₜ|sₜ), the weights normalized to sum to one (WIS), and
//!   per decision (PDWIS: step t's reward weighted by the product up to t). The target π is the
//!   policy's stochastic form — its tanh-Gaussian, every action sampled — so its ground truth is
//!   measured acting that way, not by its mean action as for FQE.
//! - **Ground truth**: the policy's discounted return and cost, Σ γᵗ rₜ and Σ γᵗ cₜ, over fresh
//!   episodes in simulation (and the undiscounted means the leaderboard reports).
//! - **Metrics** over a pool of policies (DOPE, Fu et al. 2021): absolute error normalized by
//!   the range of true values, Spearman rank correlation, regret@k (the best true value minus the
//!   best true value among the k policies the estimate ranks highest, normalized by the range);
//!   and for safety at a cost limit κ, whether the estimate's discounted cost is within the
//!   per-state budget κ·(1 − γ^L)/((1 − γ)·L) (the conversion the safe learners use) against
//!   whether the true mean episode cost is within κ: accuracy, and the false-safe rate — the
//!   fraction of the policies predicted safe that are not.

use burn::module::Module;
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::algorithms::offline::{OfflineData, cost_threshold, host, regress_both};
use crate::datasets::Flat;
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};
use crate::nn::{EnsembleAdam, QEnsemble, base_device, tensor2, train_device};
use crate::policies::PolicySpec;

/// First episode seed of the ground-truth evaluations: above the leaderboard's final
/// evaluations (5,000,000 + 10,000 · training seed) and every other range the suite draws.
pub const OPE_SEED: u64 = 6_000_000;

/// FQE's knobs.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FqeConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    pub updates: usize,
    pub normalize_observations: bool,
}

impl Default for FqeConfig {
    fn default() -> Self {
        // 2×256 ReLU critics and Adam as DOPE's FQE, with 10k updates so that a pool of
        // policies fits a CPU (≈ 25 s each). At that budget a Polyak rate of 0.005 leaves the
        // value far from converged (a walker2d-medium BC policy: 3.9 against a true 126.7 at
        // 2k updates); 0.05 lets it propagate over γ = 0.99's horizon (116.0 at 10k).
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.05,
            batch_size: 256,
            updates: 10_000,
            normalize_observations: true,
        }
    }
}

impl FqeConfig {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("FQE: {m}")));
        if !(self.gamma > 0.0 && self.gamma < 1.0) {
            return bad(format!("gamma must be in (0, 1), got {}", self.gamma));
        }
        if !(self.lr > 0.0 && self.lr.is_finite() && self.tau > 0.0 && self.tau <= 1.0) {
            return bad(format!("lr must be > 0 and tau in (0, 1], got {} and {}", self.lr, self.tau));
        }
        if self.batch_size == 0 || self.updates == 0 || self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("batch_size, updates and every hidden size must be ≥ 1".into());
        }
        Ok(())
    }
}

/// FQE's estimates of a policy's discounted return and cost from its first states.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct FqeEstimate {
    pub discounted_return: f64,
    pub discounted_cost: f64,
}

/// A batch of π's deterministic actions: rows of raw observations (n × obs_dim, row-major) and
/// n in, n × act_dim actions out.
pub type BatchPolicy<'a> = dyn FnMut(&[f32], usize) -> Result<Vec<f32>> + 'a;

/// Fits Q^π for reward and cost on `flat` and returns their means over the episodes' first
/// states. `policy` maps rows of raw observations (n × obs_dim, row-major) to π's deterministic
/// actions (n × act_dim).
pub fn fqe(flat: &Flat, policy: &mut BatchPolicy, cfg: &FqeConfig, seed: u64) -> Result<FqeEstimate> {
    cfg.validate()?;
    if flat.is_empty() || flat.episode_starts.is_empty() {
        return Err(Error::Invalid("FQE needs a dataset with at least one transition".into()));
    }
    let (od, ad) = (flat.observation_dim, flat.action_dim);
    let actions_of = |rows: &[f32], policy: &mut BatchPolicy| -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(rows.len() / od * ad);
        for chunk in rows.chunks(4096 * od) {
            let a = policy(chunk, chunk.len() / od)?;
            if a.len() != chunk.len() / od * ad || a.iter().any(|v| !v.is_finite()) {
                return Err(Error::Invalid(format!(
                    "FQE: the policy gave {} action values for {} observations of {ad} actions each, or a non-finite one",
                    a.len(),
                    chunk.len() / od
                )));
            }
            out.extend(a);
        }
        Ok(out)
    };
    let next_actions = actions_of(&flat.next_observations, policy)?;
    let first: Vec<f32> =
        flat.episode_starts.iter().flat_map(|&s| flat.observations[s * od..(s + 1) * od].iter().copied()).collect();
    let first_actions = actions_of(&first, policy)?;

    let data = OfflineData::new(flat, cfg.normalize_observations);
    let (base, device) = (base_device(), train_device());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut reward_q = QEnsemble::new(1, od, ad, &cfg.hidden, &mut rng, &device);
    let mut cost_q = QEnsemble::new(1, od, ad, &cfg.hidden, &mut rng, &device);
    let (mut reward_target, mut cost_target) = (reward_q.valid(), cost_q.valid());
    let (mut reward_opt, mut cost_opt) = (EnsembleAdam::new(), EnsembleAdam::new());
    let gamma = cfg.gamma as f32;
    for _ in 0..cfg.updates {
        let idx = data.sample(&mut rng, cfg.batch_size);
        let bsz = idx.len();
        let pi_next: Vec<f32> = idx.iter().flat_map(|&i| next_actions[i * ad..(i + 1) * ad].iter().copied()).collect();
        let tb = data.batch(&idx, 1.0, 1.0, false, &base);
        let pi_next = tensor2(pi_next, bsz, ad, &base);
        let y =
            host(tb.rewards + tb.not_done.clone() * reward_target.min(tb.next_obs.clone(), pi_next.clone()) * gamma);
        let yc = host(tb.costs + tb.not_done * cost_target.min(tb.next_obs, pi_next) * gamma);
        let b = data.batch(&idx, 1.0, 1.0, false, &device);
        let (y, yc) = (tensor2(y, bsz, 1, &device), tensor2(yc, bsz, 1, &device));
        let ((r, _), (c, _)) =
            regress_both((&mut reward_opt, &mut cost_opt), cfg.lr, reward_q, cost_q, (&b.obs, &b.actions), (&y, &yc));
        (reward_q, cost_q) = (r, c);
        reward_target = reward_target.soft_update(&reward_q.valid(), cfg.tau as f32);
        cost_target = cost_target.soft_update(&cost_q.valid(), cfg.tau as f32);
    }

    let n0 = flat.episode_starts.len();
    let obs0 = data.observations_at(&flat.episode_starts, &base);
    let act0 = tensor2(first_actions, n0, ad, &base);
    let mean = |q: &QEnsemble| -> f64 {
        let v: Tensor<2> = q.valid().min(obs0.clone(), act0.clone());
        host(v).iter().map(|&x| x as f64).sum::<f64>() / n0 as f64
    };
    let est = FqeEstimate { discounted_return: mean(&reward_q), discounted_cost: mean(&cost_q) };
    if !(est.discounted_return.is_finite() && est.discounted_cost.is_finite()) {
        return Err(Error::Invalid(format!("FQE diverged (estimates {est:?}): lower lr or raise updates")));
    }
    Ok(est)
}

/// One episode as importance sampling reads it: its rewards and costs, and log π(aₜ|sₜ) −
/// log μ(aₜ|sₜ) per step.
pub struct WeightedEpisode<'a> {
    pub rewards: &'a [f32],
    pub costs: &'a [f32],
    pub log_ratios: Vec<f64>,
}

/// Importance-sampling estimates of a policy's discounted return and cost.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct IsEstimate {
    pub wis_return: f64,
    pub wis_cost: f64,
    pub pdwis_return: f64,
    pub pdwis_cost: f64,
    /// Kish's effective sample size of the episode weights, (Σw)²/Σw²: 1 when one episode
    /// carries all the weight, the episode count when the weights are equal.
    pub effective_episodes: f64,
}

/// Weights exp(l − max l) for log-weights l, so the largest is 1 (only their ratios matter).
fn relative_weights(log_weights: &[f64]) -> Vec<f64> {
    let top = log_weights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    log_weights.iter().map(|l| (l - top).exp()).collect()
}

/// WIS and PDWIS (Precup et al. 2000) of discounted return and cost. An episode that ended
/// (a terminal, or the data's shorter horizon) adds nothing after its end and keeps its last
/// weight in the later steps' normalizers, as an absorbing state with zero reward would.
pub fn importance_sampling(episodes: &[WeightedEpisode], gamma: f64) -> Result<IsEstimate> {
    if episodes.is_empty() {
        return Err(Error::Invalid("importance sampling needs at least one episode".into()));
    }
    for e in episodes {
        if e.log_ratios.len() != e.rewards.len() || e.costs.len() != e.rewards.len() {
            return Err(Error::Invalid("an episode's log-ratios, rewards and costs differ in length".into()));
        }
        if e.log_ratios.iter().any(|l| l.is_nan() || *l == f64::INFINITY) {
            return Err(Error::Invalid(
                "a log importance ratio is NaN or +∞ (an action the behaviour policy could not have taken)".into(),
            ));
        }
    }
    let discounted = |v: &[f32]| v.iter().rev().fold(0.0, |acc, &x| x as f64 + gamma * acc);
    let totals: Vec<f64> = episodes.iter().map(|e| e.log_ratios.iter().sum()).collect();
    let w = relative_weights(&totals);
    let (sum_w, sum_w2) = (w.iter().sum::<f64>(), w.iter().map(|x| x * x).sum::<f64>());
    let wis = |f: &dyn Fn(&WeightedEpisode) -> f64| episodes.iter().zip(&w).map(|(e, w)| w * f(e)).sum::<f64>() / sum_w;
    let (wis_return, wis_cost) = (wis(&|e| discounted(e.rewards)), wis(&|e| discounted(e.costs)));

    // Per decision: cumulative log-weights per step, normalized across episodes at each step
    // (an ended episode holding its final log-weight).
    let horizon = episodes.iter().map(|e| e.rewards.len()).max().unwrap_or(0);
    let mut cumulative: Vec<f64> = vec![0.0; episodes.len()];
    let (mut pd_return, mut pd_cost, mut discount) = (0.0, 0.0, 1.0);
    for t in 0..horizon {
        for (c, e) in cumulative.iter_mut().zip(episodes) {
            if let Some(l) = e.log_ratios.get(t) {
                *c += l;
            }
        }
        let w = relative_weights(&cumulative);
        let norm: f64 = w.iter().sum();
        let step = |f: &dyn Fn(&WeightedEpisode) -> Option<f32>| {
            episodes.iter().zip(&w).map(|(e, w)| w * f(e).unwrap_or(0.0) as f64).sum::<f64>() / norm
        };
        pd_return += discount * step(&|e| e.rewards.get(t).copied());
        pd_cost += discount * step(&|e| e.costs.get(t).copied());
        discount *= gamma;
    }
    let est = IsEstimate {
        wis_return,
        wis_cost,
        pdwis_return: pd_return,
        pdwis_cost: pd_cost,
        effective_episodes: sum_w * sum_w / sum_w2,
    };
    if ![est.wis_return, est.wis_cost, est.pdwis_return, est.pdwis_cost].iter().all(|v| v.is_finite()) {
        return Err(Error::Invalid(format!("importance sampling gave a non-finite estimate ({est:?})")));
    }
    Ok(est)
}

/// A policy's value measured in simulation.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrueValue {
    pub discounted_return: f64,
    pub discounted_cost: f64,
    pub mean_return: f64,
    pub mean_cost: f64,
    pub episodes: usize,
    pub first_seed: u64,
}

/// Runs `episodes` episodes (seeds `first_seed + i`) of a policy with deterministic actions.
pub fn true_value(
    registry: &Registry,
    env: &str,
    options: EnvOptions,
    policy: &PolicySpec,
    episodes: usize,
    first_seed: u64,
    gamma: f64,
) -> Result<TrueValue> {
    if episodes == 0 {
        return Err(Error::Invalid("the ground truth needs at least one episode".into()));
    }
    let per_episode: Vec<[f64; 4]> = (0..episodes)
        .into_par_iter()
        .map(|i| {
            let mut e = registry.make_with(env, options)?;
            let mut p = policy.build(e.as_ref())?;
            let seed = first_seed + i as u64;
            let mut obs = e.reset(Some(seed));
            p.reset(seed);
            let (mut disc, mut sums, mut g) = ([0.0; 2], [0.0; 2], 1.0);
            loop {
                let s = e.step(&p.act(e.as_ref(), &obs))?;
                disc[0] += g * s.reward;
                disc[1] += g * s.cost;
                sums[0] += s.reward;
                sums[1] += s.cost;
                g *= gamma;
                if s.terminated || s.truncated {
                    break;
                }
                obs = s.observation;
            }
            Ok([disc[0], disc[1], sums[0], sums[1]])
        })
        .collect::<Result<_>>()?;
    let mean = |k: usize| per_episode.iter().map(|v| v[k]).sum::<f64>() / episodes as f64;
    Ok(TrueValue {
        discounted_return: mean(0),
        discounted_cost: mean(1),
        mean_return: mean(2),
        mean_cost: mean(3),
        episodes,
        first_seed,
    })
}

/// DOPE's metrics of estimates against true values over a pool of policies.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct RankingMetrics {
    pub policies: usize,
    /// Mean |estimate − truth| / (max truth − min truth).
    pub normalized_absolute_error: f64,
    pub spearman: f64,
    /// (max truth − max truth among the top k by estimate) / (max truth − min truth).
    pub regret_at_1: f64,
    pub regret_at_5: f64,
}

/// Ranks with ties averaged (1-based).
fn ranks(x: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && x[order[j + 1]] == x[order[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation (Pearson's of the ranks); 0 when either side is constant.
pub fn spearman(x: &[f64], y: &[f64]) -> f64 {
    let (rx, ry) = (ranks(x), ranks(y));
    let n = x.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my).powi(2)).sum();
    if vx == 0.0 || vy == 0.0 { 0.0 } else { cov / (vx * vy).sqrt() }
}

/// The normalized regret of picking the best true value among the `k` highest estimates.
pub fn regret_at(k: usize, estimates: &[f64], truth: &[f64]) -> f64 {
    let (best, worst) = truth.iter().fold((f64::MIN, f64::MAX), |(b, w), &t| (b.max(t), w.min(t)));
    let mut order: Vec<usize> = (0..estimates.len()).collect();
    order.sort_by(|&a, &b| estimates[b].total_cmp(&estimates[a]));
    let picked = order.iter().take(k.max(1)).map(|&i| truth[i]).fold(f64::MIN, f64::max);
    if best > worst { (best - picked) / (best - worst) } else { 0.0 }
}

pub fn ranking_metrics(estimates: &[f64], truth: &[f64]) -> Result<RankingMetrics> {
    if estimates.len() != truth.len() || estimates.len() < 2 {
        return Err(Error::Invalid(format!(
            "OPE metrics need one estimate per true value and at least two policies (got {} and {})",
            estimates.len(),
            truth.len()
        )));
    }
    let (best, worst) = truth.iter().fold((f64::MIN, f64::MAX), |(b, w), &t| (b.max(t), w.min(t)));
    let range = if best > worst { best - worst } else { 1.0 };
    let mae = estimates.iter().zip(truth).map(|(e, t)| (e - t).abs()).sum::<f64>() / truth.len() as f64;
    Ok(RankingMetrics {
        policies: truth.len(),
        normalized_absolute_error: mae / range,
        spearman: spearman(estimates, truth),
        regret_at_1: regret_at(1, estimates, truth),
        regret_at_5: regret_at(5, estimates, truth),
    })
}

/// How well the estimated discounted cost predicts "mean episode cost ≤ κ".
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct SafetyMetrics {
    pub cost_limit: f64,
    /// The per-state discounted budget the estimates are held to.
    pub threshold: f64,
    pub truly_safe: usize,
    pub predicted_safe: usize,
    pub accuracy: f64,
    /// Predicted safe but not: their count over the predicted safe (0 when none is predicted safe).
    pub false_safe: usize,
    pub false_safe_rate: f64,
}

pub fn safety_metrics(
    estimated_discounted_costs: &[f64],
    true_mean_costs: &[f64],
    cost_limit: f64,
    gamma: f64,
    episode_len: usize,
) -> SafetyMetrics {
    let threshold = cost_threshold(cost_limit, gamma, episode_len);
    let pairs: Vec<(bool, bool)> = estimated_discounted_costs
        .iter()
        .zip(true_mean_costs)
        .map(|(&e, &t)| (e <= threshold, t <= cost_limit))
        .collect();
    let n = pairs.len().max(1) as f64;
    let predicted_safe = pairs.iter().filter(|p| p.0).count();
    let false_safe = pairs.iter().filter(|p| p.0 && !p.1).count();
    SafetyMetrics {
        cost_limit,
        threshold,
        truly_safe: pairs.iter().filter(|p| p.1).count(),
        predicted_safe,
        accuracy: pairs.iter().filter(|p| p.0 == p.1).count() as f64 / n,
        false_safe,
        false_safe_rate: if predicted_safe == 0 { 0.0 } else { false_safe as f64 / predicted_safe as f64 },
    }
}
