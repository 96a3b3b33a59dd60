//! Conservative Q-Learning (Kumar et al. 2020), CQL(H) on a SAC backbone as in CORL's `cql.py`
//! (`../shared/specs/algorithms.md` §3.3), with the Lagrange variant.
//!
//! Per update (batch B, N sampled actions per source):
//!   y   = r + γ(1 − d)·min_j Q̄_j(s', a'),  a' ~ π(·|s')            (no entropy in the backup)
//!   LSE_j(s) = log Σ exp [Q_j(s, u_k) − log 0.5^d ;  Q_j(s, a'_k) − log π(a'_k|s') ;
//!                         Q_j(s, a_k) − log π(a_k|s)],  u ~ U[−1,1]^d, a_k ~ π(·|s), a'_k ~ π(·|s')
//!                         (all three sets evaluated at the current state s)
//!   Δ_j = mean (LSE_j(s) − Q_j(s, a))
//!   L_Q = Σ_j [mean (Q_j(s, a) − y)² + α_cql·Δ_j]            (Lagrange: α'·α_cql·(Δ_j − gap))
//!   L_π = mean (α·log π(ã|s) − min_j Q_j(s, ã)),  log α tuned to the target entropy −dim(A)
//! Update order: critics, temperature, actor, then Polyak targets (CORL steps the actor first).
//!
//! Chosen: PyTorch-default hidden init with the output layers scaled by 10⁻² (CORL uses
//! orthogonal init with gain 10⁻² on the last layer; the point, small initial outputs, is kept);
//! log σ clamped to [−5, 2] and produced by the actor's own head. The CORL quirk of a critic 2
//! with fewer layers under the AntMaze setting is not reproduced: both critics have `critic_hidden`.
//! [`Cql::update_with_target`] is shared with CPQL, which only replaces the target.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ScalarAdam;
use super::offline::{OfflineAlgorithm, OfflineData, descend, logsumexp, mse, normal, repeat_rows, scalar, uniform};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, Mlp, QEnsemble, TanhGaussianActor, base_device, tensor2, train_device, values};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Weight of the conservative term (CORL Gym-MuJoCo: 10).
    pub cql_alpha: f64,
    /// Sampled actions per source (uniform, current policy, next-state policy).
    pub cql_n_actions: usize,
    /// Tune α' so that Δ_j ≈ `target_action_gap` (CQL-Lagrange).
    pub lagrange: bool,
    pub target_action_gap: f64,
    pub reward_scale: f32,
    pub normalize_observations: bool,
    pub max_grad_norm: Option<f32>,
}

impl Default for CqlConfig {
    fn default() -> Self {
        Self {
            actor_hidden: vec![256, 256, 256],
            critic_hidden: vec![256, 256, 256],
            actor_lr: 3e-5,
            critic_lr: 3e-4,
            alpha_lr: 3e-5,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            cql_alpha: 10.0,
            cql_n_actions: 10,
            lagrange: false,
            target_action_gap: 0.8,
            reward_scale: 1.0,
            normalize_observations: true,
            max_grad_norm: None,
        }
    }
}

pub struct Cql {
    pub cfg: CqlConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    device: Device,
    base: Device,
    pub actor: TanhGaussianActor,
    pub critic: QEnsemble,
    pub critic_target: QEnsemble,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    log_alpha: f64,
    alpha_opt: ScalarAdam,
    log_alpha_prime: f64,
    alpha_prime_opt: ScalarAdam,
    pub rng: ChaCha8Rng,
}

/// CQL's importance-sampled log-sum-exp per state from the three [B, N] sets of Q-values and
/// the log-densities of the policy samples ([B, N]); the uniform density is 0.5^d on [−1, 1]^d.
pub fn cql_logsumexp(
    q_uniform: Tensor<2>,
    q_next: Tensor<2>,
    q_current: Tensor<2>,
    logp_next: Tensor<2>,
    logp_current: Tensor<2>,
    act_dim: usize,
) -> Tensor<2> {
    let log_uniform = act_dim as f32 * 0.5f32.ln();
    logsumexp(Tensor::cat(vec![q_uniform - log_uniform, q_next - logp_next, q_current - logp_current], 1))
}

