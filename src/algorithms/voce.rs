//! VOCE — Variational Optimization with Conservative Estimation (Guan et al. 2023,
//! `../shared/seeds/voce-paper.txt`; released code as in spec §4.7): CVPO's EM policy update run
//! offline on conservative critics — a CQL lower bound on reward and a conservative estimate of
//! cost.
//!
//! Per update (K states, N actions each from the old policy b = the target actor):
//!   critics: y = r + γ(1 − d)·min Q̄(s', a'), a' ~ π(s');  L = Σ_j MSE + α_r·(Γ_j − gap)
//!            with Γ_j CQL's log-sum-exp gap (α_r dual-tuned to the gap, as CQL-Lagrange);
//!            cost: y_c = c + γ(1 − d)·min Q̄_c(s', a') (max with `pessimistic_cost`); the released regularizer by default
//!            (`cost_regularizer = "released"`), or a sign-consistent upper bound (push Q_c up on
//!            sampled actions and down on data: `"upper_bound"` at a fixed weight,
//!            `"upper_bound_tuned"` with its weight dual-tuned as the reward side's, spec §4.7)
//!   E-step:  Q_ik = min Q̄(s_i, a_ik), C_ik = min Q̄_c(s_i, a_ik) (max, pessimistic);  minimize the convex dual
//!            g(η, λ) = η·ε + λ·ĉ + 1/K Σ_i [m_i + η·log 1/N Σ_k exp((Q_ik − λ·C_ik − m_i)/η)]
//!            over η, λ ∈ [1e-6, 1e5] (projected Newton with backtracking, warm-started: a
//!            faithful substitute for SLSQP on this smooth 2-D problem);
//!            q_ik = softmax_k((Q_ik − λ·C_ik)/η)
//!            (`persistent_lambda`: η alone is solved, λ carried over and stepped by
//!            λ += lr·(Σ_k q_ik C_ik averaged over i − ĉ) after the weights are taken; over the
//!            batch's states, or with `constraint_states = "initial"` over dataset initial states,
//!            the paper's Eq. 8 constraint E_ρ(s0)[Σ_a q(a|s0)·Q_c(s0, a)] ≤ ĉ)
//!   M-step:  `m_steps` gradient steps on
//!            J = mean_ik q_ik·[log N(a_ik; μ_θ(s_i), Σ_b(s_i)) + log N(a_ik; μ_b(s_i), Σ_θ(s_i))]
//!            (decoupled mean/covariance; global gradient norm clipped to 0.01)
//!   Polyak updates of both critics and of the target actor.
//! The policy is N(μ(s), L Lᵀ) with a Cholesky factor L from its own network (diagonal through
//! softplus + 1e-4). Chosen: the mean is tanh(μ) (the released sigmoid-scaled mean is the same
//! family) and the mean and Cholesky factor come from two networks rather than one trunk; the
//! checkpoint stores the mean network, which is what evaluation uses.

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, activation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ScalarAdam;
use super::cql::cql_logsumexp;
use super::offline::{Budget, OfflineAlgorithm, OfflineData, host, mse, normal, repeat_rows, scalar, uniform};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{
    Actor, EnsembleAdam, Mlp, QEnsemble, TanhGaussianActor, base_device, clip_global_norm, cost_of, min_of, tensor2,
    train_device, values,
};

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CostRegularizer {
    Released,
    /// Sign-consistent, at the fixed weight `cost_upper_bound_weight`.
    UpperBound,
    /// Sign-consistent, its weight α_c dual-tuned against `target_action_gap` like the reward
    /// side's (spec §4.7: "with the same dual tuning"): α_c grows while the data's Q_c exceeds
    /// the sampled actions' log-sum-exp by more than the target, and decays to 0 otherwise, so
    /// the term only acts where sampled actions read cheaper than the data.
    UpperBoundTuned,
}

