//! Behaviour cloning: regress the policy's deterministic action tanh(μ(s)) onto the dataset's
//! actions (mean squared error), as CORL's BC. Observations are standardized with the dataset's
//! own statistics, stored in the checkpoint.
//!
//!   L = mean ‖tanh(μ_θ(s)) − a‖²  over minibatches of (s, a) from the dataset

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::datasets::Flat;
use crate::nn::{Normalizer, TanhGaussianActor, clip_global_norm, tensor2, train_device, values};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    pub max_grad_norm: Option<f32>,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self { hidden: vec![256, 256], lr: 3e-4, batch_size: 256, max_grad_norm: None }
    }
}

pub struct Bc {
    pub cfg: BcConfig,
    pub actor: TanhGaussianActor,
    pub normalizer: Normalizer,
    opt: burn::optim::ModuleOptimizer,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    obs_dim: usize,
    act_dim: usize,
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

impl Bc {
    pub fn new(flat: &Flat, cfg: BcConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let device = train_device();
        let (od, ad) = (flat.observation_dim, flat.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let normalizer = dataset_normalizer(flat);
        // Normalize once; minibatches then only gather rows.
        let mut obs = Vec::with_capacity(flat.observations.len());
        for row in flat.observations.chunks(od) {
            normalizer.apply(row, &mut obs);
        }
        Self {
            opt: AdamConfig::new().with_epsilon(1e-8).init(),
            cfg,
            actor,
            normalizer,
            rng,
            obs,
            obs_dim: od,
            act_dim: ad,
        }
    }

    /// One gradient step; returns the loss.
    pub fn update(&mut self, flat: &Flat) -> f64 {
        let (od, ad, b) = (self.obs_dim, self.act_dim, self.cfg.batch_size);
        let device = train_device();
        let (mut o, mut a) = (Vec::with_capacity(b * od), Vec::with_capacity(b * ad));
        for _ in 0..b {
            let i = self.rng.random_range(0..flat.len());
            o.extend_from_slice(&self.obs[i * od..(i + 1) * od]);
            a.extend_from_slice(&flat.actions[i * ad..(i + 1) * ad]);
        }
        let pred = self.actor.mean_action(tensor2(o, b, od, &device));
        let loss = (pred - tensor2(a, b, ad, &device)).powi_scalar(2).sum_dim(1).mean();
        let value = values(loss.clone())[0] as f64;
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.actor);
        if let Some(c) = self.cfg.max_grad_norm {
            clip_global_norm(&mut grads, &self.actor.param_ids(), c);
        }
        self.actor = self.opt.step(self.cfg.lr, self.actor.clone(), grads);
        value
    }

    pub fn policy(&self) -> TanhGaussianActor {
        self.actor.valid()
    }
}
