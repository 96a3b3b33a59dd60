//! BCQ-Lagrangian (OSRL `bcql.py`, spec §4.2): batch-constrained Q-learning — actions proposed
//! by a conditional VAE of the data and nudged by a small perturbation network — with a cost
//! critic and a PID Lagrange multiplier that prices Q_c above the per-state threshold ĉ.
//!
//! Per update (batch B, N = 10 candidate actions per next state):
//!   VAE:   L = mean ‖Dec(s, z) − a‖² + β·KL,  z ~ q(z|s, a)
//!   a'_k = ξ̄(s', Dec(s', z_k)),  z_k ~ N(0, I) clipped to ±0.5
//!   q    = 0.75·min(q1, q2) + 0.25·max(q1, q2) over the two target lists, max over the N candidates
//!   y    = r + γ(1 − d)·q;   y_c = c + γ(1 − d)·q_c  (OSRL drops the done mask on costs: flag)
//!   actor: a = ξ(s, Dec(s, z)); λ = PID(mean Q_c(s, a) − ĉ);
//!          L_ξ = −mean min(q1, q2)(s, a) + mean λ·(min(qc1, qc2)(s, a) − ĉ)
//! Chosen: the perturbation network has ReLU hidden layers (OSRL: Tanh); evaluation acts with
//! the decoder at z = 0 (OSRL samples one z), which is deterministic.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bcq::{perturb, propose, soft_clipped_max};
use super::offline::{
    Budget, OfflineAlgorithm, OfflineData, PidLagrangian, descend, host, regress_both, repeat_rows, scalar, vae_step,
};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, BcqActor, EnsembleAdam, Mlp, QEnsemble, Vae, base_device, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BcqLagConfig {
    pub hidden: Vec<usize>,
    pub vae_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Networks per list of the double ensemble (2 → 4 reward and 4 cost networks).
    pub num_q: usize,
    pub sample_action_num: usize,
    pub phi: f32,
    pub lambda_soft: f32,
    pub beta_kl: f32,
    /// PID gains (K_P, K_I, K_D).
    pub pid: [f64; 3],
    pub reward_scale: f32,
    pub cost_scale: f32,
    /// Read the cost lists pessimistically: the soft clipped backup's weight `lambda_soft` on
    /// the larger list, and the larger one in the actor's Q_c (OSRL: the smaller, as for rewards,
    /// an optimism that compounds through the backup; results/offline-safe-navigation.md).
    pub pessimistic_cost: bool,
    /// OSRL's cost backup without the done mask.
    pub cost_without_done_mask: bool,
    /// OSRL's `done = terminal | timeout`.
    pub done_on_timeout: bool,
    pub normalize_observations: bool,
}

impl Default for BcqLagConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            vae_hidden: vec![400, 400],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 512,
            num_q: 2,
            sample_action_num: 10,
            phi: 0.05,
            lambda_soft: 0.75,
            beta_kl: 0.5,
            pid: [0.1, 0.003, 0.001],
            reward_scale: 0.1,
            cost_scale: 1.0,
            pessimistic_cost: false,
            cost_without_done_mask: false,
            done_on_timeout: false,
            normalize_observations: false,
        }
    }
}

pub struct BcqLag {
    pub cfg: BcqLagConfig,
    pub budget: Budget,
    vae: Vae,
    perturbation: Mlp,
    perturbation_target: Mlp,
    critic: QEnsemble,
    critic_target: QEnsemble,
    cost_critic: QEnsemble,
    cost_target: QEnsemble,
    vae_opt: ModuleOptimizer,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    cost_opt: EnsembleAdam,
    pub pid: PidLagrangian,
    rng: ChaCha8Rng,
    latent_dim: usize,
}

impl BcqLag {
    pub fn new(data: &OfflineData, cfg: BcqLagConfig, seed: u64, budget: Budget) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let vae = Vae::new(od, ad, &cfg.vae_hidden, &mut rng, &device);
        let sizes: Vec<usize> = std::iter::once(od + ad).chain(cfg.hidden.iter().copied()).chain([ad]).collect();
        let perturbation = Mlp::new(&sizes, &mut rng, &device);
        let critic = QEnsemble::new(2 * cfg.num_q, od, ad, &cfg.hidden, &mut rng, &device);
        let cost_critic = QEnsemble::new(2 * cfg.num_q, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            latent_dim: vae.latent_dim,
            perturbation_target: perturbation.valid(),
            critic_target: critic.valid(),
            cost_target: cost_critic.valid(),
            vae,
            perturbation,
            critic,
            cost_critic,
            vae_opt: adam(),
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            cost_opt: EnsembleAdam::new(),
            pid: PidLagrangian::new(cfg.pid),
            rng,
            budget,
            cfg,
        }
    }

    /// BCQ's soft clipped double-Q backup value over N candidates per next state: [B, 1];
    /// `pessimistic` puts the weight `lambda_soft` on the larger list instead of the smaller.
    fn backup(
        &self,
        target: &QEnsemble,
        next_rep: Tensor<2>,
        a_next: Tensor<2>,
        bsz: usize,
        pessimistic: bool,
    ) -> Tensor<2> {
        let (q1, q2) = target.double_min(next_rep, a_next);
        soft_clipped_max(q1, q2, self.cfg.lambda_soft, pessimistic, bsz)
    }
}