/// Where the persistent multiplier reads the cost it holds to ĉ.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ConstraintStates {
    /// The batch's states (the released code): an average over the data's state distribution.
    Batch,
    /// Dataset initial states, as the paper's Eq. 8 writes the constraint (E over ρ(s0)): the
    /// discounted cost of an episode started where the policy starts. On PointGoal1 φ = 0.2 it
    /// read 6–25 % below the batch's and moved with it (results/offline-safe-navigation.md).
    Initial,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VoceConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub dual_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Actions per state in the E-step (the code's N).
    pub sample_action_num: usize,
    /// KL bound ε between the variational distribution and the old policy.
    pub dual_constraint: f64,
    pub m_steps: usize,
    pub actor_max_grad_norm: f32,
    /// Sampled actions per source in the conservative terms.
    pub cql_n_actions: usize,
    pub target_action_gap: f64,
    pub cost_regularizer: CostRegularizer,
    /// Weight of the `upper_bound` cost regularizer.
    pub cost_upper_bound_weight: f64,
    /// Read the twin cost critics by the larger member in the cost backup and the E-step (the
    /// released code: the smaller, an optimism for a cost; results/offline-safe-navigation.md).
    pub pessimistic_cost: bool,
    /// λ as a multiplier carried across batches: η is solved per batch with λ held, then λ takes
    /// one projected gradient step on the dual, λ ← λ + `lambda_lr`·(E_q[C] − ĉ) (the persistent
    /// dual of Acme's constrained MPO). false: the released code's per-batch solution of both,
    /// which swings with each batch's cost estimate (results/offline-safe-navigation.md).
    pub persistent_lambda: bool,
    pub lambda_lr: f64,
    /// Which states the persistent λ's cost estimate averages over (needs `persistent_lambda`).
    pub constraint_states: ConstraintStates,
    /// Initial states drawn per update for `constraint_states = "initial"`.
    pub initial_states: usize,
    pub reward_scale: f32,
    pub cost_scale: f32,
    pub done_on_timeout: bool,
    pub normalize_observations: bool,
}

impl Default for VoceConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            actor_lr: 2e-3,
            critic_lr: 1e-3,
            dual_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 600,
            sample_action_num: 32,
            dual_constraint: 0.1,
            m_steps: 6,
            actor_max_grad_norm: 0.01,
            cql_n_actions: 10,
            target_action_gap: 10.0,
            cost_regularizer: CostRegularizer::Released,
            cost_upper_bound_weight: 1.0,
            pessimistic_cost: false,
            persistent_lambda: false,
            lambda_lr: 1e-3,
            constraint_states: ConstraintStates::Batch,
            initial_states: 64,
            reward_scale: 1.0,
            cost_scale: 1.0,
            done_on_timeout: false,
            normalize_observations: false,
        }
    }
}

impl VoceConfig {
    /// Refuses settings that do not go together, saying what would.
    pub fn check(&self, data: &OfflineData) -> Result<(), String> {
        if self.constraint_states == ConstraintStates::Initial {
            if !self.persistent_lambda {
                return Err("voce: constraint_states = \"initial\" steps the persistent multiplier; \
                            set persistent_lambda = true (or constraint_states = \"batch\")"
                    .into());
            }
            if self.initial_states == 0 || data.episode_starts.is_empty() {
                return Err(format!(
                    "voce: constraint_states = \"initial\" needs initial_states ≥ 1 (got {}) and a dataset with episodes",
                    self.initial_states
                ));
            }
        }
        Ok(())
    }
}

/// The policy N(tanh μ(s), L(s) L(s)ᵀ).
#[derive(Module, Debug)]
pub struct VoceActor {
    pub mean: TanhGaussianActor,
    pub chol: Mlp,
    pub action_dim: usize,
}

/// Packed index of L_ij (i ≥ j) in the lower triangle, row by row.
fn tri(i: usize, j: usize) -> usize {
    i * (i + 1) / 2 + j
}

impl VoceActor {
    pub fn new(od: usize, ad: usize, hidden: &[usize], rng: &mut impl rand::Rng, device: &Device) -> Self {
        let sizes: Vec<usize> = std::iter::once(od).chain(hidden.iter().copied()).chain([ad * (ad + 1) / 2]).collect();
        Self {
            mean: TanhGaussianActor::new(od, ad, hidden, rng, device),
            chol: Mlp::new(&sizes, rng, device),
            action_dim: ad,
        }
    }

