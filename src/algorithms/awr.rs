//! Advantage-weighted regression (Peng et al. 2019) on a fixed dataset, as xbpeng/awr's agent
//! trained on a static buffer (spec §3.7): alternate a value fit onto TD(λ) returns along the
//! stored trajectories with a policy fit that weights each dataset action by its exponentiated,
//! standardized advantage.
//!
//! Each iteration, with the current V:
//!   G_{T−1} = r_{T−1} + γ·V(s_T) (0 after a terminal),  G_t = r_t + γ·[(1 − λ)·V(s_{t+1}) + λ·G_{t+1}]
//!   A = G − V(s), standardized over the dataset;  w = min(exp(A/β), w_max)
//! then `critic_updates` steps of L_V = ½·mean (V(s) − G)² and `actor_updates` steps of
//! L_π = −mean w·log π(a|s). One offsafe update is one of these gradient steps.
//!
//! Chosen where the reference differs: Adam (3e-4 for V, 1e-4 for π) instead of SGD with
//! momentum, no value normalization, and the suite's tanh-Gaussian actor with a state-dependent σ
//! (log π at the dataset action under the squashed density, as IQL here) instead of a Gaussian
//! with a fixed σ and an action-bound penalty; 256-256 layers instead of 128-64, as the suite's
//! other learners.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::offline::{OfflineAlgorithm, OfflineData, descend, scalar, values_at};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, Mlp, TanhGaussianActor, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AwrConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub gamma: f64,
    /// λ of the TD(λ) value targets.
    pub td_lambda: f64,
    /// Temperature β of the advantage weights, and their cap.
    pub beta: f64,
    pub max_weight: f64,
    pub batch_size: usize,
    /// Gradient steps of V, then of π, per iteration (targets and weights recomputed between).
    pub critic_updates: u64,
    pub actor_updates: u64,
    pub normalize_observations: bool,
}

impl Default for AwrConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            gamma: 0.99,
            td_lambda: 0.95,
            beta: 1.0,
            max_weight: 20.0,
            batch_size: 256,
            critic_updates: 200,
            actor_updates: 1000,
            normalize_observations: true,
        }
    }
}

/// TD(λ) returns along each episode from the values `v_next` of each transition's next state; a
/// terminal ends the bootstrap, a time limit bootstraps with V(s_T).
pub fn td_lambda_returns(data: &OfflineData, v_next: &[f64], gamma: f64, lambda: f64) -> Vec<f64> {
    let mut g = vec![0.0; data.len()];
    for r in data.episodes() {
        let last = r.end - 1;
        let mut next_g = 0.0;
        for t in r.rev() {
            let bootstrap = if data.terminals[t] > 0.5 {
                0.0
            } else if t == last {
                v_next[t]
            } else {
                (1.0 - lambda) * v_next[t] + lambda * next_g
            };
            g[t] = data.rewards[t] as f64 + gamma * bootstrap;
            next_g = g[t];
        }
    }
    g
}

/// The advantage weights min(exp(Â/β), cap) of advantages standardized over all of them.
pub fn advantage_weights(adv: &[f64], beta: f64, cap: f64) -> Vec<f64> {
    let n = adv.len().max(1) as f64;
    let mean = adv.iter().sum::<f64>() / n;
    let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n).sqrt().max(1e-8);
    adv.iter().map(|a| (((a - mean) / std) / beta).exp().min(cap)).collect()
}

pub struct Awr {
    pub cfg: AwrConfig,
    actor: TanhGaussianActor,
    value: Mlp,
    actor_opt: ModuleOptimizer,
    value_opt: ModuleOptimizer,
    rng: ChaCha8Rng,
    /// The current iteration's value targets and advantage weights, per transition.
    targets: Vec<f64>,
    weights: Vec<f64>,
    updates: u64,
}

impl Awr {
    pub fn new(data: &OfflineData, cfg: AwrConfig, seed: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let sizes: Vec<usize> = std::iter::once(od).chain(cfg.hidden.iter().copied()).chain([1]).collect();
        let value = Mlp::new(&sizes, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            actor,
            value,
            actor_opt: adam(),
            value_opt: adam(),
            rng,
            targets: Vec::new(),
            weights: Vec::new(),
            updates: 0,
            cfg,
        }
    }

    /// New TD(λ) targets and advantage weights from the current V.
    fn refresh(&mut self, data: &OfflineData) {
        let all: Vec<usize> = (0..data.len()).collect();
        let (v, v_next) = (values_at(&self.value, data, &all, false), values_at(&self.value, data, &all, true));
        self.targets = td_lambda_returns(data, &v_next, self.cfg.gamma, self.cfg.td_lambda);
        let adv: Vec<f64> = self.targets.iter().zip(&v).map(|(g, v)| g - v).collect();
        self.weights = advantage_weights(&adv, self.cfg.beta, self.cfg.max_weight);
    }
}

impl OfflineAlgorithm for Awr {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let device = train_device();
        let period = self.cfg.critic_updates + self.cfg.actor_updates;
        let phase = self.updates % period.max(1);
        self.updates += 1;
        // Targets for the value fit at the start of an iteration; weights for the policy fit
        // once the value has been fitted.
        if phase == 0 || phase == self.cfg.critic_updates || self.targets.is_empty() {
            self.refresh(data);
        }
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let b = idx.len();
        if phase < self.cfg.critic_updates {
            let g = tensor2(idx.iter().map(|&i| self.targets[i] as f32).collect(), b, 1, &device);
            let v = self.value.forward(data.observations_at(&idx, &device));
            let loss = (v - g).powi_scalar(2).mean() * 0.5;
            let value = scalar(loss.clone());
            self.value = descend(&mut self.value_opt, self.cfg.critic_lr, self.value.clone(), loss, None);
            return vec![("value_loss", value)];
        }
        let w = tensor2(idx.iter().map(|&i| self.weights[i] as f32).collect(), b, 1, &device);
        let logp = self.actor.log_prob(data.observations_at(&idx, &device), data.actions_at(&idx, &device));
        let loss = (w * logp).mean().neg();
        let value = scalar(loss.clone());
        self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), loss, None);
        vec![("actor_loss", value)]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
