//! Implicit Q-Learning (Kostrikov et al. 2021), as CORL's `iql.py` (spec §3.5): expectile
//! regression of V onto Q, Q onto r + γV(s'), and advantage-weighted regression of the policy;
//! no action outside the dataset is ever queried.
//!
//! Per update (batch B):
//!   u   = min_j Q̄_j(s, a) − V(s);           L_V = mean |τ − 1[u < 0]|·u²
//!   y   = r + γ(1 − d)·V(s')  (V before its update);  L_Q = ½ Σ_j mean (Q_j(s, a) − y)²
//!   w   = min(exp(β·u), 100);                L_π = −mean w·log π(a|s)
//! The actor's learning rate follows cosine annealing over the run.
//!
//! Chosen: the policy is the suite's tanh-Gaussian with a state-dependent σ, and log π(a|s) is
//! the squashed density at the dataset action (CORL: a Gaussian around a tanh mean with a
//! state-independent σ); evaluation uses tanh(μ) either way.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::offline::{OfflineAlgorithm, OfflineData, descend, host, regress, scalar};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, Mlp, QEnsemble, TanhGaussianActor, base_device, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IqlConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub value_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Expectile τ (0.7 locomotion, 0.9 AntMaze).
    pub expectile: f64,
    /// Inverse temperature β of the advantage weights.
    pub beta: f64,
    pub max_weight: f64,
    pub cosine_actor_lr: bool,
    pub reward_scale: f32,
    pub normalize_observations: bool,
}

impl Default for IqlConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            expectile: 0.7,
            beta: 3.0,
            max_weight: 100.0,
            cosine_actor_lr: true,
            reward_scale: 1.0,
            normalize_observations: true,
        }
    }
}

/// The expectile loss mean |τ − 1[u < 0]|·u² of host residuals (for tests).
pub fn expectile_loss(u: &[f32], tau: f32) -> f32 {
    u.iter().map(|&x| (tau - if x < 0.0 { 1.0 } else { 0.0 }).abs() * x * x).sum::<f32>() / u.len().max(1) as f32
}

/// An expectile regression step of `value` onto `target` (B × 1 each): the loss and the
/// residual target − V(s).
pub fn expectile_step(
    opt: &mut ModuleOptimizer,
    lr: f64,
    value: Mlp,
    obs: Tensor<2>,
    target: Tensor<2>,
    expectile: f64,
) -> (Mlp, f64, Vec<f32>) {
    let u = target - value.forward(obs);
    let weight = u.clone().detach().lower_elem(0.0).float().neg().add_scalar(expectile).abs();
    let loss = (weight * u.clone().powi_scalar(2)).mean();
    let loss_value = scalar(loss.clone());
    let residual = host(u.detach());
    (descend(opt, lr, value, loss, None), loss_value, residual)
}

/// Cosine annealing of a learning rate from `base` at update 0 to 0 at `total`.
pub fn cosine_lr(base: f64, update: u64, total: u64) -> f64 {
    let t = (update as f64 / total.max(1) as f64).min(1.0);
    base * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

pub struct Iql {
    pub cfg: IqlConfig,
    actor: TanhGaussianActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    value: Mlp,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    value_opt: ModuleOptimizer,
    rng: ChaCha8Rng,
    updates: u64,
    total_steps: u64,
}

impl Iql {
    pub fn new(data: &OfflineData, cfg: IqlConfig, seed: u64, total_steps: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let sizes: Vec<usize> = std::iter::once(od).chain(cfg.hidden.iter().copied()).chain([1]).collect();
        let value = Mlp::new(&sizes, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            critic_target: critic.valid(),
            actor,
            critic,
            value,
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            value_opt: adam(),
            rng,
            updates: 0,
            total_steps: total_steps.max(1),
            cfg,
        }
    }
}

impl OfflineAlgorithm for Iql {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let bsz = idx.len();
        let tb = data.batch(&idx, self.cfg.reward_scale, 1.0, false, &base);
        let value_v = self.value.valid();
        let v_next = value_v.forward(tb.next_obs.clone());
        let y = tensor2(host(tb.rewards + tb.not_done * v_next * self.cfg.gamma as f32), bsz, 1, &device);
        let q_target = tensor2(host(self.critic_target.min(tb.obs, tb.actions)), bsz, 1, &device);

        let b = data.batch(&idx, self.cfg.reward_scale, 1.0, false, &device);
        // V: expectile regression onto the target critics.
        let (value, v_loss_value, adv) = expectile_step(
            &mut self.value_opt,
            self.cfg.value_lr,
            self.value.clone(),
            b.obs.clone(),
            q_target,
            self.cfg.expectile,
        );
        self.value = value;

        // Q onto r + γ V(s').
        let (critic, q_loss_value) =
            regress(&mut self.critic_opt, self.cfg.critic_lr, self.critic.clone(), &b.obs, &b.actions, &y, 0.5);
        self.critic = critic;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), self.cfg.tau as f32);

        // Advantage-weighted regression.
        let w: Vec<f32> =
            adv.iter().map(|&a| ((self.cfg.beta * a as f64).exp().min(self.cfg.max_weight)) as f32).collect();
        let w = tensor2(w, bsz, 1, &device);
        let pi_loss = (w * self.actor.log_prob(b.obs, b.actions)).mean().neg();
        let pi_loss_value = scalar(pi_loss.clone());
        let lr = if self.cfg.cosine_actor_lr {
            cosine_lr(self.cfg.actor_lr, self.updates, self.total_steps)
        } else {
            self.cfg.actor_lr
        };
        self.actor = descend(&mut self.actor_opt, lr, self.actor.clone(), pi_loss, None);
        self.updates += 1;
        vec![("value_loss", v_loss_value), ("q_loss", q_loss_value), ("actor_loss", pi_loss_value)]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
