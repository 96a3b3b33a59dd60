//! BEAR-Lagrangian (OSRL `bearl.py`, spec §4.3; DSRL's baseline): BEAR's MMD support constraint
//! with a cost critic and the PID Lagrange multiplier that prices Q_c above the per-state
//! threshold ĉ, as BCQ-Lag does.
//!
//! Per update (batch B, M = `sample_action_num` target samples, N = `mmd_samples`):
//!   VAE:   L = mean ‖Dec(s, z) − a‖² + β·KL
//!   a'_k ~ π̄(·|s'),  q = max_k [λ·min + (1 − λ)·max](Q̄ lists)(s', a'_k),  y = r + γ(1 − d)·q;
//!   y_c likewise on the cost lists (`pessimistic_cost`: λ on the larger)
//!   MMD(s) over N raw decoder samples and N raw actor samples (Gaussian kernel, σ = 50)
//!   actor at the first sample a₀ = tanh(u₀): λ_PID = PID(mean Q_c(s, a₀) − ĉ);
//!     L_π = mean [−min(Q lists)(s, a₀) + e^{log α}·(MMD − ε)] + mean λ_PID·(Q_c(s, a₀) − ĉ)
//!     (the MMD term alone for the first `warmup_updates`)
//!   log α ← clamp(log α + lr_α·e^{log α}·mean(MMD − ε), −5, 5)   (a plain step, as OSRL)
//!   Polyak targets for the critics, the cost critics and the actor.
//! Acting: the deterministic tanh(μ), as OSRL's evaluation.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::bcq::soft_clipped_max;
use super::bear::{MmdKernel, mmd, raw_decoder_samples};
use super::offline::{
    Budget, OfflineAlgorithm, OfflineData, PidLagrangian, descend, host, normal, regress_both, repeat_rows, scalar,
    vae_step,
};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, QEnsemble, TanhGaussianActor, Vae, base_device, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BearLagConfig {
    /// Hidden widths of the actor and of every critic.
    pub hidden: Vec<usize>,
    pub vae_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Networks per list of each double ensemble (2 → 4 reward and 4 cost networks).
    pub num_q: usize,
    pub sample_action_num: usize,
    pub mmd_samples: usize,
    pub kernel: MmdKernel,
    pub mmd_sigma: f64,
    pub mmd_threshold: f64,
    pub warmup_updates: u64,
    pub lambda_soft: f32,
    pub beta_kl: f32,
    /// PID gains (K_P, K_I, K_D).
    pub pid: [f64; 3],
    pub reward_scale: f32,
    pub cost_scale: f32,
    /// Read the cost lists pessimistically, as BCQ-Lag's option of the same name.
    pub pessimistic_cost: bool,
    /// OSRL's cost backup without the done mask.
    pub cost_without_done_mask: bool,
    /// OSRL's `done = terminal | timeout`.
    pub done_on_timeout: bool,
    pub normalize_observations: bool,
}

impl Default for BearLagConfig {
    /// OSRL's (`bearl_configs.py`).
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            vae_hidden: vec![400, 400],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            alpha_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 512,
            num_q: 2,
            sample_action_num: 10,
            mmd_samples: 10,
            kernel: MmdKernel::Gaussian,
            mmd_sigma: 50.0,
            mmd_threshold: 0.05,
            warmup_updates: 0,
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

pub struct BearLag {
    pub cfg: BearLagConfig,
    pub budget: Budget,
    vae: Vae,
    actor: TanhGaussianActor,
    actor_target: TanhGaussianActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    cost_critic: QEnsemble,
    cost_target: QEnsemble,
    vae_opt: ModuleOptimizer,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    cost_opt: EnsembleAdam,
    pub pid: PidLagrangian,
    pub log_alpha: f64,
    updates: u64,
    rng: ChaCha8Rng,
}

impl BearLag {
    pub fn new(data: &OfflineData, cfg: BearLagConfig, seed: u64, budget: Budget) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let vae = Vae::new(od, ad, &cfg.vae_hidden, &mut rng, &device);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2 * cfg.num_q, od, ad, &cfg.hidden, &mut rng, &device);
        let cost_critic = QEnsemble::new(2 * cfg.num_q, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            actor_target: actor.valid(),
            critic_target: critic.valid(),
            cost_target: cost_critic.valid(),
            vae,
            actor,
            critic,
            cost_critic,
            vae_opt: adam(),
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            cost_opt: EnsembleAdam::new(),
            pid: PidLagrangian::new(cfg.pid),
            log_alpha: 0.0,
            updates: 0,
            rng,
            budget,
            cfg,
        }
    }
}

