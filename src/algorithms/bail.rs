//! BAIL, best-action imitation learning (Chen et al. 2020), as lanyavik/BAIL (spec §3.8): fit
//! an upper envelope V(s) of the dataset's Monte-Carlo returns, keep the transitions whose return
//! comes closest to the envelope, and clone their actions.
//!
//!   G_t = Σ_k γ^k r_{t+k}  over the rest of t's episode (time-limit ends bootstrapped, below)
//!   L_V = mean [ (V − G)²  if V ≥ G,  K·(G − V)²  otherwise ]          (K = 1000)
//!   ratio_t = G_t / V⁺(s_t),  V⁺ = V where V ≥ 1, e^{V − 1} below;  keep the top p of ratios
//!   L_π = mean ‖tanh(μ(s)) − a‖²  on the kept transitions (BC's loss)
//!
//! The run's update budget is split: the first `envelope_updates` fit V (Adam with weight
//! decay) on 80 % of the states, with the state of the highest return always among them; every
//! `validate_every` updates the loss on the other 20 % is measured, the best parameters are kept,
//! and the fit stops after `patience` checks in a row without improvement. The transitions are
//! then selected once with the best envelope, and the remaining updates clone them.
//!
//! Chosen where the reference differs: the policy is the suite's tanh-Gaussian mean with BC's
//! 256-256 layers (BAIL: a deterministic 400-300 actor); the fit runs for a number of updates
//! within the cell's budget rather than 50 epochs; an episode cut by the time limit gets its
//! tail bootstrapped with γ^{T−t}·G_{i*}, where i* is the state of the first half of the same
//! episode nearest (L2, normalized) to its last next-observation (BAIL's `calculate_mc_gain`
//! also subtracts a γ^1000-discounted overlap, which is below 10⁻⁴ of the tail here).

use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, ModuleOptimizer};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bc::{Bc, BcConfig};
use super::offline::{OfflineAlgorithm, OfflineData, descend, scalar, values_at};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, Mlp, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BailConfig {
    pub gamma: f64,
    /// The envelope's hidden layers, learning rate, weight decay and batch.
    pub envelope_hidden: Vec<usize>,
    pub envelope_lr: f64,
    pub envelope_weight_decay: f64,
    pub envelope_batch_size: usize,
    /// K of the asymmetric loss: how much more a return above the envelope costs.
    pub envelope_k: f64,
    /// Updates of the envelope fit (at most; it stops early on the validation loss).
    pub envelope_updates: u64,
    pub validate_every: u64,
    pub patience: u32,
    /// Fraction of transitions kept by their return-to-envelope ratio.
    pub keep_fraction: f64,
    /// The cloning step (its `normalize_observations` also applies to the envelope).
    pub bc: BcConfig,
}

impl Default for BailConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            envelope_hidden: vec![128, 128],
            envelope_lr: 3e-3,
            envelope_weight_decay: 0.02,
            envelope_batch_size: 800,
            envelope_k: 1000.0,
            envelope_updates: 2000,
            validate_every: 100,
            patience: 4,
            keep_fraction: 0.3,
            bc: BcConfig { batch_size: 1000, lr: 1e-3, ..BcConfig::default() },
        }
    }
}

/// Discounted returns to the end of each episode (plain Monte Carlo; no bootstrap).
pub fn mc_returns(rewards: &[f32], episodes: impl Iterator<Item = std::ops::Range<usize>>, gamma: f64) -> Vec<f64> {
    let mut g = vec![0.0; rewards.len()];
    for r in episodes {
        let mut acc = 0.0;
        for t in r.rev() {
            acc = rewards[t] as f64 + gamma * acc;
            g[t] = acc;
        }
    }
    g
}

/// The returns BAIL fits: Monte Carlo, with an episode that ended at the time limit (not by a
/// terminal) continued by the return of its first-half state nearest to where it stopped.
pub fn augmented_returns(data: &OfflineData, gamma: f64) -> Vec<f64> {
    let mut g = mc_returns(&data.rewards, data.episodes(), gamma);
    let od = data.observation_dim;
    for r in data.episodes() {
        let last = r.end - 1;
        if data.terminals[last] > 0.5 || data.timeouts[last] < 0.5 || r.len() < 2 {
            continue;
        }
        let end_state = &data.next_observations[last * od..(last + 1) * od];
        let half = r.start..r.start + r.len().div_ceil(2);
        let dist = |i: usize| -> f64 {
            data.observations[i * od..(i + 1) * od].iter().zip(end_state).map(|(a, b)| ((a - b) as f64).powi(2)).sum()
        };
        let nearest = half.min_by(|&a, &b| dist(a).total_cmp(&dist(b))).expect("an episode of ≥ 2 steps");
        let tail = g[nearest];
        for t in r.clone() {
            g[t] += gamma.powi((r.end - t) as i32) * tail;
        }
    }
    g
}

/// The asymmetric envelope loss on host values, for tests: mean of (v − g)² where v ≥ g and
/// k·(g − v)² where v < g.
pub fn envelope_loss(v: &[f64], g: &[f64], k: f64) -> f64 {
    v.iter().zip(g).map(|(&v, &g)| if v >= g { (v - g).powi(2) } else { k * (g - v).powi(2) }).sum::<f64>()
        / v.len().max(1) as f64
}

