//! BCQ, batch-constrained Q-learning (Fujimoto et al. 2019; sfujim/BCQ `continuous_BCQ/BCQ.py`,
//! spec §3.9): a conditional VAE of the data proposes actions, a perturbation network nudges each
//! by at most φ, and the critics learn only on such actions.
//!
//! Per update (batch B, N = `sample_action_num` candidates per next state):
//!   VAE:   L = mean ‖Dec(s, z) − a‖² + β·KL,  z ~ q(z|s, a)
//!   a'_k = ξ̄(s', Dec(s', z_k)),  z_k ~ N(0, I) clipped to ±0.5
//!   q    = max_k [λ·min(Q̄1, Q̄2) + (1 − λ)·max(Q̄1, Q̄2)](s', a'_k)
//!   y    = r + γ(1 − d)·q;   L_Q = Σ_j mean (Q_j(s, a) − y)²
//!   actor: L_ξ = −mean Q1(s, ξ(s, Dec(s, z)))   (decoder detached)
//!   Polyak targets for the critics and ξ.
//! Acting: `select_candidates` decoded, perturbed actions per state, the argmax of Q1 (the paper
//! draws 100 latents per call; here they are a fixed set, so evaluation is deterministic).
//! BCQ-Lag (`bcq_lag`) adds a cost critic and a PID multiplier to the same update.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::offline::{OfflineAlgorithm, OfflineData, descend, host, normal, regress, repeat_rows, scalar, vae_step};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{
    Actor, BcqActor, BcqSelectActor, EnsembleAdam, Mlp, QEnsemble, Vae, base_device, tensor2, train_device,
};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BcqConfig {
    /// Hidden widths of the perturbation network and of each critic.
    pub hidden: Vec<usize>,
    pub vae_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Candidate actions per next state in the backup.
    pub sample_action_num: usize,
    /// Candidate actions per state when acting.
    pub select_candidates: usize,
    pub phi: f32,
    pub lambda_soft: f32,
    pub beta_kl: f32,
    pub reward_scale: f32,
    pub normalize_observations: bool,
}

impl Default for BcqConfig {
    /// The paper's (sfujim/BCQ `main.py`).
    fn default() -> Self {
        Self {
            hidden: vec![400, 300],
            vae_hidden: vec![750, 750],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 100,
            sample_action_num: 10,
            select_candidates: 100,
            phi: 0.05,
            lambda_soft: 0.75,
            beta_kl: 0.5,
            reward_scale: 1.0,
            normalize_observations: false,
        }
    }
}

/// Perturbs `action` by at most φ·tanh(ξ(s, a)), clipped to the action box.
pub fn perturb(net: &Mlp, obs: Tensor<2>, action: Tensor<2>, phi: f32) -> Tensor<2> {
    let delta = net.forward(Tensor::cat(vec![obs, action.clone()], 1)).tanh() * phi;
    (action + delta).clamp(-1.0, 1.0)
}

/// Decoded actions at `obs` with the prior's latent drawn from `rng`, clipped to ±0.5.
pub fn propose(rng: &mut ChaCha8Rng, vae: &Vae, obs: Tensor<2>, device: &Device) -> Tensor<2> {
    let rows = obs.dims()[0];
    let z = normal(rng, rows, vae.latent_dim, device).clamp(-0.5, 0.5);
    vae.decode(obs, z)
}

/// BCQ's soft clipped double-Q value of [B·N, 1] candidates (N per state, state-major), the
/// max over each state's N: [B, 1]. The weight λ goes on the smaller of (q1, q2), or on the
/// larger if `pessimistic` (a cost read as a worst case).
pub fn soft_clipped_max(q1: Tensor<2>, q2: Tensor<2>, lambda: f32, pessimistic: bool, bsz: usize) -> Tensor<2> {
    let rows = q1.dims()[0];
    let (low, high) = (q1.clone().min_pair(q2.clone()), q1.max_pair(q2));
    let q = if pessimistic { high * lambda + low * (1.0 - lambda) } else { low * lambda + high * (1.0 - lambda) };
    q.reshape([bsz, rows / bsz]).max_dim(1)
}

