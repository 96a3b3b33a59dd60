//! TD3+BC (Fujimoto & Gu 2021), as CORL's `td3_bc.py` (spec §3.2): TD3 whose actor loss adds a
//! behaviour-cloning term, with the Q term scaled by its batch magnitude.
//!
//! Per update (batch B):
//!   ã' = clip(π̄(s') + clip(N(0, σ²), −c, c), −1, 1)
//!   y  = r + γ(1 − d)·min_j Q̄_j(s', ã');   L_Q = Σ_j mean (Q_j(s, a) − y)²
//! every `policy_freq`-th update:
//!   λ  = α / mean |Q_1(s, π(s))|  (detached)
//!   L_π = −λ·mean Q_1(s, π(s)) + mean ‖π(s) − a‖²;   then Polyak updates of critics and actor
//! The deterministic actor is the mean head tanh(μ(s)) of a tanh-Gaussian network, so it is
//! stored and evaluated like every other policy.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::offline::{OfflineAlgorithm, OfflineData, descend, normal, regress, scalar};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, QEnsemble, TanhGaussianActor, base_device, tensor2, train_device, values};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    pub alpha: f64,
    pub policy_noise: f32,
    pub noise_clip: f32,
    pub policy_freq: u64,
    pub reward_scale: f32,
    pub normalize_observations: bool,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            alpha: 2.5,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            reward_scale: 1.0,
            normalize_observations: true,
        }
    }
}

pub struct Td3Bc {
    pub cfg: Td3BcConfig,
    actor: TanhGaussianActor,
    actor_target: TanhGaussianActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    rng: ChaCha8Rng,
    updates: u64,
    last_actor_loss: f64,
}

impl Td3Bc {
    pub fn new(data: &OfflineData, cfg: Td3BcConfig, seed: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            actor_target: actor.valid(),
            critic_target: critic.valid(),
            actor,
            critic,
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            rng,
            updates: 0,
            last_actor_loss: 0.0,
            cfg,
        }
    }
}

impl OfflineAlgorithm for Td3Bc {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, ad) = (idx.len(), data.action_dim);
        let tb = data.batch(&idx, self.cfg.reward_scale, 1.0, false, &base);
        let c = self.cfg.noise_clip;
        let noise = (normal(&mut self.rng, bsz, ad, &base) * self.cfg.policy_noise).clamp(-c, c);
        let a_next = (self.actor_target.mean_action(tb.next_obs.clone()) + noise).clamp(-1.0, 1.0);
        let y = tb.rewards + tb.not_done * self.critic_target.min(tb.next_obs, a_next) * self.cfg.gamma as f32;
        let y = tensor2(values(y), bsz, 1, &device);

        let b = data.batch(&idx, self.cfg.reward_scale, 1.0, false, &device);
        let (critic, critic_loss) =
            regress(&mut self.critic_opt, self.cfg.critic_lr, self.critic.clone(), &b.obs, &b.actions, &y, 1.0);
        self.critic = critic;

        self.updates += 1;
        if self.updates.is_multiple_of(self.cfg.policy_freq.max(1)) {
            let pi = self.actor.mean_action(b.obs.clone());
            let q = self.critic.nets[0].forward(burn::tensor::Tensor::cat(vec![b.obs, pi.clone()], 1));
            let scale = self.cfg.alpha / (values(q.clone().abs().mean())[0] as f64).max(1e-6);
            let bc = (pi - b.actions).powi_scalar(2).sum_dim(1).mean() / ad as f32;
            let loss = q.mean() * (-scale as f32) + bc;
            self.last_actor_loss = scalar(loss.clone());
            self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), loss, None);
            let tau = self.cfg.tau as f32;
            self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
            self.actor_target = self.actor_target.clone().soft_update(&self.actor.valid(), tau);
        }
        vec![("critic_loss", critic_loss), ("actor_loss", self.last_actor_loss)]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