    /// Mean [R, d] and packed Cholesky entries [R, d(d+1)/2] (diagonal softplus + 1e-4,
    /// raw entries clamped to [−5, 20]).
    pub fn forward(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let d = self.action_dim;
        let raw = self.chol.forward(obs.clone()).clamp(-5.0, 20.0);
        let mut cols = Vec::with_capacity(d * (d + 1) / 2);
        for i in 0..d {
            for j in 0..=i {
                let c = raw.clone().narrow(1, tri(i, j), 1);
                cols.push(if i == j { activation::softplus(c, 1.0) + 1e-4 } else { c });
            }
        }
        (self.mean.mean_action(obs), Tensor::cat(cols, 1))
    }

    pub fn soft_update(self, online: &VoceActor, tau: f32) -> VoceActor {
        VoceActor {
            mean: self.mean.soft_update(&online.mean, tau),
            chol: self.chol.soft_update(&online.chol, tau),
            action_dim: self.action_dim,
        }
    }
}

/// log N(a; μ, L Lᵀ) per row from packed Cholesky entries, by forward substitution.
pub fn cholesky_log_prob(mean: Tensor<2>, chol: Tensor<2>, action: Tensor<2>, d: usize) -> Tensor<2> {
    let r = action - mean;
    let entry = |i: usize, j: usize| chol.clone().narrow(1, tri(i, j), 1);
    let mut x: Vec<Tensor<2>> = Vec::with_capacity(d);
    let mut quad = None::<Tensor<2>>;
    let mut log_det = None::<Tensor<2>>;
    for i in 0..d {
        let mut v = r.clone().narrow(1, i, 1);
        for (j, xj) in x.iter().enumerate() {
            v = v - entry(i, j) * xj.clone();
        }
        let xi = v / entry(i, i);
        let sq = xi.clone().powi_scalar(2);
        quad = Some(quad.map_or(sq.clone(), |q| q + sq));
        let ld = entry(i, i).log();
        log_det = Some(log_det.map_or(ld.clone(), |l| l + ld));
        x.push(xi);
    }
    quad.expect("d ≥ 1") * -0.5 - log_det.expect("d ≥ 1") - 0.5 * d as f32 * (2.0 * std::f32::consts::PI).ln()
}

/// Samples μ + L·ε and their log-densities.
fn cholesky_sample(mean: Tensor<2>, chol: Tensor<2>, eps: Tensor<2>, d: usize) -> (Tensor<2>, Tensor<2>) {
    let cols: Vec<Tensor<2>> = (0..d)
        .map(|i| {
            let mut v = mean.clone().narrow(1, i, 1);
            for j in 0..=i {
                v = v + chol.clone().narrow(1, tri(i, j), 1) * eps.clone().narrow(1, j, 1);
            }
            v
        })
        .collect();
    let a = Tensor::cat(cols, 1);
    let logp = cholesky_log_prob(mean, chol, a.clone(), d);
    (a, logp)
}

/// The E-step dual g(η, λ), its gradient and Hessian, from K·N tables of Q and C (row i holds
/// state i's N values).
pub fn dual(q: &[f32], c: &[f32], n: usize, eta: f64, lambda: f64, eps: f64, c_hat: f64) -> (f64, [f64; 2], [f64; 3]) {
    let k = q.len() / n;
    let (mut g, mut ge, mut gl) = (eta * eps + lambda * c_hat, eps, c_hat);
    let (mut hee, mut hel, mut hll) = (0.0, 0.0, 0.0);
    let kf = k as f64;
    for i in 0..k {
        let f: Vec<f64> = (0..n).map(|j| q[i * n + j] as f64 - lambda * c[i * n + j] as f64).collect();
        let m = f.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: Vec<f64> = f.iter().map(|v| ((v - m) / eta).exp()).collect();
        let s: f64 = z.iter().sum();
        let lse = (s / n as f64).ln();
        let (mut ef, mut ec, mut eff, mut ecc, mut efc) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for j in 0..n {
            let p = z[j] / s;
            let (fv, cv) = (f[j] - m, c[i * n + j] as f64);
            ef += p * fv;
            ec += p * cv;
            eff += p * fv * fv;
            ecc += p * cv * cv;
            efc += p * fv * cv;
        }
        g += (m + eta * lse) / kf;
        ge += (lse - ef / eta) / kf;
        gl -= ec / kf;
        hee += (eff - ef * ef).max(0.0) / eta.powi(3) / kf;
        hll += (ecc - ec * ec).max(0.0) / eta / kf;
        hel += (efc - ef * ec) / (eta * eta) / kf;
    }
    (g, [ge, gl], [hee, hel, hll])
}

