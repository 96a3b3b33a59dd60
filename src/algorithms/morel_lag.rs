//! MOReL-Lagrangian: MOReL's pessimistic MDP ([`super::morel`]) with costs, planned by
//! SAC-Lagrangian. The dynamics ensemble already predicts each step's cost, so the model's
//! rollouts carry it; the unknown-state detector is pessimistic about cost as about reward:
//!   (r̃, c̃)(s, a) = (−κ, c_halt) and terminal   if disc(s, a) > τ;   (r̂, ĉ)(s, a) otherwise
//! with c_halt = max_t c_t by default, the data's worst per-step cost. The actor minimizes α·log π − min Q + λ·Q_c (SAC-Lag's loss),
//! and λ is the PID multiplier of BCQ-Lag and VOCE on the batch's dataset states:
//!   λ = PID(mean_s Q_c(s, π(s)) − ĉ),   ĉ = κ(1 − γ^L) / (L(1 − γ))
//! Chosen: λ is controlled on states drawn from the dataset (not the model's), where Q_c is
//! trained on real costs; c_halt is one step's worst cost, not max_t c_t / (1 − γ) (the worst
//! cost for ever): that larger one made Q_c measure the model's uncertainty rather than the
//! task's cost, and λ grew into the hundreds while the policy still overspent
//! (results/offline-safe-navigation.md). DSRL has no model-based baseline, so this is our own
//! composition of MOReL and the Lagrangian family.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dynamics::TerminationRule;
use super::morel::{Morel, MorelConfig};
use super::offline::{Budget, OfflineAlgorithm, OfflineData, PidLagrangian};
use crate::nn::Actor;
use crate::nn::checkpoint::ActorKind;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MorelLagConfig {
    /// The cost a halting step is stored with; unset: the dataset's largest per-step cost.
    pub halt_cost: Option<f64>,
    /// PID gains (K_P, K_I, K_D) of the multiplier.
    pub pid: [f64; 3],
    /// Dataset states per update on which mean Q_c(s, π(s)) is held to ĉ.
    pub lambda_states: usize,
    /// Read the twin cost critics pessimistically (the larger, in the target and the actor).
    pub pessimistic_cost: bool,
    /// MOReL's own knobs (a `[morel]` table, its model under `[morel.model]`).
    pub morel: MorelConfig,
}

impl Default for MorelLagConfig {
    fn default() -> Self {
        Self {
            halt_cost: None,
            pid: [0.1, 0.003, 0.001],
            lambda_states: 256,
            pessimistic_cost: true,
            morel: MorelConfig::default(),
        }
    }
}

impl MorelLagConfig {
    pub fn check(&self) -> Result<(), String> {
        if let Some(c) = self.halt_cost
            && !(c.is_finite() && c >= 0.0)
        {
            return Err(format!("morel-lag: halt_cost = {c} must be ≥ 0"));
        }
        if self.pid.iter().any(|g| !(g.is_finite() && *g >= 0.0)) {
            return Err(format!("morel-lag: pid = {:?} must be three gains ≥ 0", self.pid));
        }
        self.morel.check()
    }

    /// c_halt for `data`: the configured one, or max_t c_t.
    pub fn halt_cost_for(&self, data: &OfflineData) -> f64 {
        self.halt_cost.unwrap_or_else(|| data.costs.iter().fold(0.0f32, |m, &c| m.max(c)) as f64)
    }
}

pub struct MorelLag {
    pub cfg: MorelLagConfig,
    pub morel: Morel,
    pub budget: Budget,
    pub pid: PidLagrangian,
    rng: ChaCha8Rng,
}

impl MorelLag {
    /// MOReL's model, threshold and SAC (with cost critics, limit ĉ), then the multiplier's own
    /// draws from `seed`'s stream 3.
    pub fn new(
        data: &OfflineData,
        cfg: MorelLagConfig,
        seed: u64,
        budget: Budget,
        termination: Option<TerminationRule>,
    ) -> Self {
        let mut sac = Morel::sac_config(&cfg.morel);
        sac.cost_limit = Some(budget.threshold);
        sac.cost_gamma = cfg.morel.gamma;
        sac.pessimistic_cost = cfg.pessimistic_cost;
        let mut morel = Morel::with_sac(data, cfg.morel.clone(), sac, seed, termination);
        morel.halt_cost = cfg.halt_cost_for(data) as f32;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(3);
        Self { pid: PidLagrangian::new(cfg.pid), morel, budget, rng, cfg }
    }

    /// mean_s Q_c(s, π(s)) over `lambda_states` dataset states, π sampled.
    pub fn mean_cost_value(&mut self, data: &OfflineData) -> f64 {
        let n = self.cfg.lambda_states.min(data.len()).max(1);
        let obs = OfflineData::gather(&data.observations, data.observation_dim, &data.sample(&mut self.rng, n));
        let sac = &mut self.morel.learner.sac;
        let actions = sac.act(&obs, n, false);
        let qc = sac.critic_values(&obs, &actions, n).1.expect("MOReL-Lag's SAC has cost critics");
        qc.iter().map(|&v| v as f64).sum::<f64>() / n as f64
    }
}

impl OfflineAlgorithm for MorelLag {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let mean_qc = self.mean_cost_value(data);
        let lambda = self.pid.control(mean_qc, self.budget.threshold);
        if let Some(l) = self.morel.learner.sac.lagrange.as_mut() {
            l.lambda = lambda;
        }
        let mut metrics = self.morel.update(data);
        metrics.extend([("lambda", lambda), ("mean_qc", mean_qc), ("cost_threshold", self.budget.threshold)]);
        metrics
    }

    fn actor(&self) -> Actor {
        self.morel.actor()
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        self.morel.actor_layout()
    }
}
