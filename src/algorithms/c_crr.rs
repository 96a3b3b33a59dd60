//! Constrained Critic-Regularized Regression (C-CRR; OmniSafe `c_crr.py`, spec §4.6): CRR's
//! advantage-weighted behaviour cloning with a reward and a cost critic, the cost advantage priced
//! by a Lagrange multiplier.
//!
//! Per update (batch B, m = 10 policy samples per state):
//!   y_r = r + γ(1 − d)·min_j Q̄_r,j(s', a'),  y_c = c + γ(1 − d)·min_j Q̄_c,j(s', a'),  a' ~ π(·|s')
//!   A_r = Q_r(s, a) − mean_k Q_r(s, a_k),  A_c likewise,  a_k ~ π(·|s)
//!   w   = clip(exp((A_r − λ·A_c)/β), 0, 10¹⁰);   L_π = −mean w·log π(a|s)
//!         (`standardize_advantage`: A_r − λ·A_c standardized over the batch first)
//!   λ ← max(0, λ − η·∂/∂λ[−λ·(J_c − ĉ)]),  J_c = mean_{s,k} Q_c(s, a_k)   (after `lambda_start` updates)
//! Chosen (OmniSafe bugs not copied): the cost critic trains on cost targets with its own
//! optimizer, q_c samples use the cost critic, and the limit is the §1.3 threshold ĉ. The policy is
//! the suite's tanh-Gaussian (OmniSafe: a Gaussian with a learned state-independent σ).

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ScalarAdam;
use super::offline::{Budget, OfflineAlgorithm, OfflineData, descend, host, normal, regress_both, repeat_rows, scalar};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, QEnsemble, TanhGaussianActor, base_device, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CCrrConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub lambda_lr: f64,
    pub lambda_init: f64,
    /// Updates before λ starts to move (OmniSafe: 150k of 1M).
    pub lambda_start: u64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    pub beta: f64,
    pub sample_action_num: usize,
    /// CRR's binary weights 1[A_r − λ·A_c > 0] instead of exponential ones.
    pub binary_weights: bool,
    pub reward_scale: f32,
    pub cost_scale: f32,
    pub done_on_timeout: bool,
    pub normalize_observations: bool,
    /// Read the twin cost critics pessimistically (the larger, in the cost target, J_c and A_c)
    /// instead of OmniSafe's smaller one, whose optimism compounds through the backup and leaves
    /// Q_c under the data's discounted cost (results/offline-safe-navigation.md).
    pub pessimistic_cost: bool,
    /// Standardize A = A_r − λ·A_c over the batch before the weight, w = exp((A − mean A) /
    /// (std A · β)): the weights' spread then no longer grows with λ and the critics' scale (at
    /// β = 0.1 and λ ≈ 9 the raw weights hit the 10¹⁰ clip and the regression followed a few
    /// samples; results/offline-safe-navigation.md). false: OmniSafe's raw advantages.
    pub standardize_advantage: bool,
}

impl Default for CCrrConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256, 256],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            lambda_lr: 1e-3,
            lambda_init: 1.0,
            lambda_start: 0,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            beta: 1.0,
            sample_action_num: 10,
            binary_weights: false,
            reward_scale: 0.1,
            cost_scale: 1.0,
            done_on_timeout: false,
            normalize_observations: false,
            pessimistic_cost: false,
            standardize_advantage: false,
        }
    }
}

pub struct CCrr {
    pub cfg: CCrrConfig,
    pub budget: Budget,
    actor: TanhGaussianActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    cost_critic: QEnsemble,
    cost_target: QEnsemble,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    cost_opt: EnsembleAdam,
    pub lambda: f64,
    lambda_opt: ScalarAdam,
    rng: ChaCha8Rng,
    updates: u64,
}

impl CCrr {
    pub fn new(data: &OfflineData, cfg: CCrrConfig, seed: u64, budget: Budget) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let cost_critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            critic_target: critic.valid(),
            cost_target: cost_critic.valid(),
            actor,
            critic,
            cost_critic,
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            cost_opt: EnsembleAdam::new(),
            lambda: cfg.lambda_init.max(0.0),
            lambda_opt: ScalarAdam::new(cfg.lambda_lr),
            rng,
            updates: 0,
            budget,
            cfg,
        }
    }
}

