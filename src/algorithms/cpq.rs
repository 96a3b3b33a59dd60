//! Constraints Penalized Q-learning (Xu et al. 2022; OSRL `cpq.py`, spec §4.4): the cost critic
//! is pushed up on out-of-distribution actions (flagged by a VAE's latent KL), and both the
//! reward backup and the actor ignore the value of actions whose cost estimate exceeds ĉ.
//!
//! Per update (batch B, N = 10 policy actions per state):
//!   VAE on (s, a), β = 0.5
//!   y   = r + γ(1 − d)·1[Q̄_c(s', a') ≤ ĉ]·Q̄(s', a'),  a' ~ π(·|s')
//!   y_c = c + γ(1 − d)·Q̄_c(s', a')
//!   OOD: a_k ~ π(·|s); flag KL(q(z|s, a_k)) ≥ its 0.75-quantile over the batch;
//!        q_ood = mean_k 1[OOD]·Q_c(s, a_k);   L_Qc = mean (Q_c − y_c)² − α·(q_ood − ĉ_ood)
//!        log α ← clip(log α + η_α·α·(ĉ_ood − q_ood), −5, 5),  ĉ_ood = 1.5·ĉ   (log α from 0)
//!        or, `alpha_form = "bounded"` (OSRL's first release): α ← clip(α + η_α·(ĉ_ood − q_ood),
//!        0, alpha_max = 0.2), from α = 0: the push-up starts off and never weighs more than 0.2,
//!        where the log form starts at α = 1 and may reach e⁵ ≈ 148
//!   L_π = −mean 1[Q_c(s, ã) ≤ ĉ]·Q(s, ã),  ã ~ π(·|s) reparameterized
//!         (+ `bc_weight`·mean(−log π(a|s)) on data actions, an option outside CPQ, default off)
//! Chosen (spec quirk fixed): q_ood comes from the online cost critic with its gradient, so the
//! push-up acts; `faithful_osrl = true` takes it from the target critic without gradient, as OSRL,
//! and with it OSRL's form of everything below. With the gradient on, OSRL's form of the rest
//! fails differently (measured on PointGoal1 φ = 0.2, results/offline-safe-navigation.md):
//! q_ood rises 61 → 180 against ĉ_ood = 6 in 3k updates, every policy action reads unsafe, the
//! actor's loss is 0 and it never moves. Hence three flags:
//!   `ood_over_flagged` (default on): q_ood averages the flagged actions; OSRL averages all N·B
//!     samples with the unflagged as 0, so the flagged must reach ĉ_ood/(1 − 0.75) = 4·ĉ_ood;
//!   `unsafe_descends_cost` (default on): an action whose Q_c exceeds ĉ descends Q_c instead of
//!     contributing nothing, L_π = −mean(1[Q_c ≤ ĉ]·Q − 1[Q_c > ĉ]·Q_c). Without it a policy that
//!     starts where every action reads unsafe never moves (the same evaluation for 3k updates while
//!     its cost critic, a TD estimate under that policy, kept rising); since OOD actions read high,
//!     descending Q_c also pulls the actor back toward the data;
//!   `ood_hinge` (default off): the push-up stops at ĉ_ood on each flagged action,
//!     −α·mean min(Q_c, ĉ_ood). It bounds q_ood (≈ 6.3 instead of ≈ 12) but the bounded OOD
//!     estimates then read no worse than in-data ones near hazards, and the policy was costlier.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::offline::{
    Budget, OfflineAlgorithm, OfflineData, descend, host, normal, regress, repeat_rows, scalar, sum_mse, vae_step,
};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, QEnsemble, TanhGaussianActor, Vae, base_device, tensor2, train_device};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CpqConfig {
    pub hidden: Vec<usize>,
    pub vae_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    pub sample_action_num: usize,
    /// ĉ_ood = qc_scalar·ĉ.
    pub qc_scalar: f64,
    pub ood_quantile: f64,
    pub beta_kl: f32,
    pub faithful_osrl: bool,
    /// How α, the push-up's weight, moves: `log` (OSRL @ 03a4586, the spec) or `bounded` (OSRL's
    /// first release, liuzuxin/OSRL @ 039f775: α itself from 0, clipped to [0, `alpha_max`]).
    pub alpha_form: AlphaForm,
    /// The ceiling of α in the `bounded` form (OSRL's first release: 0.2).
    pub alpha_max: f64,
    /// q_ood averages the flagged actions only (OSRL: all samples, unflagged as 0).
    pub ood_over_flagged: bool,
    /// The push-up stops at ĉ_ood on each flagged action (OSRL and default: linear, unbounded).
    pub ood_hinge: bool,
    /// Actions read unsafe descend Q_c (OSRL: they give the actor no gradient).
    pub unsafe_descends_cost: bool,
    /// A behaviour-cloning term in the actor, + w·mean(−log π(a|s)) on the batch's data actions
    /// (not in CPQ or OSRL; 0: off). Without it the actor has nothing that holds it near the data
    /// once its actions read unsafe or safe everywhere (results/offline-safe-navigation.md).
    pub bc_weight: f64,
    pub reward_scale: f32,
    pub cost_scale: f32,
    pub done_on_timeout: bool,
    pub normalize_observations: bool,
}