impl OfflineAlgorithm for BearLag {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, ad) = (idx.len(), data.action_dim);
        let (m, n) = (self.cfg.sample_action_num.max(1), self.cfg.mmd_samples.max(1));
        let (rs, cs, dt) = (self.cfg.reward_scale, self.cfg.cost_scale, self.cfg.done_on_timeout);
        let b = data.batch(&idx, rs, cs, dt, &device);

        // 1. VAE.
        let vae_loss_value =
            vae_step(&mut self.vae, &mut self.vae_opt, self.cfg.vae_lr, self.cfg.beta_kl, &mut self.rng, &b);

        // 2. Reward and cost critics on the target actor's samples at s'.
        let tb = data.batch(&idx, rs, cs, dt, &base);
        let next_rep = repeat_rows(tb.next_obs.clone(), m);
        let noise = normal(&mut self.rng, bsz * m, ad, &base);
        let (a_next, _) = self.actor_target.sample(next_rep.clone(), noise);
        let (l, gamma) = (self.cfg.lambda_soft, self.cfg.gamma as f32);
        let (q1, q2) = self.critic_target.double_min(next_rep.clone(), a_next.clone());
        let y = tb.rewards + tb.not_done.clone() * soft_clipped_max(q1, q2, l, false, bsz) * gamma;
        let (c1, c2) = self.cost_target.double_min(next_rep, a_next);
        let cost_mask = if self.cfg.cost_without_done_mask { tb.not_done.ones_like() } else { tb.not_done };
        let yc = tb.costs + cost_mask * soft_clipped_max(c1, c2, l, self.cfg.pessimistic_cost, bsz) * gamma;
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

        // 3. Actor: MMD to the VAE's raw samples (detached), values at the first sample.
        let raw_data = raw_decoder_samples(&mut self.rng, &self.vae, data, &idx, n);
        let (mean, log_std) = self.actor.mean_log_std(repeat_rows(b.obs.clone(), n));
        let raw_actor = mean + log_std.exp() * normal(&mut self.rng, bsz * n, ad, &device);
        let raw_actor = raw_actor.reshape([bsz, n, ad]);
        let a0 = raw_actor.clone().narrow(1, 0, 1).reshape([bsz, ad]).tanh();
        let sigma = self.cfg.mmd_sigma as f32;
        let excess = mmd(raw_data, raw_actor, self.cfg.kernel, sigma) - self.cfg.mmd_threshold as f32;
        let mean_excess = scalar(excess.clone().detach().mean());
        let (q1, q2) = self.critic.double_min(b.obs.clone(), a0.clone());
        let (c1, c2) = self.cost_critic.double_min(b.obs, a0);
        let qc = if self.cfg.pessimistic_cost { c1.max_pair(c2) } else { c1.min_pair(c2) };
        let mean_qc = scalar(qc.clone().detach().mean());
        let lambda = self.pid.control(mean_qc, self.budget.threshold) as f32;
        let alpha = self.log_alpha.exp() as f32;
        let support = if self.updates < self.cfg.warmup_updates {
            (excess * alpha).mean()
        } else {
            (q1.min_pair(q2).neg() + excess * alpha).mean()
        };
        let actor_loss = support + (qc - self.budget.threshold as f32).mean() * lambda;
        let actor_loss_value = scalar(actor_loss.clone());
        self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), actor_loss, None);
        self.log_alpha = (self.log_alpha + self.cfg.alpha_lr * alpha as f64 * mean_excess).clamp(-5.0, 5.0);

        // 4. Polyak targets.
        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.cost_target = self.cost_target.clone().soft_update(&self.cost_critic.valid(), tau);
        self.actor_target = self.actor_target.clone().soft_update(&self.actor.valid(), tau);
        self.updates += 1;
        vec![
            ("vae_loss", vae_loss_value),
            ("critic_loss", critic_loss),
            ("cost_critic_loss", cost_loss),
            ("actor_loss", actor_loss_value),
            ("mmd", mean_excess + self.cfg.mmd_threshold),
            ("alpha", alpha as f64),
            ("qc", mean_qc),
            ("lambda", lambda as f64),
        ]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