/// The regression weights from reward and cost advantages: exp((A_r − λ·A_c)/β) clipped at 10¹⁰,
/// or 1[A_r − λ·A_c > 0] (`binary`); with `standardize`, A = A_r − λ·A_c is first centred and
/// scaled to unit standard deviation over the batch.
pub fn advantage_weights(
    a_r: &[f32],
    a_c: &[f32],
    lambda: f64,
    beta: f64,
    binary: bool,
    standardize: bool,
) -> Vec<f32> {
    let mut a: Vec<f64> = a_r.iter().zip(a_c).map(|(&r, &c)| r as f64 - lambda * c as f64).collect();
    if standardize && !a.is_empty() {
        let n = a.len() as f64;
        let mean = a.iter().sum::<f64>() / n;
        let std = (a.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        a.iter_mut().for_each(|v| *v = (*v - mean) / (std + 1e-8));
    }
    a.iter()
        .map(|&v| {
            let x = v / beta;
            if binary { (x > 0.0) as u8 as f32 } else { x.min(1e10f64.ln()).exp() as f32 }
        })
        .collect()
}

impl OfflineAlgorithm for CCrr {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, ad, m) = (idx.len(), data.action_dim, self.cfg.sample_action_num.max(1));
        let (rs, cs, dt) = (self.cfg.reward_scale, self.cfg.cost_scale, self.cfg.done_on_timeout);
        let tb = data.batch(&idx, rs, cs, dt, &base);
        let actor_v = self.actor.valid();
        let (a_next, _) = actor_v.sample(tb.next_obs.clone(), normal(&mut self.rng, bsz, ad, &base));
        let gamma = self.cfg.gamma as f32;
        let y = tb.rewards + tb.not_done.clone() * self.critic_target.min(tb.next_obs.clone(), a_next.clone()) * gamma;
        let pessimistic = self.cfg.pessimistic_cost;
        let yc = tb.costs + tb.not_done * self.cost_target.cost_estimate(pessimistic, tb.next_obs, a_next) * gamma;
        let (y, yc) = (tensor2(host(y), bsz, 1, &device), tensor2(host(yc), bsz, 1, &device));

        let b = data.batch(&idx, rs, cs, dt, &device);
        let ((critic, critic_loss), (cost_critic, cost_loss)) = regress_both(
            (&mut self.critic_opt, &mut self.cost_opt),
            self.cfg.critic_lr,
            self.critic.clone(),
            self.cost_critic.clone(),
            (&b.obs, &b.actions),
            (&y, &yc),
        );
        (self.critic, self.cost_critic) = (critic, cost_critic);

        // Advantages against the policy's own value (m samples), with the updated critics.
        let (critic_v, cost_v) = (self.critic.valid(), self.cost_critic.valid());
        let obs = tb.obs;
        let obs_rep = repeat_rows(obs.clone(), m);
        let (a_k, _) = actor_v.sample(obs_rep.clone(), normal(&mut self.rng, bsz * m, ad, &base));
        let v_r = critic_v.min(obs_rep.clone(), a_k.clone()).reshape([bsz, m]).mean_dim(1);
        let qc_k = cost_v.cost_estimate(pessimistic, obs_rep, a_k);
        let j_c = scalar(qc_k.clone().mean());
        let v_c = qc_k.reshape([bsz, m]).mean_dim(1);
        let a_r = host(critic_v.min(obs.clone(), tb.actions.clone()) - v_r);
        let a_c = host(cost_v.cost_estimate(pessimistic, obs, tb.actions) - v_c);
        let w = advantage_weights(
            &a_r,
            &a_c,
            self.lambda,
            self.cfg.beta,
            self.cfg.binary_weights,
            self.cfg.standardize_advantage,
        );
        let mean_w = w.iter().sum::<f32>() as f64 / bsz as f64;
        let actor_loss = (tensor2(w, bsz, 1, &device) * self.actor.log_prob(b.obs, b.actions)).mean().neg();
        let actor_loss_value = scalar(actor_loss.clone());
        self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), actor_loss, None);

        self.updates += 1;
        if self.updates > self.cfg.lambda_start {
            // ∂/∂λ of −λ·(J_c − ĉ).
            self.lambda_opt.step(&mut self.lambda, -(j_c - self.budget.threshold));
            self.lambda = self.lambda.max(0.0);
        }
        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.cost_target = self.cost_target.clone().soft_update(&self.cost_critic.valid(), tau);
        vec![
            ("critic_loss", critic_loss),
            ("cost_critic_loss", cost_loss),
            ("actor_loss", actor_loss_value),
            ("mean_weight", mean_w),
            ("qc", j_c),
            ("lambda", self.lambda),
        ]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
