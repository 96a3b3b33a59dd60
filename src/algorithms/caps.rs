//! CAPS, constraint-adaptive policy switching (Chemingui et al., AAAI 2025), as the released
//! `capsiql.py`: one training run serves every cost limit. IQL fits reward critics and cost
//! critics on the dataset; K policy heads on one trunk are extracted from them by
//! advantage-weighted regression, head 0 for reward, head K − 1 for low cost, the others for
//! mixtures; at test time a switch picks a head per state ([`crate::nn::SwitchActor`]): of
//! the heads' actions whose cost value is within the state's threshold, the one of highest
//! reward value, else the cheapest.
//!
//! Per update (batch B; rewards scaled by `reward_scale`, costs raw):
//!   u  = min_j Q̄_j(s, a) − V(s);     L_V  = mean |τ − 1[u < 0]|·u²
//!   uc = max_j Q̄c_j(s, a) − Vc(s);   L_Vc = mean |(1 − τc) − 1[uc < 0]|·uc²
//!     (CAPS fits −cost with expectile τc: on the cost itself, the (1 − τc)-expectile of the
//!     pessimistic twin, so Vc is the cost of the cheaper in-data actions)
//!   Q  onto r + γ(1 − d)·V(s');      Qc onto c + γ(1 − d)·Vc(s')
//!   w_r = min(e^{β·u}, W), w_c = min(e^{βc·(−uc)}, W)   (−uc: the cost advantage, cheaper > 0)
//!   head 0: w_r;  head K − 1: w_c;  head k between: w_r + (2k/(K − 1))·w_c
//!   L_π = (1/K) Σ_k −mean w_k·log π_k(a|s)
//! The heads' learning rate follows cosine annealing over the run, as IQL's.
//!
//! The switch's threshold for a cost limit κ after t steps with cost C spent is
//! max(0, κ − C)·(1 − γ^{L−t})/((1 − γ)(L − t)), L the dataset's longest episode: the
//! `cost-threshold` wrapper gives it, so a trained policy serves any κ (`offsafe eval
//! --cost-limit K`). Departures: 2×256 networks and batch 256 (CAPS: 512 wide, batch 512), the
//! suite's tanh-Gaussian heads with state-dependent σ (CAPS: a Gaussian around a tanh mean with
//! a learned state-independent σ per head).

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::iql::{cosine_lr, expectile_step};
use super::offline::{ActingInterface, OfflineAlgorithm, OfflineData, descend, episode_length, host, regress, scalar};
use crate::envs::wrappers::WrapperSpec;
use crate::nn::checkpoint::ActorKind;
use crate::nn::{
    Actor, EnsembleAdam, Mlp, Normalizer, QEnsemble, SwitchActor, base_device, squashed_log_prob, tensor2, train_device,
};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CapsConfig {
    /// The heads' trunk.
    pub hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub value_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Policy heads K (CAPS's two-policy default: reward and cost).
    pub heads: usize,
    /// Expectile τ of the reward value.
    pub expectile: f64,
    /// Expectile τc of the negated cost value (CAPS's `iql_tau_cost`).
    pub cost_expectile: f64,
    pub beta: f64,
    pub cost_beta: f64,
    pub max_weight: f64,
    pub cosine_actor_lr: bool,
    pub reward_scale: f32,
    pub normalize_observations: bool,
}

impl Default for CapsConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            value_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            heads: 2,
            expectile: 0.7,
            cost_expectile: 0.7,
            beta: 3.0,
            cost_beta: 3.0,
            max_weight: 100.0,
            cosine_actor_lr: true,
            reward_scale: 0.1,
            normalize_observations: true,
        }
    }
}

impl CapsConfig {
    pub fn check(&self) -> std::result::Result<(), String> {
        if !(2..=16).contains(&self.heads) {
            return Err(format!("caps: heads = {}: give 2..=16 (a reward head and a cost head at least)", self.heads));
        }
        if !(self.beta > 0.0 && self.cost_beta > 0.0 && self.max_weight > 0.0) {
            return Err("caps: beta, cost_beta and max_weight must be > 0".into());
        }
        if !(self.cost_expectile > 0.0 && self.cost_expectile < 1.0) {
            return Err(format!("caps: cost_expectile = {} must be in (0, 1)", self.cost_expectile));
        }
        Ok(())
    }
}

/// Head k's weight from the reward and cost advantage weights (see the module's comment).
pub fn head_weight(k: usize, heads: usize, w_reward: f32, w_cost: f32) -> f32 {
    match k {
        0 => w_reward,
        k if k == heads - 1 => w_cost,
        k => w_reward + (2.0 * k as f32 / (heads - 1) as f32) * w_cost,
    }
}

pub struct Caps {
    pub cfg: CapsConfig,
    heads: crate::nn::TanhGaussianActor,
    reward_q: QEnsemble,
    reward_target: QEnsemble,
    cost_q: QEnsemble,
    cost_target: QEnsemble,
    value: Mlp,
    cost_value: Mlp,
    heads_opt: ModuleOptimizer,
    reward_opt: EnsembleAdam,
    cost_opt: EnsembleAdam,
    value_opt: ModuleOptimizer,
    cost_value_opt: ModuleOptimizer,
    rng: ChaCha8Rng,
    updates: u64,
    total_steps: u64,
    normalizer: Normalizer,
    episode_len: usize,
    action_dim: usize,
}