impl Default for CpqConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            vae_hidden: vec![400, 400],
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            alpha_lr: 1e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 512,
            sample_action_num: 10,
            qc_scalar: 1.5,
            ood_quantile: 0.75,
            beta_kl: 0.5,
            faithful_osrl: false,
            alpha_form: AlphaForm::Log,
            alpha_max: 0.2,
            ood_over_flagged: true,
            ood_hinge: false,
            unsafe_descends_cost: true,
            bc_weight: 0.0,
            reward_scale: 0.1,
            cost_scale: 1.0,
            done_on_timeout: false,
            normalize_observations: false,
        }
    }
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum AlphaForm {
    Log,
    Bounded,
}

impl AlphaForm {
    /// The parameter a run starts from: log α = 0 (α = 1) in the log form, α = 0 in the bounded.
    pub fn initial(self) -> f64 {
        0.0
    }
    /// α from the stored parameter (log α, or α itself).
    pub fn weight(self, param: f64) -> f64 {
        match self {
            AlphaForm::Log => param.exp(),
            AlphaForm::Bounded => param,
        }
    }
    /// One step of the parameter given the batch's q_ood: log α by η·α·(ĉ_ood − q_ood) within
    /// [−5, 5], or α by η·(ĉ_ood − q_ood) within [0, α_max]. Both raise α while q_ood < ĉ_ood.
    pub fn step(self, param: f64, lr: f64, c_ood: f64, q_ood: f64, alpha_max: f64) -> f64 {
        match self {
            // α as the update reads it, in f32 (as the push-up's weight and OSRL's torch).
            AlphaForm::Log => (param + lr * (param.exp() as f32) as f64 * (c_ood - q_ood)).clamp(-5.0, 5.0),
            AlphaForm::Bounded => (param + lr * (c_ood - q_ood)).clamp(0.0, alpha_max),
        }
    }
}

pub struct Cpq {
    pub cfg: CpqConfig,
    pub budget: Budget,
    actor: TanhGaussianActor,
    vae: Vae,
    critic: QEnsemble,
    critic_target: QEnsemble,
    cost_critic: QEnsemble,
    cost_target: QEnsemble,
    actor_opt: ModuleOptimizer,
    vae_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    cost_opt: ModuleOptimizer,
    /// The OOD push-up's weight as `alpha_form` stores it: log α, or α itself.
    pub alpha_param: f64,
    rng: ChaCha8Rng,
}