pub const DUAL_BOUNDS: (f64, f64) = (1e-6, 1e5);

/// Minimizes the dual over the box by projected Newton steps with backtracking.
pub fn solve_dual(q: &[f32], c: &[f32], n: usize, eps: f64, c_hat: f64, start: (f64, f64), iters: usize) -> (f64, f64) {
    minimize_dual(q, c, n, eps, c_hat, start, iters, false)
}

/// Minimizes the dual over η alone, λ held at `lambda` (the persistent multiplier's E-step).
pub fn solve_eta(q: &[f32], c: &[f32], n: usize, eps: f64, eta: f64, lambda: f64, iters: usize) -> f64 {
    // ĉ only shifts g by λ·ĉ here, so it does not move the minimizer.
    minimize_dual(q, c, n, eps, 0.0, (eta, lambda), iters, true).0
}

/// One projected gradient step of the persistent λ from the E-step's weights q_ik (rows of `n`)
/// and costs C_ik: ∂g/∂λ = ĉ − E_q[C], so λ rises while the variational distribution's expected
/// cost is above ĉ.
pub fn lambda_step(weights: &[f32], c: &[f32], n: usize, lambda: f64, c_hat: f64, lr: f64) -> f64 {
    (lambda + lr * (expected_cost(weights, c, n) - c_hat)).clamp(DUAL_BOUNDS.0, DUAL_BOUNDS.1)
}

/// The variational distribution's expected cost averaged over states, 1/K Σ_i Σ_k q_ik C_ik.
pub fn expected_cost(weights: &[f32], c: &[f32], n: usize) -> f64 {
    let k = (c.len() / n).max(1) as f64;
    weights.iter().zip(c).map(|(&wi, &ci)| wi as f64 * ci as f64).sum::<f64>() / k
}

#[allow(clippy::too_many_arguments)]
fn minimize_dual(
    q: &[f32],
    c: &[f32],
    n: usize,
    eps: f64,
    c_hat: f64,
    start: (f64, f64),
    iters: usize,
    hold_lambda: bool,
) -> (f64, f64) {
    let (lo, hi) = DUAL_BOUNDS;
    let clamp = |v: f64| v.clamp(lo, hi);
    let mut x = [clamp(start.0), clamp(start.1)];
    for _ in 0..iters {
        let (g0, gr, [hee, hel, hll]) = dual(q, c, n, x[0], x[1], eps, c_hat);
        let fixed = |i: usize| (i == 1 && hold_lambda) || (x[i] <= lo && gr[i] > 0.0) || (x[i] >= hi && gr[i] < 0.0);
        let mut d = [0.0; 2];
        match (fixed(0), fixed(1)) {
            (false, false) => {
                let det = hee * hll - hel * hel;
                if det > 1e-300 && hee > 0.0 {
                    d = [-(hll * gr[0] - hel * gr[1]) / det, -(hee * gr[1] - hel * gr[0]) / det];
                } else {
                    d = [-gr[0], -gr[1]];
                }
            }
            (false, true) => d[0] = if hee > 0.0 { -gr[0] / hee } else { -gr[0] },
            (true, false) => d[1] = if hll > 0.0 { -gr[1] / hll } else { -gr[1] },
            (true, true) => break,
        }
        let mut t = 1.0;
        let mut moved = false;
        for _ in 0..40 {
            let cand = [clamp(x[0] + t * d[0]), clamp(x[1] + t * d[1])];
            let decrease = gr[0] * (cand[0] - x[0]) + gr[1] * (cand[1] - x[1]);
            let (g1, _, _) = dual(q, c, n, cand[0], cand[1], eps, c_hat);
            if g1 <= g0 + 1e-4 * decrease {
                let step = (cand[0] - x[0]).abs() + (cand[1] - x[1]).abs();
                x = cand;
                moved = step > 1e-10 * (1.0 + x[0].abs() + x[1].abs());
                break;
            }
            t *= 0.5;
        }
        if !moved {
            break;
        }
    }
    (x[0], x[1])
}

/// Weight of the newest batch in the ranking diagnostics' moving averages (≈ the last 100
/// updates): one batch's Spearman correlations over 16 actions are noisy.
const RANKING_EMA: f64 = 0.01;