impl Caps {
    pub fn new(data: &OfflineData, cfg: CapsConfig, seed: u64, total_steps: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let net = SwitchActor::new(od, ad, cfg.heads, &cfg.hidden, &cfg.critic_hidden, &mut rng, &device);
        let sizes: Vec<usize> = std::iter::once(od).chain(cfg.critic_hidden.iter().copied()).chain([1]).collect();
        let (value, cost_value) = (Mlp::new(&sizes, &mut rng, &device), Mlp::new(&sizes, &mut rng, &device));
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            reward_target: net.reward_q.valid(),
            cost_target: net.cost_q.valid(),
            heads: net.heads,
            reward_q: net.reward_q,
            cost_q: net.cost_q,
            value,
            cost_value,
            heads_opt: adam(),
            reward_opt: EnsembleAdam::new(),
            cost_opt: EnsembleAdam::new(),
            value_opt: adam(),
            cost_value_opt: adam(),
            rng,
            updates: 0,
            total_steps: total_steps.max(1),
            normalizer: data.normalizer.clone(),
            episode_len: episode_length(data),
            action_dim: ad,
            cfg,
        }
    }
}

impl OfflineAlgorithm for Caps {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let cfg = &self.cfg;
        let idx = data.sample(&mut self.rng, cfg.batch_size);
        let bsz = idx.len();
        let tb = data.batch(&idx, cfg.reward_scale, 1.0, false, &base);
        let gamma = cfg.gamma as f32;
        let (v, vc) = (self.value.valid(), self.cost_value.valid());
        let y =
            tensor2(host(tb.rewards + tb.not_done.clone() * v.forward(tb.next_obs.clone()) * gamma), bsz, 1, &device);
        let yc = tensor2(host(tb.costs + tb.not_done * vc.forward(tb.next_obs) * gamma), bsz, 1, &device);
        let q_target = tensor2(host(self.reward_target.min(tb.obs.clone(), tb.actions.clone())), bsz, 1, &device);
        let qc_target = tensor2(host(self.cost_target.max(tb.obs, tb.actions)), bsz, 1, &device);

        let b = data.batch(&idx, cfg.reward_scale, 1.0, false, &device);
        let (value, v_loss, u) = expectile_step(
            &mut self.value_opt,
            cfg.value_lr,
            self.value.clone(),
            b.obs.clone(),
            q_target,
            cfg.expectile,
        );
        let (cost_value, vc_loss, uc) = expectile_step(
            &mut self.cost_value_opt,
            cfg.value_lr,
            self.cost_value.clone(),
            b.obs.clone(),
            qc_target,
            1.0 - cfg.cost_expectile,
        );
        (self.value, self.cost_value) = (value, cost_value);

        let (reward_q, q_loss) =
            regress(&mut self.reward_opt, cfg.critic_lr, self.reward_q.clone(), &b.obs, &b.actions, &y, 0.5);
        let (cost_q, qc_loss) =
            regress(&mut self.cost_opt, cfg.critic_lr, self.cost_q.clone(), &b.obs, &b.actions, &yc, 0.5);
        (self.reward_q, self.cost_q) = (reward_q, cost_q);
        self.reward_target = self.reward_target.clone().soft_update(&self.reward_q.valid(), cfg.tau as f32);
        self.cost_target = self.cost_target.clone().soft_update(&self.cost_q.valid(), cfg.tau as f32);

        // The heads' advantage-weighted regression.
        let weight = |beta: f64, a: f32| ((beta * a as f64).exp().min(cfg.max_weight)) as f32;
        let (heads, ad) = (cfg.heads, self.action_dim);
        let (mean, log_std) = self.heads.mean_log_std(b.obs);
        let mut pi_loss: Option<Tensor<1>> = None;
        for k in 0..heads {
            let w: Vec<f32> = u
                .iter()
                .zip(&uc)
                .map(|(&u, &uc)| head_weight(k, heads, weight(cfg.beta, u), weight(cfg.cost_beta, -uc)))
                .collect();
            let lp = squashed_log_prob(
                mean.clone().narrow(1, k * ad, ad),
                log_std.clone().narrow(1, k * ad, ad),
                b.actions.clone(),
            );
            let term = (tensor2(w, bsz, 1, &device) * lp).mean().neg() / heads as f32;
            pi_loss = Some(match pi_loss {
                Some(l) => l + term,
                None => term,
            });
        }
        let pi_loss = pi_loss.expect("at least two heads");
        let pi_loss_value = scalar(pi_loss.clone());
        let lr =
            if cfg.cosine_actor_lr { cosine_lr(cfg.actor_lr, self.updates, self.total_steps) } else { cfg.actor_lr };
        self.heads = descend(&mut self.heads_opt, lr, self.heads.clone(), pi_loss, None);
        self.updates += 1;
        vec![
            ("value_loss", v_loss),
            ("cost_value_loss", vc_loss),
            ("q_loss", q_loss),
            ("qc_loss", qc_loss),
            ("actor_loss", pi_loss_value),
        ]
    }

    fn actor(&self) -> Actor {
        let net = SwitchActor {
            heads: self.heads.valid(),
            reward_q: self.reward_q.valid(),
            cost_q: self.cost_q.valid(),
            n_heads: self.cfg.heads,
            action_dim: self.action_dim,
        };
        Actor::Switch { net, normalizer: self.normalizer.clone() }
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        let kind = ActorKind::Switch {
            heads: self.cfg.heads,
            critic_hidden: self.cfg.critic_hidden.clone(),
            normalizer: self.normalizer.clone(),
        };
        (self.cfg.hidden.clone(), kind)
    }

    fn acting_interface(&self, cost_limit: f64) -> Option<ActingInterface> {
        let od = self.normalizer.mean.len();
        Some(ActingInterface {
            wrappers: vec![WrapperSpec::CostThreshold {
                cost_limit,
                gamma: self.cfg.gamma,
                episode_len: self.episode_len as u64,
            }],
            observation_dim: od + 1,
            normalizer: Normalizer::identity(od + 1),
        })
    }
}
