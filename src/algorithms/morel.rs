//! MOReL (Kidambi et al. 2020, model-based offline RL on a pessimistic MDP): the learned
//! dynamics ensemble ([`super::dynamics`]) with an unknown state-action detector. A predicted
//! step whose ensemble disagreement max_{i,j} ‖μ_i − μ_j‖ exceeds the threshold τ enters the
//! absorbing HALT state: it is stored with reward −κ and ends the rollout. The policy is
//! optimized in that pessimistic MDP:
//!   r̃(s, a) = −κ and terminal   if disc(s, a) > τ;   r̂(s, a) otherwise
//! τ = `threshold_scale` × the `halt_quantile` quantile of disc over the dataset's own (s, a)
//! (up to `threshold_samples` of them). The default 0.9 was chosen on hopper-medium-replay
//! (results/offline-rl-locomotion.md): at 0.99 the HALT almost never fires.
//!
//! Chosen: SAC plans in the pessimistic MDP on short rollouts mixed with dataset transitions,
//! as MOPO does ([`super::mopo`]; MOReL: NPG on model rollouts of the episode's length), so the
//! two model-based learners differ only in how the model's uncertainty enters; τ from a
//! quantile of the dataset's disagreement (MOReL's code scales the dataset's maximum).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dynamics::{DynamicsConfig, ModelBasedSac, ModelStep, RolloutPlan, TerminationRule, sac_config};
use super::offline::{OfflineAlgorithm, OfflineData};
use super::sac::SacConfig;
use crate::nn::Actor;
use crate::nn::checkpoint::ActorKind;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MorelConfig {
    /// κ: the HALT reward is −κ.
    pub halt_penalty: f64,
    pub halt_quantile: f64,
    pub threshold_scale: f64,
    pub threshold_samples: usize,
    pub rollout_length: usize,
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

impl Default for MorelConfig {
    fn default() -> Self {
        Self {
            halt_penalty: 100.0,
            halt_quantile: 0.9,
            threshold_scale: 1.0,
            threshold_samples: 5000,
            rollout_length: 5,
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

impl MorelConfig {
    pub fn check(&self) -> Result<(), String> {
        if !(self.halt_penalty.is_finite() && self.halt_penalty >= 0.0) {
            return Err(format!("morel: halt_penalty = {} must be ≥ 0", self.halt_penalty));
        }
        if !(self.threshold_scale.is_finite() && self.threshold_scale > 0.0) {
            return Err(format!("morel: threshold_scale = {} must be > 0", self.threshold_scale));
        }
        if self.model.elites < 2 {
            return Err(format!("morel: its detector needs at least 2 elites (model.elites = {})", self.model.elites));
        }
        self.model.check()
    }
}

/// The `q` quantile of `values` (linear interpolation between order statistics).
pub fn quantile(mut values: Vec<f64>, q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (values.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    values[lo] + (values[hi] - values[lo]) * (pos - lo as f64)
}

pub struct Morel {
    pub cfg: MorelConfig,
    pub learner: ModelBasedSac,
    /// τ: disagreements above it halt.
    pub threshold: f64,
    /// The cost a halting step is stored with (MOReL-Lag's pessimism about cost; plain MOReL's
    /// SAC has no cost critic and never reads it).
    pub halt_cost: f32,
}

impl Morel {
    /// Fits the dynamics ensemble on `data`, sets τ from the dataset's disagreement (draws from
    /// `seed`'s stream 2, so the learner's own draws are MOPO's), then sets up SAC.
    pub fn new(data: &OfflineData, cfg: MorelConfig, seed: u64, termination: Option<TerminationRule>) -> Self {
        let sac = Self::sac_config(&cfg);
        Self::with_sac(data, cfg, sac, seed, termination)
    }

    /// The SAC that plans in the pessimistic MDP, as `cfg` sizes it.
    pub fn sac_config(cfg: &MorelConfig) -> SacConfig {
        sac_config(&cfg.hidden, (cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr), cfg.gamma, cfg.tau, cfg.batch_size)
    }

    /// [`Morel::new`] with a given SAC (MOReL-Lag's has cost critics).
    pub fn with_sac(
        data: &OfflineData,
        cfg: MorelConfig,
        sac: SacConfig,
        seed: u64,
        termination: Option<TerminationRule>,
    ) -> Self {
        let plan = RolloutPlan {
            length: cfg.rollout_length,
            starts: cfg.rollout_batch_size,
            every: cfg.rollout_every,
            retain: cfg.retain_rollouts,
            real_ratio: cfg.real_ratio,
        };
        let learner = ModelBasedSac::new(data, &cfg.model, sac, plan, seed, termination);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(2);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let idx = data.sample(&mut rng, cfg.threshold_samples.min(data.len()).max(1));
        let obs = OfflineData::gather(&data.observations, od, &idx);
        let act = OfflineData::gather(&data.actions, ad, &idx);
        let disc = learner.model.step(&obs, &act, &mut rng).disagreement;
        let threshold = cfg.threshold_scale * quantile(disc.iter().map(|&d| d as f64).collect(), cfg.halt_quantile);
        Self { cfg, learner, threshold, halt_cost: 0.0 }
    }
}

impl OfflineAlgorithm for Morel {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (tau, kappa, halt_cost) = (self.threshold as f32, self.cfg.halt_penalty as f32, self.halt_cost);
        let pessimistic = |s: &ModelStep, r: usize| {
            if s.disagreement[r] > tau { (-kappa, halt_cost, true) } else { (s.rewards[r], s.costs[r], false) }
        };
        let mut metrics = self.learner.update(data, &pessimistic);
        let last = self.learner.last_rollout;
        metrics.insert(3, ("halted_share", last.halted as f64 / last.transitions.max(1) as f64));
        metrics.insert(4, ("threshold", self.threshold));
        metrics
    }

    fn actor(&self) -> Actor {
        self.learner.actor()
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
