//! COptiDICE (Lee et al. 2022; OSRL `coptidice.py`, spec §4.5): estimate the stationary
//! distribution correction w(s, a) = d_π/d_D of the best policy under the cost constraint, in
//! closed form from a value function ν, with a cost upper bound from χ and τ; then extract the
//! policy by w-weighted behaviour cloning.
//!
//! With e(s, a, s') = r − λc + γ(1 − d)·ν(s') − ν(s), soft-χ² f and w = relu((f')⁻¹(e/α)):
//!   f(x) = x log x − x + 1 (x < 1),  ½(x − 1)² (x ≥ 1);   (f')⁻¹(y) = eʸ (y < 0),  y + 1 (y ≥ 0)
//!   L_ν = (1 − γ)·mean(ν(s)·init/p_init) + mean(w·e − α·f(w))
//!   ℓ   = (1 − γ)·χ(s)·init/p_init + w̄·(c + γ(1 − d)·χ(s') − χ(s));   ω = B·softmax_batch(ℓ/τ)
//!   Ĉ   = mean(ω·w̄·c);  D_KL = mean(ω log ω − ω + 1);  L_χ = mean(ω̄·ℓ);  L_τ = τ·(ε_ub − D_KL)
//!   L_λ = λ·(ĉ − Ĉ)   (λ = softplus(raw), τ = softplus(raw));  L_π = −mean w·log π(a + ε_a | s + ε_s)
//! ν and χ are each the minimum of two networks.
//! Chosen (spec quirks fixed, with flags): the budget is per-step, ĉ = κ/L, the unit Ĉ is in
//! (`osrl_threshold_units` uses OSRL's discounted threshold, ≈100× looser); log π is the squashed
//! density at the dataset action (OSRL evaluates the pre-tanh Normal at it).

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::{Tensor, activation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ScalarAdam;
use super::offline::{Batch, Budget, OfflineAlgorithm, OfflineData, descend, host, normal, scalar};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, QEnsemble, TanhGaussianActor, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CoptiDiceConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub value_lr: f64,
    pub scalar_lr: f64,
    pub gamma: f64,
    pub batch_size: usize,
    /// α of the f-divergence regularizer.
    pub alpha: f64,
    /// ε_ub of the cost upper bound (0: Ĉ = mean(w·c), no χ/τ).
    pub cost_ub_epsilon: f64,
    /// Policy-extraction noise, in dataset standard deviations.
    pub extraction_noise: f32,
    pub osrl_threshold_units: bool,
    pub reward_scale: f32,
    pub cost_scale: f32,
    pub done_on_timeout: bool,
    pub normalize_observations: bool,
}

impl Default for CoptiDiceConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            actor_lr: 1e-4,
            value_lr: 1e-4,
            scalar_lr: 1e-4,
            gamma: 0.99,
            batch_size: 512,
            alpha: 0.5,
            cost_ub_epsilon: 0.01,
            extraction_noise: 0.1,
            osrl_threshold_units: false,
            reward_scale: 0.1,
            cost_scale: 1.0,
            done_on_timeout: false,
            normalize_observations: false,
        }
    }
}

/// Soft-χ² f(x) on host values (for tests).
pub fn f_soft_chi(x: f64) -> f64 {
    if x < 1.0 { x * x.max(1e-10).ln() - x + 1.0 } else { 0.5 * (x - 1.0).powi(2) }
}

/// (f')⁻¹(y) of soft-χ² on host values.
pub fn f_prime_inverse(y: f64) -> f64 {
    if y < 0.0 { y.exp() } else { y + 1.0 }
}

/// w = relu((f')⁻¹(e/α)) elementwise on a tensor.
fn ratio(e: Tensor<2>, alpha: f32) -> Tensor<2> {
    let y = e / alpha;
    let neg = y.clone().lower_elem(0.0).float();
    let w = y.clone().clamp_max(0.0).exp() * neg.clone() + (y + 1.0) * (neg.neg() + 1.0);
    activation::relu(w)
}

/// f(w) elementwise on a tensor (w ≥ 0).
fn f_tensor(w: Tensor<2>) -> Tensor<2> {
    let below = w.clone().lower_elem(1.0).float();
    let kl = w.clone() * w.clone().clamp_min(1e-10).log() - w.clone() + 1.0;
    let chi = (w - 1.0).powi_scalar(2) * 0.5;
    kl * below.clone() + chi * (below.neg() + 1.0)
}

pub struct CoptiDice {
    pub cfg: CoptiDiceConfig,
    pub budget: Budget,
    /// The per-step budget Ĉ is held to.
    pub threshold: f64,
    actor: TanhGaussianActor,
    nu: QEnsemble,
    chi: QEnsemble,
    actor_opt: ModuleOptimizer,
    nu_opt: ModuleOptimizer,
    chi_opt: ModuleOptimizer,
    pub lambda_raw: f64,
    pub tau_raw: f64,
    lambda_opt: ScalarAdam,
    tau_opt: ScalarAdam,
    p_init: f32,
    rng: ChaCha8Rng,
}

fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl CoptiDice {
    pub fn new(data: &OfflineData, cfg: CoptiDiceConfig, seed: u64, budget: Budget) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let nu = QEnsemble::new(2, od, 0, &cfg.hidden, &mut rng, &device);
        let chi = QEnsemble::new(2, od, 0, &cfg.hidden, &mut rng, &device);
        let threshold = if cfg.osrl_threshold_units {
            budget.threshold
        } else {
            budget.kappa / budget.episode_len as f64 * cfg.cost_scale as f64
        };
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            actor,
            nu,
            chi,
            actor_opt: adam(),
            nu_opt: adam(),
            chi_opt: adam(),
            lambda_raw: 1.0,
            tau_raw: 1.0,
            lambda_opt: ScalarAdam::new(cfg.scalar_lr),
            tau_opt: ScalarAdam::new(cfg.scalar_lr),
            p_init: data.initial_fraction().max(1e-6),
            rng,
            budget,
            threshold,
            cfg,
        }
    }

    /// e(s, a, s') with λ fixed (gradient through ν).
    fn advantage(&self, b: &Batch, lambda: f32) -> Tensor<2> {
        let gamma = self.cfg.gamma as f32;
        b.rewards.clone() - b.costs.clone() * lambda
            + b.not_done.clone() * self.nu.min_state(b.next_obs.clone()) * gamma
            - self.nu.min_state(b.obs.clone())
    }
}

impl OfflineAlgorithm for CoptiDice {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let device = train_device();
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, od, ad) = (idx.len(), data.observation_dim, data.action_dim);
        let b = data.batch(&idx, self.cfg.reward_scale, self.cfg.cost_scale, self.cfg.done_on_timeout, &device);
        let (gamma, alpha) = (self.cfg.gamma as f32, self.cfg.alpha as f32);
        let lambda = softplus(self.lambda_raw) as f32;
        let init_w = b.initial.clone() / self.p_init;

        // ν: closed-form w inside the dual.
        let e = self.advantage(&b, lambda);
        let w = ratio(e.clone(), alpha);
        let nu_loss = (self.nu.min_state(b.obs.clone()) * init_w.clone()).mean() * (1.0 - gamma)
            + (w.clone() * e - f_tensor(w.clone()) * alpha).mean();
        let nu_loss_value = scalar(nu_loss.clone());
        let w_bar = tensor2(host(w.detach()), bsz, 1, &device);
        self.nu = descend(&mut self.nu_opt, self.cfg.value_lr, self.nu.clone(), nu_loss, None);

        // Cost upper bound Ĉ (χ, τ).
        let (c_hat, d_kl) = if self.cfg.cost_ub_epsilon > 0.0 {
            let tau = softplus(self.tau_raw) as f32;
            let ell = self.chi.min_state(b.obs.clone()) * init_w * (1.0 - gamma)
                + w_bar.clone()
                    * (b.costs.clone() + b.not_done.clone() * self.chi.min_state(b.next_obs.clone()) * gamma
                        - self.chi.min_state(b.obs.clone()));
            let logits = (ell.clone() / tau).reshape([1, bsz]);
            let log_omega = activation::log_softmax(logits, 1) + (bsz as f32).ln();
            let omega = log_omega.clone().exp();
            let d_kl = scalar((omega.clone() * log_omega - omega.clone() + 1.0).mean());
            let omega = omega.reshape([bsz, 1]).detach();
            let c_hat = scalar((omega.clone() * w_bar.clone() * b.costs.clone()).mean());
            let chi_loss = (omega * ell).mean();
            self.chi = descend(&mut self.chi_opt, self.cfg.value_lr, self.chi.clone(), chi_loss, None);
            // L_τ = τ·(ε − D_KL): ∂/∂raw = σ(raw)·(ε − D_KL).
            let g = sigmoid(self.tau_raw) * (self.cfg.cost_ub_epsilon - d_kl);
            self.tau_opt.step(&mut self.tau_raw, g);
            (c_hat, d_kl)
        } else {
            (scalar((w_bar.clone() * b.costs.clone()).mean()), 0.0)
        };
        // L_λ = λ·(ĉ − Ĉ).
        let g = sigmoid(self.lambda_raw) * (self.threshold - c_hat);
        self.lambda_opt.step(&mut self.lambda_raw, g);

        // Policy extraction with w after the updates.
        let w = host(ratio(self.advantage(&b, softplus(self.lambda_raw) as f32).detach(), alpha));
        let w = tensor2(w, bsz, 1, &device);
        let k = self.cfg.extraction_noise;
        let s_std = tensor2(data.observation_std.clone(), 1, od, &device);
        let a_std = tensor2(data.action_std.clone(), 1, ad, &device);
        let obs = b.obs + normal(&mut self.rng, bsz, od, &device) * s_std * k;
        let act = b.actions + normal(&mut self.rng, bsz, ad, &device) * a_std * k;
        let actor_loss = (w * self.actor.log_prob(obs, act)).mean().neg();
        let actor_loss_value = scalar(actor_loss.clone());
        self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), actor_loss, None);
        vec![
            ("nu_loss", nu_loss_value),
            ("actor_loss", actor_loss_value),
            ("cost_estimate", c_hat),
            ("kl", d_kl),
            ("lambda", softplus(self.lambda_raw)),
        ]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
