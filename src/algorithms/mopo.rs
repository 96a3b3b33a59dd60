//! MOPO (Yu et al. 2020, model-based offline policy optimization): SAC on a mixture of dataset
//! transitions and short rollouts of a learned dynamics ensemble ([`super::dynamics`]) whose
//! rewards are penalized by the model's uncertainty:
//!   r̃(s, a) = r̂(s, a) − λ·max_i ‖σ_i(s, a)‖
//! The ensemble is fitted once, before the first update. Every `rollout_every` updates,
//! `rollout_batch_size` dataset states are rolled `rollout_length` steps with the current
//! policy's sampled actions into a model buffer holding the last `retain_rollouts` rollouts'
//! transitions; each SAC update draws `real_ratio` of its batch from the dataset and the rest
//! from that buffer.
//!
//! Defaults are MOPO's (h = 5, λ = 1, 50,000 starts every 1,000 updates, 5 % real, SAC 2 × 256);
//! the paper tunes h ∈ {1, 5} and λ ∈ {0.5, 1, 5} per dataset. Predicted states terminate by
//! the env's rule (MOPO's per-env termination functions) where it has one.

use serde::{Deserialize, Serialize};

use super::dynamics::{DynamicsConfig, ModelBasedSac, ModelStep, RolloutPlan, TerminationRule, sac_config};
use super::offline::{OfflineAlgorithm, OfflineData};
use crate::nn::Actor;
use crate::nn::checkpoint::ActorKind;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MopoConfig {
    /// Rollout length h.
    pub rollout_length: usize,
    /// λ of the uncertainty penalty.
    pub penalty_coef: f64,
    pub rollout_batch_size: usize,
    pub rollout_every: u64,
    pub retain_rollouts: usize,
    /// Share of each batch drawn from the dataset.
    pub real_ratio: f64,
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    pub normalize_observations: bool,
    /// The dynamics ensemble (a `[model]` table).
    pub model: DynamicsConfig,
}

impl Default for MopoConfig {
    fn default() -> Self {
        Self {
            rollout_length: 5,
            penalty_coef: 1.0,
            rollout_batch_size: 50_000,
            rollout_every: 1000,
            retain_rollouts: 5,
            real_ratio: 0.05,
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            normalize_observations: true,
            model: DynamicsConfig::default(),
        }
    }
}

impl MopoConfig {
    pub fn check(&self) -> Result<(), String> {
        if !(self.penalty_coef.is_finite() && self.penalty_coef >= 0.0) {
            return Err(format!("mopo: penalty_coef = {} must be ≥ 0", self.penalty_coef));
        }
        self.model.check()
    }
}

pub struct Mopo {
    pub cfg: MopoConfig,
    pub learner: ModelBasedSac,
}

impl Mopo {
    /// Fits the dynamics ensemble on `data` (the slow part of construction), then sets up SAC;
    /// `termination` is the env's rule for predicted states (None: the model's learned head).
    pub fn new(data: &OfflineData, cfg: MopoConfig, seed: u64, termination: Option<TerminationRule>) -> Self {
        let sac =
            sac_config(&cfg.hidden, (cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr), cfg.gamma, cfg.tau, cfg.batch_size);
        let plan = RolloutPlan {
            length: cfg.rollout_length,
            starts: cfg.rollout_batch_size,
            every: cfg.rollout_every,
            retain: cfg.retain_rollouts,
            real_ratio: cfg.real_ratio,
        };
        Self { learner: ModelBasedSac::new(data, &cfg.model, sac, plan, seed, termination), cfg }
    }
}

impl OfflineAlgorithm for Mopo {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let lambda = self.cfg.penalty_coef as f32;
        let penalized = |s: &ModelStep, r: usize| (s.rewards[r] - lambda * s.aleatoric[r], s.costs[r], false);
        let mut metrics = self.learner.update(data, &penalized);
        // λ·max_i ‖σ_i‖ averaged over the last rollout's steps.
        metrics.insert(3, ("penalty", lambda as f64 * self.learner.last_rollout.aleatoric));
        metrics
    }

    fn actor(&self) -> Actor {
        self.learner.actor()
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