pub struct Bcq {
    pub cfg: BcqConfig,
    vae: Vae,
    perturbation: Mlp,
    perturbation_target: Mlp,
    critic: QEnsemble,
    critic_target: QEnsemble,
    vae_opt: ModuleOptimizer,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    rng: ChaCha8Rng,
}

impl Bcq {
    pub fn new(data: &OfflineData, cfg: BcqConfig, seed: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let vae = Vae::new(od, ad, &cfg.vae_hidden, &mut rng, &device);
        let sizes: Vec<usize> = std::iter::once(od + ad).chain(cfg.hidden.iter().copied()).chain([ad]).collect();
        let perturbation = Mlp::new(&sizes, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            perturbation_target: perturbation.valid(),
            critic_target: critic.valid(),
            vae,
            perturbation,
            critic,
            vae_opt: adam(),
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            rng,
            cfg,
        }
    }
}

impl OfflineAlgorithm for Bcq {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, n) = (idx.len(), self.cfg.sample_action_num.max(1));
        let rs = self.cfg.reward_scale;
        let b = data.batch(&idx, rs, 1.0, false, &device);

        // 1. VAE.
        let vae_loss_value =
            vae_step(&mut self.vae, &mut self.vae_opt, self.cfg.vae_lr, self.cfg.beta_kl, &mut self.rng, &b);

        // 2. Critics on the candidates' soft clipped double-Q backup (plain device).
        let tb = data.batch(&idx, rs, 1.0, false, &base);
        let vae_v = self.vae.valid();
        let next_rep = repeat_rows(tb.next_obs.clone(), n);
        let proposed = propose(&mut self.rng, &vae_v, next_rep.clone(), &base);
        let a_next = perturb(&self.perturbation_target, next_rep.clone(), proposed, self.cfg.phi);
        let q = self.critic_target.forward(next_rep, a_next);
        let [q1, q2]: [Tensor<2>; 2] = q.try_into().expect("twin critics");
        let backup = soft_clipped_max(q1, q2, self.cfg.lambda_soft, false, bsz);
        let y = tb.rewards + tb.not_done * backup * self.cfg.gamma as f32;
        let y = tensor2(host(y), bsz, 1, &device);
        let (critic, critic_loss) =
            regress(&mut self.critic_opt, self.cfg.critic_lr, self.critic.clone(), &b.obs, &b.actions, &y, 1.0);
        self.critic = critic;

        // 3. Perturbation actor on the first critic (VAE proposals detached).
        let proposed = propose(&mut self.rng, &vae_v, data.observations_at(&idx, &base), &base);
        let proposed = tensor2(host(proposed), bsz, data.action_dim, &device);
        let a = perturb(&self.perturbation, b.obs.clone(), proposed, self.cfg.phi);
        let q1 = self.critic.nets[0].forward(Tensor::cat(vec![b.obs, a], 1));
        let actor_loss = q1.mean().neg();
        let actor_loss_value = scalar(actor_loss.clone());
        self.perturbation =
            descend(&mut self.actor_opt, self.cfg.actor_lr, self.perturbation.clone(), actor_loss, None);

        // 4. Polyak targets.
        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.perturbation_target = self.perturbation_target.clone().soft_update(&self.perturbation.valid(), tau);
        vec![("vae_loss", vae_loss_value), ("critic_loss", critic_loss), ("actor_loss", actor_loss_value)]
    }

    fn actor(&self) -> Actor {
        let bcq = BcqActor {
            decoder: self.vae.decoder.valid(),
            perturbation: self.perturbation.valid(),
            action_dim: self.vae.latent_dim / 2,
            latent_dim: self.vae.latent_dim,
        };
        let net = BcqSelectActor { bcq, critic: self.critic.nets[0].valid(), candidates: self.cfg.select_candidates };
        Actor::BcqSelect { net, phi: self.cfg.phi }
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        let kind = ActorKind::BcqSelect {
            vae_hidden: self.cfg.vae_hidden.clone(),
            phi: self.cfg.phi,
            critic_hidden: self.cfg.hidden.clone(),
            candidates: self.cfg.select_candidates,
        };
        (self.cfg.hidden.clone(), kind)
    }
}