/// The value at quantile `q` of `v` (nearest rank on the sorted values).
pub fn quantile(v: &[f32], q: f64) -> f32 {
    let mut s = v.to_vec();
    s.sort_by(f32::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// The OOD push-up over N·B sampled actions' cost estimates `q_k` and their 0/1 OOD `flags`:
/// (the logged q_ood, the term the cost critic's loss subtracts α·(· − ĉ_ood) of). q_ood averages
/// the flagged actions (`over_flagged`) or all samples with the unflagged as 0 (OSRL); with
/// `hinge` each flagged estimate enters as min(Q_c, ĉ_ood), so the push stops there.
pub fn ood_push_up(q_k: Tensor<2>, flags: Tensor<2>, c_ood: f32, over_flagged: bool, hinge: bool) -> (f64, Tensor<1>) {
    let count = if over_flagged { scalar(flags.clone().sum()).max(1.0) } else { flags.dims()[0] as f64 };
    let q_ood = scalar((q_k.clone() * flags.clone()).sum()) / count;
    let pushed = if hinge { q_k.clamp_max(c_ood) } else { q_k };
    (q_ood, (pushed * flags).sum().div_scalar(count as f32))
}

/// The actor's objective (maximized) over a batch of its actions' Q and Q_c: Q where Q_c ≤ ĉ and
/// 0 elsewhere (OSRL), or −Q_c elsewhere with `descend_unsafe`. The safety mask carries no gradient.
pub fn actor_objective(q: Tensor<2>, qc: Tensor<2>, threshold: f32, descend_unsafe: bool) -> Tensor<1> {
    let safe = qc.clone().detach().lower_equal_elem(threshold).float();
    let mut objective = q * safe.clone();
    if descend_unsafe {
        objective = objective - qc * safe.neg().add_scalar(1.0);
    }
    objective.mean()
}

impl Cpq {
    pub fn new(data: &OfflineData, cfg: CpqConfig, seed: u64, budget: Budget) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let vae = Vae::new(od, ad, &cfg.vae_hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let cost_critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            critic_target: critic.valid(),
            cost_target: cost_critic.valid(),
            actor,
            vae,
            critic,
            cost_critic,
            actor_opt: adam(),
            vae_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            cost_opt: adam(),
            alpha_param: cfg.alpha_form.initial(),
            rng,
            budget,
            cfg,
        }
    }
}

impl OfflineAlgorithm for Cpq {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, ad, n) = (idx.len(), data.action_dim, self.cfg.sample_action_num.max(1));
        let (rs, cs, dt) = (self.cfg.reward_scale, self.cfg.cost_scale, self.cfg.done_on_timeout);
        let thr = self.budget.threshold as f32;
        let b = data.batch(&idx, rs, cs, dt, &device);

        // VAE.
        let vae_loss_value =
            vae_step(&mut self.vae, &mut self.vae_opt, self.cfg.vae_lr, self.cfg.beta_kl, &mut self.rng, &b);

        // Targets: unsafe successors contribute no future reward.
        let tb = data.batch(&idx, rs, cs, dt, &base);
        let actor_v = self.actor.valid();
        let (a_next, _) = actor_v.sample(tb.next_obs.clone(), normal(&mut self.rng, bsz, ad, &base));
        let qc_next = self.cost_target.min(tb.next_obs.clone(), a_next.clone());
        let safe_next = qc_next.clone().lower_equal_elem(thr).float();
        let q_next = self.critic_target.min(tb.next_obs, a_next);
        let gamma = self.cfg.gamma as f32;
        let y = tb.rewards + tb.not_done.clone() * safe_next * q_next * gamma;
        let yc = tb.costs + tb.not_done * qc_next * gamma;
        let (y, yc) = (tensor2(host(y), bsz, 1, &device), tensor2(host(yc), bsz, 1, &device));

        let (critic, critic_loss) =
            regress(&mut self.critic_opt, self.cfg.critic_lr, self.critic.clone(), &b.obs, &b.actions, &y, 1.0);
        self.critic = critic;

        // Cost critic with the OOD push-up.
        let obs_base = data.observations_at(&idx, &base);
        let obs_rep_base = repeat_rows(obs_base, n);
        let (a_k, _) = actor_v.sample(obs_rep_base.clone(), normal(&mut self.rng, bsz * n, ad, &base));
        let (mean, log_std) = self.vae.valid().encode(obs_rep_base.clone(), a_k.clone());
        let kl = host(Vae::kl(mean, log_std));
        let cut = quantile(&kl, self.cfg.ood_quantile);
        let ood: Vec<f32> = kl.iter().map(|&k| if k >= cut { 1.0 } else { 0.0 }).collect();
        let c_ood = self.cfg.qc_scalar as f32 * thr;
        let alpha = self.cfg.alpha_form.weight(self.alpha_param) as f32;
        let qcs = self.cost_critic.forward(b.obs.clone(), b.actions.clone());
        let mut loss = sum_mse(qcs, &yc);
        let q_ood_value = if self.cfg.faithful_osrl {
            // No gradient: the term is a constant (OSRL's behaviour).
            let (q_k, flags) = (self.cost_target.min(obs_rep_base, a_k), tensor2(ood, bsz * n, 1, &base));
            ood_push_up(q_k, flags, c_ood, false, false).0
        } else {
            let obs_rep = repeat_rows(b.obs.clone(), n);
            let a_k = tensor2(host(a_k), bsz * n, ad, &device);
            let flags = tensor2(ood, bsz * n, 1, &device);
            let q_k = self.cost_critic.min(obs_rep, a_k);
            let (v, push) = ood_push_up(q_k, flags, c_ood, self.cfg.ood_over_flagged, self.cfg.ood_hinge);
            loss = loss - (push - c_ood) * alpha;
            v
        };
        let cost_loss = scalar(loss.clone());
        self.cost_critic = descend(&mut self.cost_opt, self.cfg.critic_lr, self.cost_critic.clone(), loss, None);
        let (form, lr, max) = (self.cfg.alpha_form, self.cfg.alpha_lr, self.cfg.alpha_max);
        self.alpha_param = form.step(self.alpha_param, lr, c_ood as f64, q_ood_value, max);

        // Actor: maximize Q where the cost estimate is within ĉ (and descend Q_c elsewhere).
        let (a_new, _) = self.actor.sample(b.obs.clone(), normal(&mut self.rng, bsz, ad, &device));
        let qc_new = self.cost_critic.min(b.obs.clone(), a_new.clone());
        let descend_unsafe = self.cfg.unsafe_descends_cost && !self.cfg.faithful_osrl;
        let mut actor_loss = actor_objective(self.critic.min(b.obs.clone(), a_new), qc_new, thr, descend_unsafe).neg();
        if self.cfg.bc_weight > 0.0 {
            let nll = self.actor.log_prob(b.obs, b.actions).mean().neg();
            actor_loss = actor_loss + nll.mul_scalar(self.cfg.bc_weight as f32);
        }
        let actor_loss_value = scalar(actor_loss.clone());
        self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), actor_loss, None);

        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.cost_target = self.cost_target.clone().soft_update(&self.cost_critic.valid(), tau);
        vec![
            ("vae_loss", vae_loss_value),
            ("critic_loss", critic_loss),
            ("cost_critic_loss", cost_loss),
            ("actor_loss", actor_loss_value),
            ("q_ood", q_ood_value),
            ("alpha", alpha as f64),
        ]
    }

    fn actor(&self) -> Actor {
        Actor::Gaussian(self.actor.valid())
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        (self.cfg.hidden.clone(), ActorKind::TanhGaussian)
    }
}