/// Indices of the `fraction` of transitions with the highest G / V⁺ (V⁺ = V where V ≥ 1, e^{V−1}
/// below), in index order; at least one.
pub fn select(g: &[f64], v: &[f64], fraction: f64) -> Vec<usize> {
    let ratio: Vec<f64> = g.iter().zip(v).map(|(&g, &v)| g / if v >= 1.0 { v } else { (v - 1.0).exp() }).collect();
    let mut order: Vec<usize> = (0..g.len()).collect();
    order.sort_by(|&a, &b| ratio[b].total_cmp(&ratio[a]).then(a.cmp(&b)));
    let n = ((g.len() as f64 * fraction).round() as usize).clamp(1, g.len().max(1));
    let mut keep: Vec<usize> = order.into_iter().take(n).collect();
    keep.sort_unstable();
    keep
}

pub struct Bail {
    pub cfg: BailConfig,
    envelope: Mlp,
    best: Option<(f64, Mlp)>,
    checks_without_gain: u32,
    envelope_opt: ModuleOptimizer,
    returns: Vec<f64>,
    train: Vec<usize>,
    validation: Vec<usize>,
    cursor: usize,
    rng: ChaCha8Rng,
    seed: u64,
    /// The cloner: untrained until the selection, then fed the kept transitions.
    bc: Bc,
    phase: Phase,
    updates: u64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    Envelope,
    Cloning,
}

impl Bail {
    pub fn new(data: &OfflineData, cfg: BailConfig, seed: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let sizes: Vec<usize> =
            std::iter::once(data.observation_dim).chain(cfg.envelope_hidden.iter().copied()).chain([1]).collect();
        // BAIL's head starts at a tenth of its initial scale.
        let envelope = Mlp::new(&sizes, &mut rng, &device).scale_last(0.1);
        let returns = augmented_returns(data, cfg.gamma);
        let mut order: Vec<usize> = (0..data.len()).collect();
        order.shuffle(&mut rng);
        let n_val = data.len() / 5;
        let mut validation: Vec<usize> = order[..n_val].to_vec();
        let mut train: Vec<usize> = order[n_val..].to_vec();
        // The highest return is what the envelope must reach: it is always fitted.
        let top = (0..returns.len()).max_by(|&a, &b| returns[a].total_cmp(&returns[b]));
        if let Some(pos) = top.and_then(|t| validation.iter().position(|&i| i == t)) {
            train.push(validation.swap_remove(pos));
        }
        if validation.is_empty() {
            validation = train.clone();
        }
        let envelope_opt = AdamConfig::new()
            .with_epsilon(1e-8)
            .with_weight_decay(Some(WeightDecayConfig::new(cfg.envelope_weight_decay as f32)))
            .init();
        let bc = Bc::new(data, cfg.bc.clone(), seed, None);
        Self {
            envelope,
            best: None,
            checks_without_gain: 0,
            envelope_opt,
            returns,
            train,
            validation,
            cursor: 0,
            rng,
            seed,
            bc,
            phase: Phase::Envelope,
            updates: 0,
            cfg,
        }
    }

    fn envelope_step(&mut self, data: &OfflineData) -> f64 {
        let device = train_device();
        // Epochs over the training states, reshuffled each time round.
        let b = self.cfg.envelope_batch_size.min(self.train.len()).max(1);
        if self.cursor + b > self.train.len() {
            self.train.shuffle(&mut self.rng);
            self.cursor = 0;
        }
        let idx: Vec<usize> = self.train[self.cursor..self.cursor + b].to_vec();
        self.cursor += b;
        let g = tensor2(idx.iter().map(|&i| self.returns[i] as f32).collect(), b, 1, &device);
        let v = self.envelope.forward(data.observations_at(&idx, &device));
        let diff = v - g;
        let above = diff.clone().detach().greater_equal_elem(0.0).float();
        let weight = above.clone() + (above.neg().add_scalar(1.0)) * self.cfg.envelope_k as f32;
        let loss = (weight * diff.powi_scalar(2)).mean();
        let value = scalar(loss.clone());
        self.envelope = descend(&mut self.envelope_opt, self.cfg.envelope_lr, self.envelope.clone(), loss, None);
        value
    }

    /// Measures the held-out loss; returns whether the fit should stop.
    fn validate(&mut self, data: &OfflineData) -> bool {
        let v = values_at(&self.envelope, data, &self.validation, false);
        let g: Vec<f64> = self.validation.iter().map(|&i| self.returns[i]).collect();
        let loss = envelope_loss(&v, &g, self.cfg.envelope_k);
        match &self.best {
            Some((best, _)) if loss >= *best => self.checks_without_gain += 1,
            _ => {
                self.best = Some((loss, self.envelope.clone()));
                self.checks_without_gain = 0;
            }
        }
        self.checks_without_gain >= self.cfg.patience
    }

    /// Picks the transitions to clone with the best envelope and starts cloning them.
    fn start_cloning(&mut self, data: &OfflineData) {
        let net = self.best.as_ref().map_or(&self.envelope, |(_, n)| n);
        let all: Vec<usize> = (0..data.len()).collect();
        let v = values_at(net, data, &all, false);
        let keep = select(&self.returns, &v, self.cfg.keep_fraction);
        self.bc = Bc::new(data, self.cfg.bc.clone(), self.seed, Some(keep));
        self.phase = Phase::Cloning;
    }
}

impl OfflineAlgorithm for Bail {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        self.updates += 1;
        if self.phase == Phase::Envelope {
            let loss = self.envelope_step(data);
            let checked = self.updates.is_multiple_of(self.cfg.validate_every.max(1));
            let stop = checked && self.validate(data);
            if stop || self.updates >= self.cfg.envelope_updates {
                self.start_cloning(data);
                return vec![("envelope_loss", loss), ("kept", self.bc.kept() as f64)];
            }
            return vec![("envelope_loss", loss)];
        }
        self.bc.update(data)
    }

    fn actor(&self) -> Actor {
        self.bc.actor()
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.bc.hidden.clone(), ActorKind::TanhGaussian)
    }
}