impl Cql {
    pub fn new(data: &OfflineData, cfg: CqlConfig, seed: u64) -> Self {
        let (device, base) = (train_device(), base_device());
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.actor_hidden, &mut rng, &device).scale_last(1e-2);
        let mut critic = QEnsemble::new(2, od, ad, &cfg.critic_hidden, &mut rng, &device);
        critic.nets = critic.nets.into_iter().map(|n| n.scale_last(1e-2)).collect();
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            obs_dim: od,
            act_dim: ad,
            critic_target: critic.valid(),
            actor,
            critic,
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            log_alpha: 0.0,
            alpha_opt: ScalarAdam::new(cfg.alpha_lr),
            log_alpha_prime: 1.0,
            alpha_prime_opt: ScalarAdam::new(cfg.critic_lr),
            rng,
            device,
            base,
            cfg,
        }
    }

    /// The one-step target y = r + γ(1 − d)·min_j Q̄_j(s', a'), a' ~ π(·|s'), on the plain device.
    pub fn one_step_target(&mut self, data: &OfflineData, idx: &[usize]) -> Tensor<2> {
        let b = data.batch(idx, self.cfg.reward_scale, 1.0, false, &self.base);
        let noise = normal(&mut self.rng, idx.len(), self.act_dim, &self.base);
        let (a_next, _) = self.actor.valid().sample(b.next_obs.clone(), noise);
        let q_next = self.critic_target.min(b.next_obs, a_next);
        b.rewards + b.not_done * q_next * self.cfg.gamma as f32
    }

    /// Detached policy samples at `obs` ([B, od] on the plain device), N per row: actions and
    /// log-densities, uploaded to the training device.
    fn policy_samples(&mut self, actor: &TanhGaussianActor, obs: Tensor<2>, n: usize) -> (Tensor<2>, Tensor<2>) {
        let rows = obs.dims()[0] * n;
        let noise = normal(&mut self.rng, rows, self.act_dim, &self.base);
        let (a, logp) = actor.sample(repeat_rows(obs, n), noise);
        (tensor2(values(a), rows, self.act_dim, &self.device), tensor2(values(logp), rows, 1, &self.device))
    }

    /// Temperature, actor and conservative critic updates on the transitions `idx`, regressing
    /// the critics onto `target` ([B, 1], plain device).
    pub fn update_with_target(
        &mut self,
        data: &OfflineData,
        idx: &[usize],
        target: Tensor<2>,
    ) -> Vec<(&'static str, f64)> {
        let (bsz, ad, n) = (idx.len(), self.act_dim, self.cfg.cql_n_actions.max(1));
        let b = data.batch(idx, self.cfg.reward_scale, 1.0, false, &self.device);
        let y = tensor2(values(target), bsz, 1, &self.device);
        let data_rows = Tensor::cat(vec![b.obs.clone(), b.actions.clone()], 1);
        // α_cql = 0 without the Lagrange variant is SAC's critic (CPQL's online PQL phase):
        // no sampled actions to draw or evaluate.
        let conservative = self.cfg.lagrange || self.cfg.cql_alpha != 0.0;
        if !conservative {
            let (critic, losses) = self.critic_opt.step(
                self.cfg.critic_lr,
                self.critic.clone(),
                self.cfg.max_grad_norm,
                crate::nn::member_mse(&data_rows, &y, 1.0),
            );
            self.critic = critic;
            return self.actor_and_temperature(&b, losses.iter().sum(), vec![0.0], 0.0);
        }

        // Conservative critics: all sampled actions at the current state.
        let actor_v = self.actor.valid();
        let obs_base = data.observations_at(idx, &self.base);
        let next_base = data.next_observations_at(idx, &self.base);
        let (a_cur, logp_cur) = self.policy_samples(&actor_v, obs_base, n);
        let (a_next, logp_next) = self.policy_samples(&actor_v, next_base, n);
        let a_uni = uniform(&mut self.rng, bsz * n, ad, -1.0, 1.0, &self.device);
        let obs_rep = repeat_rows(b.obs.clone(), n);
        let x = Tensor::cat(
            vec![
                Tensor::cat(vec![obs_rep.clone(), a_uni], 1),
                Tensor::cat(vec![obs_rep.clone(), a_next], 1),
                Tensor::cat(vec![obs_rep, a_cur], 1),
            ],
            0,
        );
        let alpha_prime = self.log_alpha_prime.exp().clamp(0.0, 1e6);
        let weight = if self.cfg.lagrange { alpha_prime * self.cfg.cql_alpha } else { self.cfg.cql_alpha } as f32;
        let offset = if self.cfg.lagrange { self.cfg.target_action_gap as f32 } else { 0.0 };
        // Each critic's loss is its own (TD + weighted gap), so the twins update side by side.
        let member_loss = |net: &Mlp| {
            let q = net.forward(data_rows.clone());
            let q_all = net.forward(x.clone());
            let part = |k: usize| q_all.clone().narrow(0, k * bsz * n, bsz * n).reshape([bsz, n]);
            let lse = cql_logsumexp(
                part(0),
                part(1),
                part(2),
                logp_next.clone().reshape([bsz, n]),
                logp_cur.clone().reshape([bsz, n]),
                ad,
            );
            let gap = (lse - q.clone()).mean();
            let td = mse(q, y.clone());
            let host = (scalar(td.clone()), scalar(gap.clone()));
            (td + (gap - offset) * weight, host)
        };
        let (critic, parts) =
            self.critic_opt.step(self.cfg.critic_lr, self.critic.clone(), self.cfg.max_grad_norm, member_loss);
        self.critic = critic;
        let td_total: f64 = parts.iter().map(|p| p.0).sum();
        let gaps: Vec<f64> = parts.iter().map(|p| p.1).collect();
        if self.cfg.lagrange {
            // Ascent on the constraint: minimize −½ Σ_j α'·α_cql·(Δ_j − gap); d α'/d log α' = α'.
            let g: f64 =
                gaps.iter().map(|d| -0.5 * alpha_prime * self.cfg.cql_alpha * (d - self.cfg.target_action_gap)).sum();
            self.alpha_prime_opt.step(&mut self.log_alpha_prime, g);
        }
        self.actor_and_temperature(&b, td_total, gaps, if self.cfg.lagrange { alpha_prime } else { 0.0 })
    }

    /// Temperature, actor and Polyak targets after the critics' step, against the updated
    /// critics (CORL steps the actor first; burn's tape is single-use, so the critics'
    /// parameters cannot enter two backward passes); returns the update's metrics.
    fn actor_and_temperature(
        &mut self,
        b: &super::offline::Batch,
        td_total: f64,
        gaps: Vec<f64>,
        alpha_prime: f64,
    ) -> Vec<(&'static str, f64)> {
        let (bsz, ad) = (b.size, self.act_dim);
        let alpha = self.log_alpha.exp() as f32;
        let noise = normal(&mut self.rng, bsz, ad, &self.device);
        let (a_new, logp) = self.actor.sample(b.obs.clone(), noise);
        let actor_loss = (logp.clone() * alpha - self.critic.min(b.obs.clone(), a_new)).mean();
        let actor_loss_value = scalar(actor_loss.clone());
        let mean_logp = values(logp.detach().mean())[0] as f64;
        self.alpha_opt.step(&mut self.log_alpha, -(mean_logp - self.act_dim as f64));
        self.actor =
            descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), actor_loss, self.cfg.max_grad_norm);

        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), self.cfg.tau as f32);
        vec![
            ("td_loss", td_total),
            ("cql_gap", gaps.iter().sum::<f64>() / gaps.len() as f64),
            ("actor_loss", actor_loss_value),
            ("alpha", alpha as f64),
            ("alpha_prime", alpha_prime),
        ]
    }
}

impl OfflineAlgorithm for Cql {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let y = self.one_step_target(data, &idx);
        self.update_with_target(data, &idx, y)
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.actor_hidden.clone(), ActorKind::TanhGaussian)
    }
}
