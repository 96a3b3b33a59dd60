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

use burn::module::Module;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dynamics::{DynamicsConfig, DynamicsModel, TerminationRule, mixed_batch, rollout, start_states};
use super::offline::{OfflineAlgorithm, OfflineData};
use super::replay::Replay;
use super::sac::{Sac, SacConfig};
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

    /// SAC with this config's knobs (the rest are SAC's online-only settings, unused offline).
    pub fn sac(&self) -> SacConfig {
        SacConfig {
            hidden: self.hidden.clone(),
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
            alpha_lr: self.alpha_lr,
            gamma: self.gamma,
            tau: self.tau,
            batch_size: self.batch_size,
            ..SacConfig::default()
        }
    }
}

pub struct Mopo {
    pub cfg: MopoConfig,
    pub model: DynamicsModel,
    sac: Sac,
    buffer: Replay,
    rng: ChaCha8Rng,
    updates: u64,
    /// Mean penalty λ·max_i ‖σ_i‖ of the last rollout.
    last_penalty: f64,
}

impl Mopo {
    /// Fits the dynamics ensemble on `data` (the slow part of construction), then sets up SAC;
    /// `termination` is the env's rule for predicted states (None: the model's learned head).
    pub fn new(data: &OfflineData, cfg: MopoConfig, seed: u64, termination: Option<TerminationRule>) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1);
        let mut model = DynamicsModel::fit(data, &cfg.model, &mut rng);
        model.termination = termination;
        let capacity = cfg.rollout_batch_size * cfg.rollout_length * cfg.retain_rollouts;
        Self {
            sac: Sac::new(data.observation_dim, data.action_dim, cfg.sac(), seed),
            buffer: Replay::new(data.observation_dim, data.action_dim, capacity),
            model,
            rng,
            updates: 0,
            last_penalty: 0.0,
            cfg,
        }
    }

    fn refill(&mut self, data: &OfflineData) {
        let starts = start_states(data, self.cfg.rollout_batch_size, &mut self.rng);
        let lambda = self.cfg.penalty_coef as f32;
        let shape = |s: &super::dynamics::ModelStep, r: usize| (s.rewards[r] - lambda * s.aleatoric[r], false);
        let od = data.observation_dim;
        let sac = &mut self.sac;
        let mut act = |obs: &[f32]| sac.act(obs, obs.len() / od, false);
        let (_, aleatoric, _) =
            rollout(&self.model, starts, self.cfg.rollout_length, &mut act, &shape, &mut self.buffer, &mut self.rng);
        self.last_penalty = lambda as f64 * aleatoric;
    }
}

impl OfflineAlgorithm for Mopo {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        if self.updates.is_multiple_of(self.cfg.rollout_every.max(1)) {
            self.refill(data);
        }
        self.updates += 1;
        let b = mixed_batch(data, &self.buffer, self.cfg.batch_size, self.cfg.real_ratio, &mut self.rng);
        let s = self.sac.update(&b);
        let holdout = self.model.holdout_mse.iter().sum::<f64>() / self.model.holdout_mse.len().max(1) as f64;
        vec![
            ("critic_loss", s.critic_loss),
            ("actor_loss", s.actor_loss),
            ("alpha", s.alpha),
            ("penalty", self.last_penalty),
            ("model_holdout_mse", holdout),
            ("model_updates", self.model.updates as f64),
            ("model_transitions", self.buffer.len() as f64),
        ]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.sac.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