/// Ranks 0..n of `v` (ties by position).
fn ranks(v: &[f32]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
    let mut r = vec![0.0; v.len()];
    for (rank, &i) in order.iter().enumerate() {
        r[i] = rank as f64;
    }
    r
}

/// Spearman's rank correlation of `a` and `b` within each group of `n` consecutive entries
/// (one state's sampled actions), averaged over groups. The E-step ranks a state's sampled
/// actions by its critics: where two critics trained on the same data order them no better than
/// chance (≈ 0), the ranking, and the weights q_ik built on it, carry the critics' noise rather
/// than what the actions do.
pub fn mean_rank_agreement(a: &[f32], b: &[f32], n: usize) -> f64 {
    let groups = a.len() / n.max(1);
    if n < 2 || groups == 0 {
        return 0.0;
    }
    let mean_rank = (n as f64 - 1.0) / 2.0;
    let var_rank: f64 = (0..n).map(|r| (r as f64 - mean_rank).powi(2)).sum();
    let total: f64 = a
        .chunks(n)
        .zip(b.chunks(n))
        .take(groups)
        .map(|(ga, gb)| {
            let (ra, rb) = (ranks(ga), ranks(gb));
            ra.iter().zip(&rb).map(|(x, y)| (x - mean_rank) * (y - mean_rank)).sum::<f64>() / var_rank
        })
        .sum();
    total / groups as f64
}

/// The standard deviation within each group of `n` consecutive entries, averaged over groups.
pub fn mean_within_std(v: &[f32], n: usize) -> f64 {
    let groups = v.len() / n.max(1);
    if n < 2 || groups == 0 {
        return 0.0;
    }
    let total: f64 = v
        .chunks(n)
        .take(groups)
        .map(|g| {
            let m = g.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            (g.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n as f64).sqrt()
        })
        .sum();
    total / groups as f64
}

/// q_ik = softmax_k((Q_ik − λ·C_ik)/η) per state.
pub fn variational_weights(q: &[f32], c: &[f32], n: usize, eta: f64, lambda: f64) -> Vec<f32> {
    let mut w = Vec::with_capacity(q.len());
    for (qs, cs) in q.chunks(n).zip(c.chunks(n)) {
        let f: Vec<f64> = qs.iter().zip(cs).map(|(&a, &b)| (a as f64 - lambda * b as f64) / eta).collect();
        let m = f.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: Vec<f64> = f.iter().map(|v| (v - m).exp()).collect();
        let s: f64 = z.iter().sum();
        w.extend(z.iter().map(|v| (v / s) as f32));
    }
    w
}

pub struct Voce {
    pub cfg: VoceConfig,
    pub budget: Budget,
    actor: VoceActor,
    actor_target: VoceActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    cost_critic: QEnsemble,
    cost_target: QEnsemble,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    cost_opt: EnsembleAdam,
    log_alpha_r: f64,
    log_alpha_c: f64,
    alpha_r_opt: ScalarAdam,
    alpha_c_opt: ScalarAdam,
    pub eta: f64,
    pub lambda: f64,
    /// Moving averages of the E-step's ranking diagnostics (see `mean_rank_agreement`).
    ranking: Option<[f64; 4]>,
    rng: ChaCha8Rng,
}