impl OfflineAlgorithm for BcqLag {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, n) = (idx.len(), self.cfg.sample_action_num.max(1));
        let (rs, cs, dt) = (self.cfg.reward_scale, self.cfg.cost_scale, self.cfg.done_on_timeout);
        let b = data.batch(&idx, rs, cs, dt, &device);

        // 1. VAE.
        let vae_loss_value =
            vae_step(&mut self.vae, &mut self.vae_opt, self.cfg.vae_lr, self.cfg.beta_kl, &mut self.rng, &b);

        // 2–3. Reward and cost critics on the candidates' soft clipped double-Q backup.
        let tb = data.batch(&idx, rs, cs, dt, &base);
        let vae_v = self.vae.valid();
        let next_rep = repeat_rows(tb.next_obs.clone(), n);
        let proposed = propose(&mut self.rng, &vae_v, next_rep.clone(), &base);
        let a_next = perturb(&self.perturbation_target, next_rep.clone(), proposed, self.cfg.phi);
        let gamma = self.cfg.gamma as f32;
        let y = tb.rewards
            + tb.not_done.clone()
                * self.backup(&self.critic_target, next_rep.clone(), a_next.clone(), bsz, false)
                * gamma;
        let cost_mask = if self.cfg.cost_without_done_mask { tb.not_done.ones_like() } else { tb.not_done };
        let yc = tb.costs
            + cost_mask * self.backup(&self.cost_target, next_rep, a_next, bsz, self.cfg.pessimistic_cost) * gamma;
        let (y, yc) = (tensor2(host(y), bsz, 1, &device), tensor2(host(yc), bsz, 1, &device));
        let ((critic, critic_loss), (cost_critic, cost_loss)) = regress_both(
            (&mut self.critic_opt, &mut self.cost_opt),
            self.cfg.critic_lr,
            self.critic.clone(),
            self.cost_critic.clone(),
            (&b.obs, &b.actions),
            (&y, &yc),
        );
        (self.critic, self.cost_critic) = (critic, cost_critic);

        // 4. Perturbation actor against the PID-priced cost (VAE proposals detached).
        let proposed = propose(&mut self.rng, &vae_v, data.observations_at(&idx, &base), &base);
        let proposed = tensor2(host(proposed), bsz, data.action_dim, &device);
        let a = perturb(&self.perturbation, b.obs.clone(), proposed, self.cfg.phi);
        let (q1, q2) = self.critic.double_min(b.obs.clone(), a.clone());
        let (c1, c2) = self.cost_critic.double_min(b.obs, a);
        let qc = if self.cfg.pessimistic_cost { c1.max_pair(c2) } else { c1.min_pair(c2) };
        let mean_qc = scalar(qc.clone().detach().mean());
        let lambda = self.pid.control(mean_qc, self.budget.threshold) as f32;
        let actor_loss = q1.min_pair(q2).mean().neg() + (qc - self.budget.threshold as f32).mean() * lambda;
        let actor_loss_value = scalar(actor_loss.clone());
        self.perturbation =
            descend(&mut self.actor_opt, self.cfg.actor_lr, self.perturbation.clone(), actor_loss, None);

        // 5. Polyak targets.
        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.cost_target = self.cost_target.clone().soft_update(&self.cost_critic.valid(), tau);
        self.perturbation_target = self.perturbation_target.clone().soft_update(&self.perturbation.valid(), tau);
        vec![
            ("vae_loss", vae_loss_value),
            ("critic_loss", critic_loss),
            ("cost_critic_loss", cost_loss),
            ("actor_loss", actor_loss_value),
            ("qc", mean_qc),
            ("lambda", lambda as f64),
        ]
    }

    fn actor(&self) -> Actor {
        let net = BcqActor {
            decoder: self.vae.decoder.valid(),
            perturbation: self.perturbation.valid(),
            action_dim: self.vae.latent_dim / 2,
            latent_dim: self.latent_dim,
        };
        Actor::Bcq { net, phi: self.cfg.phi }
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::Bcq { vae_hidden: self.cfg.vae_hidden.clone(), phi: self.cfg.phi })
    }
}
