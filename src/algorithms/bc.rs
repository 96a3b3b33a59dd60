//! Behaviour cloning and BC-Safe: regress the policy's deterministic action tanh(μ(s)) onto the
//! dataset's actions (mean squared error), as CORL's and OSRL's BC (spec §3.1, §4.1).
//! BC-Safe clones only the trajectories whose undiscounted episode cost is within the limit κ
//! (OSRL's `safe` filter); it is retrained per κ. BC-Safe conditioned on κ (one policy for every
//! limit) draws its rows as `bc_safe_conditioned` says.
//!
//!   L = mean ‖tanh(μ_θ(s)) − a‖²  over minibatches of (s, a) from the kept transitions

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bc_safe_conditioned::{self, LimitDraws};
use super::offline::{OfflineAlgorithm, OfflineData, descend, scalar};
use crate::datasets::Flat;
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, Normalizer, TanhGaussianActor, block_grads, clip_global_norm, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    pub max_grad_norm: Option<f32>,
    pub normalize_observations: bool,
    /// Row blocks per minibatch, each block's forward and backward on its own rayon task
    /// (`nn::block_grads`): 2 uses a second core for this single network. Results differ from
    /// 1 block only by rounding, and do not depend on the thread count.
    pub row_blocks: usize,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch_size: 256,
            max_grad_norm: None,
            normalize_observations: true,
            row_blocks: 1,
        }
    }
}

pub struct Bc {
    pub cfg: BcConfig,
    pub actor: TanhGaussianActor,
    opt: ModuleOptimizer,
    rng: ChaCha8Rng,
    rows: Rows,
}

/// Where minibatch rows come from.
enum Rows {
    /// Uniformly from these transitions (all, or those of the safe trajectories).
    Kept(Vec<usize>),
    /// With a drawn cost limit each, from the trajectories within it (BC-Safe conditioned).
    EveryLimit(LimitDraws),
}

/// The dataset's per-dimension mean and variance as a normalizer.
pub fn dataset_normalizer(flat: &Flat) -> Normalizer {
    let od = flat.observation_dim;
    let n = flat.len().max(1) as f64;
    let mut norm = Normalizer::new(od);
    for d in 0..od {
        let mean = (0..flat.len()).map(|i| flat.observations[i * od + d] as f64).sum::<f64>() / n;
        let var = (0..flat.len()).map(|i| (flat.observations[i * od + d] as f64 - mean).powi(2)).sum::<f64>() / n;
        norm.mean[d] = mean;
        norm.var[d] = var;
    }
    norm.count = n;
    norm
}

/// Transition indices of the episodes whose total cost is at most `limit` (BC-Safe's filter).
pub fn safe_transitions(data: &OfflineData, limit: f64) -> Vec<usize> {
    data.episodes().filter(|r| crate::datasets::total(&data.costs[r.clone()]) <= limit).flatten().collect()
}

impl Bc {
    /// `keep`: the transitions to clone (None: all of them); the caller makes sure it is not
    /// empty (a BC-Safe run with no trajectory within κ is an error it reports).
    pub fn new(data: &OfflineData, cfg: BcConfig, seed: u64, keep: Option<Vec<usize>>) -> Self {
        let keep = keep.unwrap_or_else(|| (0..data.len()).collect());
        Self::with_rows(data, cfg, seed, Rows::Kept(keep))
    }

    /// BC-Safe conditioned on the cost limit, on a dataset widened by
    /// `bc_safe_conditioned::limit_flat`.
    pub fn every_limit(data: &OfflineData, cfg: BcConfig, seed: u64) -> Self {
        Self::with_rows(data, cfg, seed, Rows::EveryLimit(LimitDraws::new(data)))
    }

    fn with_rows(data: &OfflineData, cfg: BcConfig, seed: u64, rows: Rows) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor =
            TanhGaussianActor::new(data.observation_dim, data.action_dim, &cfg.hidden, &mut rng, &train_device());
        Self { opt: AdamConfig::new().with_epsilon(1e-8).init(), cfg, actor, rng, rows }
    }

    /// How many transitions the rows are drawn from.
    pub fn kept(&self) -> usize {
        match &self.rows {
            Rows::Kept(keep) => keep.len(),
            Rows::EveryLimit(draws) => draws.transitions(),
        }
    }
}

impl OfflineAlgorithm for Bc {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let device = train_device();
        let n = self.cfg.batch_size;
        let (idx, limits) = match &self.rows {
            Rows::Kept(keep) => ((0..n).map(|_| keep[self.rng.random_range(0..keep.len())]).collect(), None),
            Rows::EveryLimit(draws) => {
                let (idx, limits) = draws.draw(&mut self.rng, n);
                (idx, Some(limits))
            }
        };
        let observations = |start: usize, len: usize| match &limits {
            None => data.observations_at(&idx[start..start + len], &device),
            Some(k) => {
                bc_safe_conditioned::observations_at(data, &idx[start..start + len], &k[start..start + len], &device)
            }
        };
        if self.cfg.row_blocks <= 1 {
            let pred = self.actor.mean_action(observations(0, n));
            let loss = (pred - data.actions_at(&idx, &device)).powi_scalar(2).sum_dim(1).mean();
            let value = scalar(loss.clone());
            self.actor = descend(&mut self.opt, self.cfg.lr, self.actor.clone(), loss, self.cfg.max_grad_norm);
            return vec![("loss", value)];
        }
        // Each block's share: Σ over its rows / the batch size, so the blocks sum to the mean.
        let (mut grads, parts) = block_grads(&self.actor, n, self.cfg.row_blocks, |actor, start, len| {
            let pred = actor.mean_action(observations(start, len));
            let loss =
                (pred - data.actions_at(&idx[start..start + len], &device)).powi_scalar(2).sum_dim(1).sum() / n as f32;
            let value = scalar(loss.clone());
            (loss, value)
        });
        if let Some(c) = self.cfg.max_grad_norm {
            clip_global_norm(&mut grads, &self.actor, c);
        }
        self.actor = self.opt.step(self.cfg.lr, self.actor.clone(), grads);
        vec![("loss", parts.iter().sum())]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