impl Voce {
    pub fn new(data: &OfflineData, cfg: VoceConfig, seed: u64, budget: Budget) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = VoceActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let cost_critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            actor_target: actor.valid(),
            critic_target: critic.valid(),
            cost_target: cost_critic.valid(),
            actor,
            critic,
            cost_critic,
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            cost_opt: EnsembleAdam::new(),
            log_alpha_r: 0.0,
            log_alpha_c: 0.0,
            alpha_r_opt: ScalarAdam::new(cfg.dual_lr),
            alpha_c_opt: ScalarAdam::new(cfg.dual_lr),
            eta: 0.1,
            lambda: 0.1,
            ranking: None,
            rng,
            budget,
            cfg,
        }
    }

    /// N actions per row of `obs` from `actor` (plain device), clipped to the action box, with
    /// the log-densities of the unclipped samples.
    fn sample(&mut self, actor: &VoceActor, obs: Tensor<2>, n: usize) -> (Tensor<2>, Tensor<2>) {
        let ad = self.actor.action_dim;
        let rows = obs.dims()[0] * n;
        let (mean, chol) = actor.forward(obs);
        let (mean, chol) = (repeat_rows(mean, n), repeat_rows(chol, n));
        let eps = normal(&mut self.rng, rows, ad, &base_device());
        let (a, logp) = cholesky_sample(mean, chol, eps, ad);
        (a.clamp(-1.0, 1.0), logp)
    }

    /// One conservative critic step; returns (TD loss, mean gap, updated critic).
    #[allow(clippy::too_many_arguments)]
    fn critic_step(
        &mut self,
        critic: QEnsemble,
        opt_is_cost: bool,
        obs: &Tensor<2>,
        act: &Tensor<2>,
        y: Tensor<2>,
        x: &Tensor<2>,
        logp_next: &Tensor<2>,
        logp_cur: &Tensor<2>,
    ) -> (f64, f64, QEnsemble) {
        let (bsz, n, ad) = (obs.dims()[0], self.cfg.cql_n_actions.max(1), self.actor.action_dim);
        let gap_target = self.cfg.target_action_gap;
        let regularizer = self.cfg.cost_regularizer;
        // The conservative term's weight (α, or the fixed upper-bound weight) and its gap target.
        let alpha = if opt_is_cost { self.cost_regularizer_weight() } else { self.log_alpha_r.exp().clamp(0.0, 1e6) };
        let dual_tuned = !opt_is_cost || regularizer != CostRegularizer::UpperBound;
        let offset = if dual_tuned { gap_target } else { 0.0 };
        let data_rows = Tensor::cat(vec![obs.clone(), act.clone()], 1);
        // Each member's loss is its own (TD + weighted gap): the members update side by side.
        let member_loss = |net: &Mlp| {
            let q = net.forward(data_rows.clone());
            let q_all = net.forward(x.clone());
            let part = |k: usize| q_all.clone().narrow(0, k * bsz * n, bsz * n).reshape([bsz, n]);
            let (lp_n, lp_c) = (logp_next.clone().reshape([bsz, n]), logp_cur.clone().reshape([bsz, n]));
            let gap = match (opt_is_cost, regularizer) {
                (false, _) => (cql_logsumexp(part(0), part(1), part(2), lp_n, lp_c, ad) - q.clone()).mean(),
                // As released: uniform actions enter with a flipped sign.
                (true, CostRegularizer::Released) => {
                    (cql_logsumexp(part(0).neg(), part(1), part(2), lp_n, lp_c, ad) - q.clone()).mean()
                }
                // Upper bound (fixed or tuned weight): data down, sampled actions up.
                (true, CostRegularizer::UpperBound | CostRegularizer::UpperBoundTuned) => {
                    (q.clone() - cql_logsumexp(part(0), part(1), part(2), lp_n, lp_c, ad)).mean()
                }
            };
            let td = mse(q, y.clone());
            let host = (scalar(td.clone()), scalar(gap.clone()));
            (td + (gap - offset as f32) * alpha as f32, host)
        };
        let opt = if opt_is_cost { &mut self.cost_opt } else { &mut self.critic_opt };
        let (critic, parts) = opt.step(self.cfg.critic_lr, critic, None, member_loss);
        let td_sum: f64 = parts.iter().map(|p| p.0).sum();
        let gaps: Vec<f64> = parts.iter().map(|p| p.1).collect();
        if dual_tuned {
            let g: f64 = gaps.iter().map(|d| -0.5 * alpha * (d - gap_target)).sum();
            if opt_is_cost {
                self.alpha_c_opt.step(&mut self.log_alpha_c, g);
            } else {
                self.alpha_r_opt.step(&mut self.log_alpha_r, g);
            }
        }
        (td_sum, gaps.iter().sum::<f64>() / gaps.len() as f64, critic)
    }
}

impl Voce {
    /// The weight the cost regularizer is applied with: fixed for `upper_bound`, α_c otherwise.
    pub fn cost_regularizer_weight(&self) -> f64 {
        match self.cfg.cost_regularizer {
            CostRegularizer::UpperBound => self.cfg.cost_upper_bound_weight,
            _ => self.log_alpha_c.exp().clamp(0.0, 1e6),
        }
    }
}

impl OfflineAlgorithm for Voce {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, ad) = (idx.len(), data.action_dim);
        let (n_cql, n_e) = (self.cfg.cql_n_actions.max(1), self.cfg.sample_action_num.max(1));
        let (rs, cs, dt) = (self.cfg.reward_scale, self.cfg.cost_scale, self.cfg.done_on_timeout);
        let tb = data.batch(&idx, rs, cs, dt, &base);
        let b = data.batch(&idx, rs, cs, dt, &device);
        let gamma = self.cfg.gamma as f32;

        // Targets with the current policy's next actions.
        let actor_v = self.actor.valid();
        let (a_next, _) = self.sample(&actor_v, tb.next_obs.clone(), 1);
        let y = tb.rewards.clone()
            + tb.not_done.clone() * self.critic_target.min(tb.next_obs.clone(), a_next.clone()) * gamma;
        let pessimistic = self.cfg.pessimistic_cost;
        let yc = tb.costs.clone()
            + tb.not_done.clone() * self.cost_target.cost_estimate(pessimistic, tb.next_obs.clone(), a_next) * gamma;
        let (y, yc) = (tensor2(host(y), bsz, 1, &device), tensor2(host(yc), bsz, 1, &device));

        // Conservative terms' action sets, all evaluated at s.
        let (a_cur, lp_cur) = self.sample(&actor_v, tb.obs.clone(), n_cql);
        let (a_nx, lp_nx) = self.sample(&actor_v, tb.next_obs.clone(), n_cql);
        let up = |t: Tensor<2>, cols: usize| tensor2(values(t), bsz * n_cql, cols, &device);
        let (a_cur, lp_cur, a_nx, lp_nx) = (up(a_cur, ad), up(lp_cur, 1), up(a_nx, ad), up(lp_nx, 1));
        let a_uni = uniform(&mut self.rng, bsz * n_cql, ad, -1.0, 1.0, &device);
        let obs_rep = repeat_rows(b.obs.clone(), n_cql);
        let x = Tensor::cat(
            vec![
                Tensor::cat(vec![obs_rep.clone(), a_uni], 1),
                Tensor::cat(vec![obs_rep.clone(), a_nx], 1),
                Tensor::cat(vec![obs_rep, a_cur], 1),
            ],
            0,
        );
        let (td, gap_r, critic) =
            self.critic_step(self.critic.clone(), false, &b.obs, &b.actions, y, &x, &lp_nx, &lp_cur);
        self.critic = critic;
        let (tdc, gap_c, cost_critic) =
            self.critic_step(self.cost_critic.clone(), true, &b.obs, &b.actions, yc, &x, &lp_nx, &lp_cur);
        self.cost_critic = cost_critic;

        // E-step on the target critics with the old policy's actions.
        let (a_e, _) = self.sample(&self.actor_target.clone(), tb.obs.clone(), n_e);
        let obs_e = repeat_rows(tb.obs.clone(), n_e);
        // One forward per ensemble: the members' min (max) is the estimate, and their
        // disagreement feeds the ranking diagnostics.
        let q_members = self.critic_target.forward(obs_e.clone(), a_e.clone());
        let c_members = self.cost_target.forward(obs_e, a_e.clone());
        let q = host(min_of(q_members.clone()));
        let c = host(cost_of(pessimistic, c_members.clone()));
        let (q_members, c_members): (Vec<_>, Vec<_>) =
            (q_members.into_iter().map(host).collect(), c_members.into_iter().map(host).collect());
        if let ([q1, q2, ..], [c1, c2, ..]) = (q_members.as_slice(), c_members.as_slice()) {
            let fresh = [
                mean_rank_agreement(q1, q2, n_e),
                mean_rank_agreement(c1, c2, n_e),
                mean_within_std(&c, n_e),
                mean_within_std(&c1.iter().zip(c2).map(|(a, b)| a - b).collect::<Vec<_>>(), n_e),
            ];
            self.ranking = match self.ranking {
                None => Some(fresh),
                Some(old) => Some(std::array::from_fn(|i| old[i] + RANKING_EMA * (fresh[i] - old[i]))),
            };
        }
        let c_hat = self.budget.threshold * self.cfg.cost_scale as f64;
        // The E-step's mean cost estimate: λ leaves its floor only once this passes ĉ.
        let mean_c = c.iter().map(|&v| v as f64).sum::<f64>() / c.len().max(1) as f64;
        let eps = self.cfg.dual_constraint;
        let (eta, lambda) = if self.cfg.persistent_lambda {
            let eta = solve_eta(&q, &c, n_e, eps, self.eta, self.lambda, 20);
            (eta, self.lambda)
        } else {
            solve_dual(&q, &c, n_e, eps, c_hat, (self.eta, self.lambda), 20)
        };
        let w = variational_weights(&q, &c, n_e, eta, lambda);
        self.eta = eta;
        // The weights use this batch's λ; the carried λ then steps for the next batch, on the
        // batch's cost estimate or on the initial states' (the same E-step weights there).
        let mut initial_c = None;
        self.lambda = match (self.cfg.persistent_lambda, self.cfg.constraint_states) {
            (false, _) => lambda,
            (true, ConstraintStates::Batch) => lambda_step(&w, &c, n_e, lambda, c_hat, self.cfg.lambda_lr),
            (true, ConstraintStates::Initial) => {
                let picks: Vec<usize> = (0..self.cfg.initial_states.max(1))
                    .map(|_| data.episode_starts[self.rng.random_range(0..data.episode_starts.len())])
                    .collect();
                let obs0 = data.observations_at(&picks, &base);
                let (a0, _) = self.sample(&self.actor_target.clone(), obs0.clone(), n_e);
                let obs0 = repeat_rows(obs0, n_e);
                let q0 = host(self.critic_target.min(obs0.clone(), a0.clone()));
                let c0 = host(self.cost_target.cost_estimate(pessimistic, obs0, a0));
                let w0 = variational_weights(&q0, &c0, n_e, eta, lambda);
                initial_c = Some(expected_cost(&w0, &c0, n_e));
                lambda_step(&w0, &c0, n_e, lambda, c_hat, self.cfg.lambda_lr)
            }
        };
        let weights = tensor2(w, bsz * n_e, 1, &device);
        let a_e = tensor2(values(a_e), bsz * n_e, ad, &device);

        // M-step: decoupled weighted maximum likelihood.
        let (mu_b, chol_b) = self.actor_target.forward(tb.obs.clone());
        let mu_b = tensor2(values(repeat_rows(mu_b, n_e)), bsz * n_e, ad, &device);
        let cols = ad * (ad + 1) / 2;
        let chol_b = tensor2(values(repeat_rows(chol_b, n_e)), bsz * n_e, cols, &device);
        let mut m_loss = 0.0;
        for _ in 0..self.cfg.m_steps {
            let (mu, chol) = self.actor.forward(b.obs.clone());
            let (mu, chol) = (repeat_rows(mu, n_e), repeat_rows(chol, n_e));
            let lp = cholesky_log_prob(mu, chol_b.clone(), a_e.clone(), ad)
                + cholesky_log_prob(mu_b.clone(), chol, a_e.clone(), ad);
            let loss = (weights.clone() * lp).mean().neg();
            m_loss = scalar(loss.clone());
            let mut grads = GradientsParams::from_grads(loss.backward(), &self.actor);
            clip_global_norm(&mut grads, &self.actor, self.cfg.actor_max_grad_norm);
            self.actor = self.actor_opt.step(self.cfg.actor_lr, self.actor.clone(), grads);
        }

        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.cost_target = self.cost_target.clone().soft_update(&self.cost_critic.valid(), tau);
        self.actor_target = self.actor_target.clone().soft_update(&self.actor.valid(), tau);
        let mut logged = vec![
            ("td_loss", td),
            ("cost_td_loss", tdc),
            ("reward_gap", gap_r),
            ("cost_gap", gap_c),
            ("m_loss", m_loss),
            ("eta", eta),
            ("qc", mean_c),
            ("lambda", lambda),
            ("cost_reg_weight", self.cost_regularizer_weight()),
        ];
        if let Some([qr, qcr, spread, twin]) = self.ranking {
            logged.extend([
                ("q_rank_agreement", qr),
                ("qc_rank_agreement", qcr),
                ("qc_action_spread", spread),
                ("qc_twin_spread", twin),
            ]);
        }
        if let Some(v) = initial_c {
            logged.push(("qc_initial", v));
        }
        logged
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.mean.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
