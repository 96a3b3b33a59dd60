//! Soft Actor-Critic (Haarnoja et al. 2018) with automatic entropy tuning, and SAC-Lagrangian:
//! a cost critic and a Lagrange multiplier λ that prices cost in the actor's loss, raised when
//! the episode cost exceeds the limit and lowered otherwise (plain gradient ascent, or the
//! PID-Lagrangian of Stooke et al. 2020).
//!
//! Per update (batch B):
//!   y   = r + γ(1 − terminal)·(min_i Q̄_i(s', a') − α·log π(a'|s')),  a' ~ π(·|s')
//!   L_Q = ½ Σ_i mean (Q_i(s, a) − y)²
//!   y_c = c + γ_c(1 − terminal)·min_i Q̄c_i(s', a')                      (SAC-Lag)
//!   L_π = mean (α·log π(ã|s) − min_i Q_i(s, ã) + λ·min_i Qc_i(s, ã)),  ã ~ π(·|s) reparameterized
//!   log α ← log α − η·∂/∂log α [−log α·(log π + H̄)],  H̄ = −dim(A)
//!   Q̄ ← (1 − τ)·Q̄ + τ·Q
//! Targets and acting run on validation copies on the plain device.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ScalarAdam;
use super::replay::{Batch, Replay};
use crate::datasets::Episode;
use crate::envs::Env;
use crate::envs::locomotion::standard_normal;
use crate::envs::navigation::NavigationEnv;
use crate::envs::vector::VecEnv;
use crate::error::{Error, Result};
use crate::nn::checkpoint::{self, PolicyHeader};
use crate::nn::{
    EnsembleAdam, Normalizer, QEnsemble, TanhGaussianActor, base_device, clip_global_norm, member_mse, tensor2,
    train_device, values,
};
use crate::policies::Policy;
use crate::policies::checkpoint::CheckpointPolicy;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    pub cost_gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    pub buffer_size: usize,
    /// Uniform random actions for this many env steps before learning starts.
    pub learning_starts: u64,
    pub initial_alpha: f64,
    /// A floor under the temperature (None: none). On PointGoal1 α falls to ≈ 0.001 and the
    /// nearly deterministic SAC-Lag policy can stall inside a hazard; a floor keeps it exploring.
    pub alpha_min: Option<f64>,
    /// Global gradient-norm clip (None: off).
    pub max_grad_norm: Option<f32>,
    pub num_envs: usize,
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// SAC-Lagrangian: the episode cost limit d (None: plain SAC).
    pub cost_limit: Option<f64>,
    pub lambda_lr: f64,
    pub lambda_init: f64,
    /// PID-Lagrangian gains (Kp, Ki, Kd); None: gradient ascent with `lambda_lr`.
    pub pid: Option<[f64; 3]>,
    /// Env steps before the multiplier starts to move (it stays at `lambda_init`): lets the
    /// reward critic learn where the goal is before the cost term can outweigh it.
    pub lambda_start: u64,
    /// A ceiling on λ (None: none). On the navigation tasks standing still costs nothing, so a
    /// λ that makes the expert's cost outweigh its return (PointGoal1: λ ≳ 27/60) makes stopping
    /// optimal; a ceiling keeps the cost term from outweighing the reward entirely.
    pub lambda_max: Option<f64>,
    /// SAC-Lag: anneal the limit the multiplier tracks, as DSRL's TRPO-Lagrangian experts did
    /// (CarButton1 200 → 10, spec §11.4): from this value at `lambda_start`, linearly down to
    /// `cost_limit` over `cost_limit_anneal_steps` env steps, so λ rises only as fast as the
    /// limit falls instead of jumping to where stopping pays. None: the limit from the start.
    pub cost_limit_start: Option<f64>,
    pub cost_limit_anneal_steps: u64,
    /// SAC-Lag reads its twin cost critics pessimistically (the larger estimate, in the target
    /// and the actor); false takes the smaller, as for rewards, which is optimistic about cost.
    pub pessimistic_cost: bool,
    /// The actor steps against the critics as they were before this update, at the same time
    /// as they step (the original SAC code's order, Haarnoja et al.'s TF1 release), so on two
    /// cores it runs beside them; false: after them, against the updated critics (CleanRL's and
    /// softlearning's order, the default).
    pub concurrent_actor: bool,
    pub normalize_observations: bool,
    /// Start from this saved SAC/SAC-Lag policy (a checkpoint folder) instead of a random actor:
    /// its weights and observation normalizer; it acts from the first step (no uniform random
    /// phase); e.g. a SAC-Lag run fine-tuning an unconstrained expert.
    pub init_policy: Option<String>,
    /// With `init_policy`: also start from that checkpoint's critics (`critic.safetensors`; the
    /// targets begin equal to them) and temperature (`training.json`), so the run goes on with
    /// the values the saved run learned instead of fresh critics that have only seen the saved
    /// actor's own actions. A SAC-Lag run takes the cost critics too where the checkpoint has
    /// them (a plain SAC checkpoint has none: they start fresh). λ starts at `lambda_init`.
    pub init_critics: bool,
    /// Env steps during which the actor and temperature stay fixed while the (fresh) critics
    /// learn the starting policy's values; 0: the actor learns from `learning_starts` on.
    pub actor_start: u64,
    /// Early-terminated MDP (Sun et al. 2021, "Safe exploration by solving early terminated
    /// MDP"): a training episode ends, as a terminal state (no bootstrap), once its cost passes
    /// this; losing the reward still to come teaches the policy to keep its cost under it.
    /// Evaluation runs whole episodes. None: off.
    pub terminate_above_cost: Option<f64>,
    /// Navigation only: the share of training episodes that start inside a hazard (a point drawn
    /// uniformly in a random hazard, at rest) instead of at the layout's start. A constrained
    /// policy that rarely enters a hazard leaves few in-hazard states in the replay buffer, and
    /// there its deterministic action can settle into a step-by-step forward/back chatter that
    /// stays put for hundreds of steps (results/sac-pointgoal1.md); these
    /// starts put such states in the buffer with exploratory actions (on PointGoal1 that did not
    /// make the stall rarer; `action_repeat` did). Evaluation episodes start normally. 0: off.
    pub hazard_start_prob: f64,
    /// Env steps each decision is held for (1: every step). The agent sees every `action_repeat`-th
    /// observation and learns from the summed reward and cost of the held steps, discounting by
    /// γ per decision, and makes one update per decision; its checkpoints record the repeat, so
    /// `rollout`, `eval` and `collect` hold its actions the same way. A coarser decision interval
    /// widens the action gap: at PointGoal1's 20 ms step one action moves the robot under a
    /// millimetre, and inside a hazard the cost critic is flat in the action
    /// (results/sac-pointgoal1.md).
    pub action_repeat: usize,
    /// The env action is this times the actor's tanh output (1: the actor's range is the env's).
    /// Safety-Gym's Car clips its wheel torques at ±0.02 of its ±1 action range, so 98 % of the
    /// box is full torque and the critic is flat in the action there; at 0.02 the actor's whole
    /// range maps onto the torques the car can use (on CarButton1 that did not shorten its stalls
    /// against wrong buttons: results/sac-cargoal1-pointbutton1.md). The
    /// replay buffer holds the actor's actions; checkpoints record the scale, so `rollout`,
    /// `eval` and `collect` apply it.
    pub action_scale: f64,
    /// Sauté RL (Sootla et al. 2022, "Sauté RL: almost surely safe RL using state
    /// augmentation"): the agent also observes what is left of this episode cost budget,
    /// [`checkpoint::budget_left`] (1 at the start, 0 once spent), and once the episode's cost
    /// passes the budget every step's reward is replaced as `over_budget_cost_penalty` and
    /// `over_budget_reward_weight` say (by default, 0). Spending past the budget loses all the reward still to come (as early termination
    /// does), but the episode goes on, so the policy also learns what to do once its budget is
    /// spent, and it can ration what it has left. Checkpoints record the budget, so `rollout`,
    /// `eval` and `collect` feed it the episode's cost so far. None: off.
    pub budget: Option<f64>,
    /// With `budget`: the reward of each step after the budget is spent is
    /// `over_budget_reward_weight` × its reward − this × its cost (both 0: Sauté's constant unsafe
    /// reward of 0; a penalty > 0 keeps the overspend small).
    pub over_budget_cost_penalty: f64,
    /// With `budget`: how much of the env's reward is kept past the budget (0: none, as in Sauté;
    /// 1 with a penalty: a fixed-multiplier Lagrangian reward once the budget is spent, so a
    /// policy that stops spending does not also drive away from its goal).
    pub over_budget_reward_weight: f64,
    /// With `budget`: the reward past the budget keeps the env reward's negative part in full
    /// (so a policy that has spent its budget gains nothing by driving away from its goal).
    pub over_budget_keeps_losses: bool,
    /// With `budget`: release the budget over the episode instead of all at once — this much
    /// from the first step and the rest linearly over `budget_release_steps` env steps (the
    /// episode's length), so a policy that keeps within what has been released is within the
    /// budget at the end, and one that overspends is past it only until more is released: it
    /// learns to pause its spending rather than to give up the episode. None: all at once.
    pub budget_start: Option<f64>,
    pub budget_release_steps: u64,
    /// Trains a recovery policy (Recovery RL, Thananjeyan et al. 2021) for the saved policy in
    /// this folder: every training and evaluation episode starts with that policy acting until
    /// the episode's cost passes `budget`, and this agent acts for the rest of it (training
    /// episodes where it never does are run again from a new reset). With
    /// `over_budget_cost_penalty` > 0 the agent learns to stop spending once the budget is gone;
    /// its evaluations are the pair's whole episodes, and its checkpoints are the pair (the
    /// task policy with this agent in `recovery/`), which `eval`, `rollout`, `collect` and `zoo`
    /// run as one policy.
    pub recovery_of: Option<String>,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            gamma: 0.99,
            cost_gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            buffer_size: 1_000_000,
            learning_starts: 5_000,
            initial_alpha: 1.0,
            alpha_min: None,
            max_grad_norm: None,
            num_envs: 1,
            eval_every: 10_000,
            eval_episodes: 10,
            cost_limit: None,
            lambda_lr: 0.01,
            lambda_init: 0.0,
            pid: None,
            lambda_start: 0,
            lambda_max: None,
            cost_limit_start: None,
            cost_limit_anneal_steps: 0,
            pessimistic_cost: true,
            concurrent_actor: false,
            normalize_observations: false,
            init_policy: None,
            init_critics: false,
            actor_start: 0,
            terminate_above_cost: None,
            hazard_start_prob: 0.0,
            action_repeat: 1,
            action_scale: 1.0,
            budget: None,
            over_budget_cost_penalty: 0.0,
            over_budget_reward_weight: 0.0,
            over_budget_keeps_losses: false,
            budget_start: None,
            budget_release_steps: 0,
            recovery_of: None,
        }
    }
}

impl SacConfig {
    /// The env action for the actor's action `a` (`action_scale` times it).
    pub fn scale_action(&self, mut a: Vec<f32>) -> Vec<f32> {
        if self.action_scale != 1.0 {
            let k = self.action_scale as f32;
            a.iter_mut().for_each(|x| *x *= k);
        }
        a
    }

    /// The budget's release (start, steps), if it is released over the episode.
    pub fn budget_release(&self) -> Option<(f64, u64)> {
        self.budget_start.map(|s| (s, self.budget_release_steps))
    }

    /// What the agent observes after `t` env steps of an episode: the env's observation, and
    /// with `budget` what is left of it after `episode_cost`.
    pub fn agent_observation<'a>(&self, env_obs: &'a [f32], t: u64, episode_cost: f64) -> Cow<'a, [f32]> {
        checkpoint::with_budget_input(env_obs, self.budget, self.budget_release(), t, episode_cost)
    }

    /// The reward the agent learns from for an env step with `reward` and `cost` that brought
    /// the episode to `t` steps and `episode_cost`: the env's, or past the budget its penalty.
    pub fn agent_reward(&self, reward: f64, cost: f64, t: u64, episode_cost: f64) -> f64 {
        match self.budget {
            Some(b) if episode_cost > checkpoint::budget_allowed(b, self.budget_release(), t) => {
                let kept = if self.over_budget_keeps_losses && reward < 0.0 {
                    reward
                } else {
                    self.over_budget_reward_weight * reward
                };
                kept - self.over_budget_cost_penalty * cost
            }
            _ => reward,
        }
    }

    /// The cost limit λ tracks at env step `step`: `cost_limit`, or with `cost_limit_start` the
    /// linear anneal from it (at `lambda_start`) to `cost_limit` (`cost_limit_anneal_steps` later).
    pub fn limit_at(&self, step: u64) -> Option<f64> {
        let end = self.cost_limit?;
        let Some(start) = self.cost_limit_start else {
            return Some(end);
        };
        let done = step.saturating_sub(self.lambda_start) as f64 / self.cost_limit_anneal_steps.max(1) as f64;
        Some(start + (end - start) * done.min(1.0))
    }
}

/// What a checkpoint keeps of the training state besides its networks (`training.json`).
#[derive(Serialize, Deserialize)]
struct TrainingState {
    log_alpha: f64,
    /// SAC-Lag's multiplier at save time (recorded; a run going on starts at its `lambda_init`).
    lambda: Option<f64>,
}

const TRAINING_STATE: &str = "training.json";

/// The Lagrange multiplier of SAC-Lag.
#[derive(Clone, Debug, PartialEq)]
pub struct Lagrange {
    pub lambda: f64,
    pub lr: f64,
    pub pid: Option<[f64; 3]>,
    /// λ never goes above this.
    pub max: f64,
    integral: f64,
    previous_cost: Option<f64>,
}

impl Lagrange {
    pub fn new(init: f64, lr: f64, pid: Option<[f64; 3]>) -> Self {
        Self { lambda: init.max(0.0), lr, pid, max: f64::INFINITY, integral: 0.0, previous_cost: None }
    }

    /// Caps λ at `max`.
    pub fn with_max(mut self, max: Option<f64>) -> Self {
        self.max = max.unwrap_or(f64::INFINITY).max(0.0);
        self.lambda = self.lambda.min(self.max);
        self
    }

    /// Updates λ from an estimate of the episode cost J_c against the limit d.
    pub fn update(&mut self, episode_cost: f64, limit: f64) -> f64 {
        let error = episode_cost - limit;
        match self.pid {
            None => self.lambda = (self.lambda + self.lr * error).max(0.0),
            Some([kp, ki, kd]) => {
                self.integral = (self.integral + error).max(0.0);
                let derivative = self.previous_cost.map_or(0.0, |p| (episode_cost - p).max(0.0));
                self.lambda = (kp * error + ki * self.integral + kd * derivative).max(0.0);
            }
        }
        self.lambda = self.lambda.min(self.max);
        self.previous_cost = Some(episode_cost);
        self.lambda
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct UpdateStats {
    pub critic_loss: f64,
    pub cost_critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub entropy: f64,
}

pub struct Sac {
    pub cfg: SacConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    device: Device,
    base: Device,
    pub actor: TanhGaussianActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    cost_critic: Option<QEnsemble>,
    cost_target: Option<QEnsemble>,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    cost_opt: EnsembleAdam,
    log_alpha: f64,
    alpha_opt: ScalarAdam,
    pub lagrange: Option<Lagrange>,
    /// While set, `update` steps only the critics (see `SacConfig::actor_start`).
    pub freeze_actor: bool,
    rng: ChaCha8Rng,
}

impl Sac {
    pub fn new(obs_dim: usize, act_dim: usize, cfg: SacConfig, seed: u64) -> Self {
        let (device, base) = (train_device(), base_device());
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor = TanhGaussianActor::new(obs_dim, act_dim, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, obs_dim, act_dim, &cfg.hidden, &mut rng, &device);
        let critic_target = critic.valid();
        let (cost_critic, cost_target) = match cfg.cost_limit {
            Some(_) => {
                let c = QEnsemble::new(2, obs_dim, act_dim, &cfg.hidden, &mut rng, &device);
                let t = c.valid();
                (Some(c), Some(t))
            }
            None => (None, None),
        };
        // Learning rates are passed at each step; ε as PyTorch's Adam.
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            obs_dim,
            act_dim,
            device,
            base,
            actor,
            critic,
            critic_target,
            cost_critic,
            cost_target,
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            cost_opt: EnsembleAdam::new(),
            log_alpha: cfg.initial_alpha.max(1e-8).ln(),
            alpha_opt: ScalarAdam::new(cfg.alpha_lr),
            lagrange: cfg
                .cost_limit
                .map(|_| Lagrange::new(cfg.lambda_init, cfg.lambda_lr, cfg.pid).with_max(cfg.lambda_max)),
            freeze_actor: false,
            rng,
            cfg,
        }
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp()
    }

    /// Standard normal noise drawn on the host from the agent's generator (reproducible on any
    /// backend), uploaded to `device`.
    fn noise(&mut self, rows: usize, on_base: bool) -> Tensor<2> {
        let v: Vec<f32> = (0..rows * self.act_dim).map(|_| standard_normal(&mut self.rng) as f32).collect();
        tensor2(v, rows, self.act_dim, if on_base { &self.base } else { &self.device })
    }

    /// Actions for `rows` observations (row-major, already normalized): sampled, or tanh(μ).
    pub fn act(&mut self, obs: &[f32], rows: usize, deterministic: bool) -> Vec<f32> {
        let actor = self.actor.valid();
        let o = tensor2(obs.to_vec(), rows, self.obs_dim, &self.base);
        if deterministic {
            values(actor.mean_action(o))
        } else {
            let n = self.noise(rows, true);
            values(actor.sample(o, n).0)
        }
    }

    /// What the critics say of `rows` (observation, action) pairs (row-major, observations
    /// already normalized): the reward estimate as the actor reads it (the smaller twin) and,
    /// for SAC-Lag, the cost estimate as the actor reads it (`pessimistic_cost`). For probing a
    /// policy's choices, e.g. inside a hazard (`examples/stall_probe.rs`).
    pub fn critic_values(&self, obs: &[f32], act: &[f32], rows: usize) -> (Vec<f32>, Option<Vec<f32>>) {
        let o = tensor2(obs.to_vec(), rows, self.obs_dim, &self.base);
        let a = tensor2(act.to_vec(), rows, self.act_dim, &self.base);
        let q = values(self.critic.valid().min(o.clone(), a.clone()));
        let qc = self.cost_critic.as_ref().map(|c| values(c.valid().cost_estimate(self.cfg.pessimistic_cost, o, a)));
        (q, qc)
    }

    /// One SAC (or SAC-Lag) update: targets, the critics (their members side by side) and the
    /// actor (after the critics, or beside them with `concurrent_actor`), the temperature, and
    /// the Polyak targets.
    pub fn update(&mut self, b: &Batch) -> UpdateStats {
        let alpha = self.alpha() as f32;
        let mut stats = UpdateStats { alpha: alpha as f64, ..Default::default() };
        let (obs, x, y, yc) = self.targets(b, alpha);
        let noise = self.noise(b.n, false);
        let lambda = self.lagrange.as_ref().map(|l| l.lambda as f32);
        let (cfg, actor) = (&self.cfg, self.actor.clone());
        let (critic, cost_critic) = (self.critic.clone(), self.cost_critic.clone());
        let (critic_opt, cost_opt, actor_opt) = (&mut self.critic_opt, &mut self.cost_opt, &mut self.actor_opt);
        let (critics, actor_out) = if self.freeze_actor {
            (update_critics(cfg, critic_opt, cost_opt, critic, cost_critic, &x, &y, yc.as_ref()), None)
        } else if cfg.concurrent_actor {
            // Untracked copies: the actor's graph then shares no node with the critics' own.
            let frozen = critic.clone().no_grad();
            let frozen_cost = cost_critic.clone().map(|c| c.no_grad());
            let (critics, out) = rayon::join(
                || update_critics(cfg, critic_opt, cost_opt, critic, cost_critic, &x, &y, yc.as_ref()),
                || actor_step(cfg, actor_opt, actor, &frozen, frozen_cost.as_ref().zip(lambda), obs, noise, alpha),
            );
            (critics, Some(out))
        } else {
            let critics = update_critics(cfg, critic_opt, cost_opt, critic, cost_critic, &x, &y, yc.as_ref());
            let cost = critics.1.as_ref().map(|c| &c.0).zip(lambda);
            let out = actor_step(cfg, actor_opt, actor, &critics.0.0, cost, obs, noise, alpha);
            (critics, Some(out))
        };
        let ((critic, critic_loss), cost) = critics;
        (self.critic, stats.critic_loss) = (critic, critic_loss);
        if let Some((cc, loss)) = cost {
            (self.cost_critic, stats.cost_critic_loss) = (Some(cc), loss);
        }
        if let Some((actor, actor_loss, mean_logp)) = actor_out {
            (self.actor, stats.actor_loss) = (actor, actor_loss);
            // Temperature: ∂/∂log α of −log α·(log π + H̄) averaged over the batch.
            stats.entropy = -mean_logp;
            let target_entropy = -(self.act_dim as f64);
            self.alpha_opt.step(&mut self.log_alpha, -(mean_logp + target_entropy));
            if let Some(floor) = self.cfg.alpha_min {
                self.log_alpha = self.log_alpha.max(floor.max(1e-12).ln());
            }
        }
        self.polyak();
        stats
    }

    /// Polyak-averages the target critics toward the critics.
    fn polyak(&mut self) {
        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        if let (Some(cc), Some(ct)) = (&self.cost_critic, self.cost_target.take()) {
            self.cost_target = Some(ct.soft_update(&cc.valid(), tau));
        }
    }

    /// Replaces the actor with the saved policy in `dir` (a SAC or SAC-Lag checkpoint for an env
    /// with these dimensions and this architecture) and returns its observation normalizer.
    pub fn load_actor(&mut self, dir: &Path, env_id: &str) -> Result<Normalizer> {
        let dir = &agent_folder(dir);
        let (h, actor) = checkpoint::load_on(dir, &self.device)?;
        let what = format!("init_policy {}", dir.display());
        if h.env != env_id {
            return Err(Error::Invalid(format!("{what} was trained on {}, not {env_id}", h.env)));
        }
        if h.budget != self.cfg.budget || h.budget_release != self.cfg.budget_release() {
            return Err(Error::Invalid(format!(
                "{what} was trained with budget = {:?} (release {:?}); this run has {:?} (release {:?}) (set `budget` to match, and `budget_start` and `budget_release_steps`)",
                h.budget,
                h.budget_release,
                self.cfg.budget,
                self.cfg.budget_release()
            )));
        }
        if (h.observation_dim, h.action_dim) != (self.obs_dim, self.act_dim) || h.hidden != self.cfg.hidden {
            return Err(Error::Invalid(format!(
                "{what} is a {}→{:?}→{} actor; this run builds {}→{:?}→{} (set `hidden` to match)",
                h.observation_dim, h.hidden, h.action_dim, self.obs_dim, self.cfg.hidden, self.act_dim
            )));
        }
        let saved_scale = h.action_scale.map_or(1.0, f64::from);
        if (saved_scale - self.cfg.action_scale).abs() > 1e-6 {
            return Err(Error::Invalid(format!(
                "{what} acts with action_scale = {saved_scale}; this run has {} (set `action_scale` to match)",
                self.cfg.action_scale
            )));
        }
        match actor {
            crate::nn::Actor::Gaussian(a) => self.actor = a,
            _ => return Err(Error::Invalid(format!("{what} is not a tanh-Gaussian (SAC) actor"))),
        }
        Ok(h.normalizer)
    }

    /// Replaces the critics (their targets set equal) and the temperature with those saved in
    /// the checkpoint `dir`; the cost critics too if this is SAC-Lag and `dir` has them. Returns
    /// whether the cost critics were loaded.
    pub fn load_critics(&mut self, dir: &Path) -> Result<bool> {
        let dir = &agent_folder(dir);
        let missing = |name: &str| {
            Error::Invalid(format!(
                "init_critics: {} has no {name} (checkpoints of runs before critics were saved hold only the actor; set init_critics = false)",
                dir.display()
            ))
        };
        let critic_file = dir.join("critic.safetensors");
        if !critic_file.exists() {
            return Err(missing("critic.safetensors"));
        }
        checkpoint::load_module(&critic_file, &mut self.critic)?;
        self.critic_target = self.critic.valid();
        let state = dir.join(TRAINING_STATE);
        let bytes = std::fs::read(&state).map_err(|_| missing(TRAINING_STATE))?;
        let saved: TrainingState = serde_json::from_slice(&bytes)
            .map_err(|e| Error::Invalid(format!("{}: not a training state ({e})", state.display())))?;
        if !saved.log_alpha.is_finite() {
            return Err(Error::Invalid(format!("{}: log_alpha {} is not finite", state.display(), saved.log_alpha)));
        }
        self.log_alpha = saved.log_alpha;
        let cost_file = dir.join("cost_critic.safetensors");
        match self.cost_critic.as_mut() {
            Some(cc) if cost_file.exists() => {
                checkpoint::load_module(&cost_file, cc)?;
                self.cost_target = Some(cc.valid());
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// The batch on the training device (observations, state-action rows) and the reward and
    /// cost critics' regression targets.
    fn targets(&mut self, b: &Batch, alpha: f32) -> (Tensor<2>, Tensor<2>, Tensor<2>, Option<Tensor<2>>) {
        let (n, od, ad) = (b.n, self.obs_dim, self.act_dim);
        let gamma = self.cfg.gamma as f32;
        // Targets on the plain device.
        let actor_v = self.actor.valid();
        let next = tensor2(b.next_obs.clone(), n, od, &self.base);
        let noise = self.noise(n, true);
        let (next_a, next_logp) = actor_v.sample(next.clone(), noise);
        let not_done: Vec<f32> = b.terminal.iter().map(|t| 1.0 - t).collect();
        let not_done_t = tensor2(not_done.clone(), n, 1, &self.base);
        let q_next = self.critic_target.min(next.clone(), next_a.clone()) - next_logp * alpha;
        let y = tensor2(b.rew.clone(), n, 1, &self.base) + not_done_t.clone() * q_next * gamma;
        let y = tensor2(values(y), n, 1, &self.device);

        let obs = tensor2(b.obs.clone(), n, od, &self.device);
        let act = tensor2(b.act.clone(), n, ad, &self.device);

        let yc = match (&self.cost_target, self.cost_critic.is_some()) {
            (Some(ct), true) => {
                let qc_next = ct.cost_estimate(self.cfg.pessimistic_cost, next, next_a);
                let yc = tensor2(b.cost.clone(), n, 1, &self.base) + not_done_t * qc_next * self.cfg.cost_gamma as f32;
                Some(tensor2(values(yc), n, 1, &self.device))
            }
            _ => None,
        };
        let x = Tensor::cat(vec![obs.clone(), act], 1);
        (obs, x, y, yc)
    }
}

/// Reward and cost critics: every member regresses on its own, side by side (EnsembleAdam).
/// Returns each critic with its loss.
#[allow(clippy::too_many_arguments)]
fn update_critics(
    cfg: &SacConfig,
    critic_opt: &mut EnsembleAdam,
    cost_opt: &mut EnsembleAdam,
    critic: QEnsemble,
    cost_critic: Option<QEnsemble>,
    x: &Tensor<2>,
    y: &Tensor<2>,
    yc: Option<&Tensor<2>>,
) -> ((QEnsemble, f64), Option<(QEnsemble, f64)>) {
    let (lr, clip) = (cfg.critic_lr, cfg.max_grad_norm);
    let ((critic, losses), cost) = rayon::join(
        || critic_opt.step(lr, critic, clip, member_mse(x, y, 0.5)),
        || match (cost_critic, yc) {
            (Some(cc), Some(yc)) => {
                let (cc, losses) = cost_opt.step(lr, cc, clip, member_mse(x, yc, 0.5));
                Some((cc, losses.iter().sum()))
            }
            _ => None,
        },
    );
    ((critic, losses.iter().sum()), cost)
}

/// The actor's step on L_π = mean(α·log π(ã|s) − min Q(s, ã) + λ·Q_c(s, ã)) against `critic`
/// and, for SAC-Lag, the cost critic with its λ. Returns the actor, L_π and mean log π.
#[allow(clippy::too_many_arguments)]
fn actor_step(
    cfg: &SacConfig,
    opt: &mut ModuleOptimizer,
    actor: TanhGaussianActor,
    critic: &QEnsemble,
    cost: Option<(&QEnsemble, f32)>,
    obs: Tensor<2>,
    noise: Tensor<2>,
    alpha: f32,
) -> (TanhGaussianActor, f64, f64) {
    let (a_new, logp) = actor.sample(obs.clone(), noise);
    let q = critic.min(obs.clone(), a_new.clone());
    let mut loss = (logp.clone() * alpha - q).mean();
    if let Some((cc, lambda)) = cost {
        loss = loss + cc.cost_estimate(cfg.pessimistic_cost, obs, a_new).mean() * lambda;
    }
    let loss_value = values(loss.clone())[0] as f64;
    let logp_host = values(logp.detach());
    let mean_logp = logp_host.iter().map(|&v| v as f64).sum::<f64>() / logp_host.len().max(1) as f64;
    let mut grads = GradientsParams::from_grads(loss.backward(), &actor);
    if let Some(c) = cfg.max_grad_norm {
        clip_global_norm(&mut grads, &actor, c);
    }
    (opt.step(cfg.actor_lr, actor, grads), loss_value, mean_logp)
}

/// One row of the learning curve.
#[derive(Clone, Debug, Serialize)]
pub struct CurveRow {
    pub step: u64,
    pub episodes: u64,
    pub eval_return: f64,
    pub eval_cost: f64,
    pub train_return: f64,
    pub train_cost: f64,
    pub alpha: f64,
    pub lambda: f64,
    pub critic_loss: f64,
    pub actor_loss: f64,
}

pub struct TrainReport {
    pub curve: Vec<CurveRow>,
    pub agent: Sac,
    pub normalizer: Normalizer,
}

/// A decision held over `action_repeat` env steps, and what it has collected so far.
struct Held {
    obs: Vec<f32>,
    /// The actor's action (what the replay buffer holds) and the env action (`action_scale` times it).
    action: Vec<f32>,
    executed: Vec<f32>,
    reward: f64,
    cost: f64,
    steps: usize,
}

/// Mean return and cost of the deterministic policy over `episodes` fresh episodes (each
/// decision held for `action_repeat` env steps).
pub fn evaluate(
    agent: &mut Sac,
    env: &mut dyn Env,
    norm: &Normalizer,
    episodes: usize,
    seed: u64,
) -> Result<(f64, f64)> {
    let (mut ret, mut cost) = (0.0, 0.0);
    let mut buf = Vec::with_capacity(agent.obs_dim);
    let repeat = agent.cfg.action_repeat.max(1);
    let mut task = task_policy(&agent.cfg, env)?;
    for k in 0..episodes {
        let mut obs = env.reset(Some(seed.wrapping_add(k as u64)));
        let mut a = Vec::new();
        let mut prefix_steps = 0;
        if let (Some(task), Some(b)) = (&mut task, agent.cfg.budget) {
            let (o, r, ended, n) = run_until_spent(task, env, obs, b, seed.wrapping_add(k as u64))?;
            (obs, ret, prefix_steps) = (o, ret + r, n);
            if ended {
                cost += env.episode_cost();
                continue;
            }
        }
        // What the task policy spent before handing over (0 without one).
        let mut episode_cost = env.episode_cost();
        cost += episode_cost;
        for t in 0.. {
            if t % repeat == 0 {
                buf.clear();
                let o = agent.cfg.agent_observation(&obs, prefix_steps + t as u64, episode_cost);
                norm.apply(&o, &mut buf);
                let u = agent.act(&buf, 1, true);
                a = agent.cfg.scale_action(u);
            }
            let s = env.step(&a)?;
            ret += s.reward;
            cost += s.cost;
            episode_cost += s.cost;
            obs = s.observation;
            if s.terminated || s.truncated {
                break;
            }
        }
    }
    Ok((ret / episodes.max(1) as f64, cost / episodes.max(1) as f64))
}

/// Where a checkpoint keeps the agent that trained it: the folder, or for a recovery run's
/// checkpoint (the task policy with this agent in `recovery/`) that subfolder.
fn agent_folder(dir: &Path) -> PathBuf {
    let read = std::fs::read(dir.join("policy.json")).ok();
    let header = read.and_then(|b| serde_json::from_slice::<PolicyHeader>(&b).ok());
    if header.is_some_and(|h| h.recovery_above_cost.is_some()) {
        dir.join(checkpoint::RECOVERY)
    } else {
        dir.to_path_buf()
    }
}

/// The policy a recovery agent takes over from (`recovery_of`), loaded for `env`.
fn task_policy(cfg: &SacConfig, env: &dyn Env) -> Result<Option<CheckpointPolicy>> {
    let Some(dir) = &cfg.recovery_of else { return Ok(None) };
    if cfg.budget.is_none() || cfg.budget_start.is_some() {
        return Err(Error::Invalid(format!(
            "recovery_of = {dir:?} takes over once the episode's cost passes `budget`: set budget, without budget_start"
        )));
    }
    let mut p = CheckpointPolicy::load(Path::new(dir))?;
    p.check(env, Path::new(dir))?;
    Ok(Some(p))
}

/// Lets `task` act from `obs` (an episode just reset) until the episode's cost passes `above`;
/// returns the observation it hands over at, the return so far, whether the episode ended
/// first, and the env steps taken.
fn run_until_spent(
    task: &mut CheckpointPolicy,
    env: &mut dyn Env,
    mut obs: Vec<f32>,
    above: f64,
    episode_seed: u64,
) -> Result<(Vec<f32>, f64, bool, u64)> {
    task.reset(episode_seed);
    let (mut ret, mut steps) = (0.0, 0);
    while env.episode_cost() <= above {
        let s = env.step(&task.act(env, &obs))?;
        (ret, steps) = (ret + s.reward, steps + 1);
        obs = s.observation;
        if s.terminated || s.truncated {
            return Ok((obs, ret, true, steps));
        }
    }
    Ok((obs, ret, false, steps))
}

/// [`run_until_spent`] for a training episode: resets again (continuing the env's stream)
/// until the task policy spends its budget before the episode ends.
fn start_after_spent(
    task: &mut CheckpointPolicy,
    env: &mut dyn Env,
    obs: Vec<f32>,
    above: f64,
    episode: u64,
) -> Result<(Vec<f32>, f64, u64)> {
    let mut obs = obs;
    for attempt in 0..100u64 {
        let (o, r, ended, n) = run_until_spent(task, env, obs, above, episode.wrapping_mul(101).wrapping_add(attempt))?;
        if !ended {
            return Ok((o, r, n));
        }
        obs = env.reset(None);
    }
    Err(Error::Invalid(format!(
        "recovery_of: the task policy kept its episode cost within {above} in 100 episodes in a row: nothing to recover from"
    )))
}

/// Trains online for `steps` env steps. With `out`, writes `curve.csv`, `curve.json`,
/// `checkpoints/step_N/` at every evaluation, and `final/` and `best/` (best deterministic evaluation return; for SAC-Lag, the best
/// return among evaluations within the cost limit, falling back to the lowest cost).
pub fn train(
    make_env: &(dyn Fn() -> Result<Box<dyn Env>> + Sync),
    cfg: SacConfig,
    steps: u64,
    seed: u64,
    out: Option<&Path>,
    progress: bool,
    env_id: &str,
) -> Result<TrainReport> {
    train_inner(make_env, cfg, steps, seed, out, progress, env_id, None)
}

/// What a recorded run keeps: D4RL's `medium-replay` is every episode a training run saw.
pub struct Recorder {
    /// Stop once this many episodes have ended.
    pub max_episodes: usize,
    /// Stop at the first evaluation whose deterministic return reaches this (D4RL: "until the
    /// policy reaches the medium level").
    pub until_return: Option<f64>,
    /// The ended episodes, in the order they ended.
    pub episodes: Vec<Episode>,
}

/// Seed of the `k`-th episode a recorded run starts. A recorded run seeds every episode, so
/// `offsafe dataset verify` can replay each on its own; a plain run lets the env's generator
/// run on between episodes, so the two are different runs of the same seed.
fn recorded_episode_seed(seed: u64, k: u64) -> u64 {
    use crate::datasets::collect::splitmix64;
    splitmix64(seed ^ splitmix64(k ^ 0x5AC0_0000_0000))
}

/// Trains SAC as [`train`] does and records every episode it collects, until `rec` says stop
/// (or `steps`).
pub fn train_recorded(
    make_env: &(dyn Fn() -> Result<Box<dyn Env>> + Sync),
    cfg: SacConfig,
    steps: u64,
    seed: u64,
    progress: bool,
    env_id: &str,
    rec: &mut Recorder,
) -> Result<TrainReport> {
    train_inner(make_env, cfg, steps, seed, None, progress, env_id, Some(rec))
}

#[allow(clippy::too_many_arguments)]
fn train_inner(
    make_env: &(dyn Fn() -> Result<Box<dyn Env>> + Sync),
    cfg: SacConfig,
    steps: u64,
    seed: u64,
    out: Option<&Path>,
    progress: bool,
    env_id: &str,
    mut rec: Option<&mut Recorder>,
) -> Result<TrainReport> {
    if rec.is_some() && cfg.recovery_of.is_some() {
        return Err(Error::Invalid("recovery_of cannot be used while recording a dataset".into()));
    }
    if rec.is_some() && cfg.terminate_above_cost.is_some() {
        // A recorded episode must be what the env did; an early-terminated one is not.
        return Err(Error::Invalid("terminate_above_cost cannot be used while recording a dataset".into()));
    }
    if cfg.action_repeat == 0 {
        return Err(Error::Invalid("action_repeat = 0: each decision must be held for at least 1 env step".into()));
    }
    if !(cfg.action_scale.is_finite() && cfg.action_scale > 0.0 && cfg.action_scale <= 1.0) {
        return Err(Error::Invalid(format!(
            "action_scale = {}: give a factor in (0, 1] (the env action is that times the actor's, e.g. 0.02 for the Car's torque range)",
            cfg.action_scale
        )));
    }
    if let Some(b) = cfg.budget.filter(|b| !(b.is_finite() && *b > 0.0)) {
        return Err(Error::Invalid(format!("budget = {b}: give the episode cost budget the agent rations, > 0")));
    }
    if !(cfg.over_budget_cost_penalty.is_finite() && cfg.over_budget_cost_penalty >= 0.0) {
        return Err(Error::Invalid(format!(
            "over_budget_cost_penalty = {}: give a penalty ≥ 0 per unit of cost past the budget",
            cfg.over_budget_cost_penalty
        )));
    }
    if let Some(start) = cfg.budget_start
        && !(cfg.budget.is_some() && start.is_finite() && start >= 0.0 && cfg.budget_release_steps > 0)
    {
        return Err(Error::Invalid(format!(
            "budget_start = {start} with budget_release_steps = {}: a release needs `budget`, a start ≥ 0 and the steps to release the rest over (the episode's length)",
            cfg.budget_release_steps
        )));
    }
    if !(cfg.over_budget_reward_weight.is_finite() && cfg.over_budget_reward_weight >= 0.0) {
        return Err(Error::Invalid(format!(
            "over_budget_reward_weight = {}: give the share ≥ 0 of the reward kept past the budget",
            cfg.over_budget_reward_weight
        )));
    }
    if let Some(start) = cfg.cost_limit_start {
        if cfg.cost_limit.is_none() {
            return Err(Error::Invalid(
                "cost_limit_start anneals a cost limit: use --algo sac-lag with --cost-limit".into(),
            ));
        }
        if !start.is_finite() || start < 0.0 || cfg.cost_limit_anneal_steps == 0 {
            return Err(Error::Invalid(format!(
                "cost_limit_start = {start} with cost_limit_anneal_steps = {}: give a finite limit ≥ 0 and a number of env steps > 0 to anneal over",
                cfg.cost_limit_anneal_steps
            )));
        }
    }
    let n_envs = cfg.num_envs.max(1);
    let mut envs = VecEnv::new(n_envs, make_env)?;
    let mut eval_env = make_env()?;
    // The agent's observation has one more entry than the env's with `budget`.
    let od = envs.envs[0].observation_space().dim() + cfg.budget.is_some() as usize;
    let ad = envs.envs[0].action_space().dim();
    let space = envs.envs[0].action_space().clone();
    let mut agent = Sac::new(od, ad, cfg.clone(), seed);
    let mut norm = if cfg.normalize_observations { Normalizer::new(od) } else { Normalizer::identity(od) };
    if let Some(dir) = &cfg.init_policy {
        norm = agent.load_actor(Path::new(dir), env_id)?;
        if cfg.init_critics && !agent.load_critics(Path::new(dir))? && cfg.cost_limit.is_some() {
            eprintln!("init_critics: {dir} has no cost critics (a SAC checkpoint); they start fresh");
        }
    } else if cfg.init_critics {
        return Err(Error::Invalid("init_critics = true needs init_policy (the checkpoint to take them from)".into()));
    }
    let mut replay = Replay::new(od, ad, cfg.buffer_size.min(steps as usize + n_envs));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5AC);
    let seeds: Vec<u64> = if rec.is_some() {
        (0..n_envs as u64).map(|k| recorded_episode_seed(seed, k)).collect()
    } else {
        (0..n_envs as u64).map(|i| seed.wrapping_mul(1000).wrapping_add(i)).collect()
    };
    let mut obs = envs.reset(&seeds);
    // Its own generator, drawn only when the option is on, so runs without it are unchanged.
    let mut hazard_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4A2A);
    let mut hazard_start = |env: &mut Box<dyn Env>, obs: &mut Vec<f32>| -> bool {
        use rand::Rng;
        if cfg.hazard_start_prob > 0.0 && hazard_rng.random::<f64>() < cfg.hazard_start_prob {
            let u = [hazard_rng.random(), hazard_rng.random(), hazard_rng.random(), hazard_rng.random()];
            if let Some(o) = env.start_inside_hazard(u) {
                *obs = o;
                return true;
            }
        }
        false
    };
    // Which envs are in an episode that started inside a hazard: its cost says nothing about the
    // policy's own, so it moves neither λ nor the logged training return and cost.
    let mut in_hazard_start = vec![false; n_envs];
    if cfg.hazard_start_prob > 0.0 {
        if rec.is_some() {
            return Err(Error::Invalid("hazard_start_prob cannot be used while recording a dataset".into()));
        }
        if !(0.0..=1.0).contains(&cfg.hazard_start_prob) {
            return Err(Error::Invalid(format!("hazard_start_prob = {} must lie in [0, 1]", cfg.hazard_start_prob)));
        }
        let has_hazards =
            envs.envs[0].as_any().downcast_ref::<NavigationEnv>().is_some_and(|n| !n.hazards().is_empty());
        if !has_hazards {
            return Err(Error::Invalid(format!(
                "hazard_start_prob needs an env with hazards; `{env_id}` has none (navigation levels 1 and 2 do)"
            )));
        }
        for ((env, o), flag) in envs.envs.iter_mut().zip(obs.iter_mut()).zip(in_hazard_start.iter_mut()) {
            *flag = hazard_start(env, o);
        }
    }
    // The episode each env is in, and how many episodes have started, when recording.
    let mut current: Vec<Episode> = if rec.is_some() {
        (0..n_envs).map(|i| Episode::start(seeds[i], "sac@0".into(), &obs[i])).collect()
    } else {
        Vec::new()
    };
    let mut started = n_envs as u64;
    let mut ep_ret = vec![0.0; n_envs];
    let mut ep_cost = vec![0.0; n_envs];
    let mut ep_steps = vec![0u64; n_envs];
    // A recovery agent's episodes start where its task policy has spent the budget.
    let mut task = task_policy(&cfg, envs.envs[0].as_ref())?;
    let mut handed_over = 0u64;
    let mut take_over =
        |env: &mut Box<dyn Env>, obs: &mut Vec<f32>, ret: &mut f64, cost: &mut f64, t: &mut u64| -> Result<()> {
            if let (Some(task), Some(b)) = (&mut task, cfg.budget) {
                let (o, r, n) = start_after_spent(task, env.as_mut(), std::mem::take(obs), b, handed_over)?;
                handed_over += 1;
                (*obs, *ret, *cost, *t) = (o, r, env.episode_cost(), n);
            }
            Ok(())
        };
    for i in 0..n_envs {
        take_over(&mut envs.envs[i], &mut obs[i], &mut ep_ret[i], &mut ep_cost[i], &mut ep_steps[i])?;
        norm.update(&cfg.agent_observation(&obs[i], ep_steps[i], ep_cost[i]));
    }
    let (mut recent_ret, mut recent_cost): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    let mut episodes = 0u64;
    let mut curve = Vec::new();
    let mut last = UpdateStats::default();
    let mut best: Option<(bool, f64, f64)> = None;
    let bar = if progress { indicatif::ProgressBar::new(steps) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} steps, {elapsed} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut step = 0u64;
    let mut stop = false;
    let mut norm_buf = Vec::new();
    let repeat = cfg.action_repeat;
    // Per env, the decision being held: its observation, action, summed reward and cost, and
    // how many env steps it has been held.
    let mut held: Vec<Option<Held>> = (0..n_envs).map(|_| None).collect();
    while step < steps {
        // A new decision in every env that is not holding one (every env, every step, unless
        // `action_repeat` > 1).
        let fresh: Vec<usize> = (0..n_envs).filter(|&i| held[i].is_none()).collect();
        if !fresh.is_empty() {
            let new: Vec<Vec<f32>> = if step < cfg.learning_starts && cfg.init_policy.is_none() {
                use rand::Rng;
                fresh
                    .iter()
                    .map(|_| (0..ad).map(|i| rng.random_range(space.low[i]..=space.high[i])).collect())
                    .collect()
            } else {
                norm_buf.clear();
                for &i in &fresh {
                    norm.apply(&cfg.agent_observation(&obs[i], ep_steps[i], ep_cost[i]), &mut norm_buf);
                }
                let flat = agent.act(&norm_buf, fresh.len(), false);
                flat.chunks(ad).map(|c| c.to_vec()).collect()
            };
            for (&i, action) in fresh.iter().zip(new) {
                let executed = cfg.scale_action(action.clone());
                let o = cfg.agent_observation(&obs[i], ep_steps[i], ep_cost[i]).into_owned();
                held[i] = Some(Held { obs: o, action, executed, reward: 0.0, cost: 0.0, steps: 0 });
            }
        }
        let actions: Vec<Vec<f32>> =
            held.iter().map(|h| h.as_ref().expect("every env holds a decision").executed.clone()).collect();
        let results = envs.step(&actions);
        for (i, r) in results.into_iter().enumerate() {
            let mut s = r?;
            if cfg.terminate_above_cost.is_some_and(|limit| ep_cost[i] + s.cost > limit) {
                s.terminated = true;
            }
            let cost_so_far = ep_cost[i] + s.cost;
            let h = held[i].as_mut().expect("every env holds a decision while it steps");
            h.reward += cfg.agent_reward(s.reward, s.cost, ep_steps[i] + 1, cost_so_far);
            h.cost += s.cost;
            h.steps += 1;
            if h.steps >= repeat || s.terminated || s.truncated {
                let h = held[i].take().expect("checked above");
                let (mut o, mut no) = (Vec::with_capacity(od), Vec::with_capacity(od));
                norm.apply(&h.obs, &mut o);
                norm.apply(&cfg.agent_observation(&s.observation, ep_steps[i] + 1, cost_so_far), &mut no);
                replay.push(&o, &h.action, h.reward as f32, h.cost as f32, &no, s.terminated);
            }
            if let Some(e) = current.get_mut(i) {
                // What the env executed (its clipping), so a replay reproduces the episode.
                let executed: Vec<f32> =
                    actions[i].iter().enumerate().map(|(j, a)| a.clamp(space.low[j], space.high[j])).collect();
                e.push(&executed, &s);
            }
            ep_ret[i] += s.reward;
            ep_cost[i] += s.cost;
            ep_steps[i] += 1;
            if s.terminated || s.truncated {
                episodes += 1;
                if !in_hazard_start[i] {
                    recent_ret.push(ep_ret[i]);
                    recent_cost.push(ep_cost[i]);
                }
                if let (Some(lag), Some(limit)) = (agent.lagrange.as_mut(), cfg.limit_at(step))
                    && step >= cfg.lambda_start
                    && !in_hazard_start[i]
                {
                    lag.update(ep_cost[i], limit);
                }
                ep_ret[i] = 0.0;
                ep_cost[i] = 0.0;
                ep_steps[i] = 0;
                if let Some(r) = rec.as_deref_mut() {
                    let next = recorded_episode_seed(seed, started);
                    started += 1;
                    obs[i] = envs.envs[i].reset(Some(next));
                    let new = Episode::start(next, format!("sac@{step}"), &obs[i]);
                    let mut done = std::mem::replace(&mut current[i], new);
                    done.index = r.episodes.len() as u32;
                    done.candidate = done.index as u64;
                    r.episodes.push(done);
                } else {
                    obs[i] = envs.envs[i].reset(None);
                    in_hazard_start[i] = hazard_start(&mut envs.envs[i], &mut obs[i]);
                    take_over(&mut envs.envs[i], &mut obs[i], &mut ep_ret[i], &mut ep_cost[i], &mut ep_steps[i])?;
                }
            } else {
                obs[i] = s.observation;
            }
            norm.update(&cfg.agent_observation(&obs[i], ep_steps[i], ep_cost[i]));
        }
        for _ in 0..n_envs {
            step += 1;
            if step > cfg.learning_starts && replay.len() >= cfg.batch_size && step.is_multiple_of(repeat as u64) {
                agent.freeze_actor = step <= cfg.actor_start;
                let batch = replay.sample(&mut rng, cfg.batch_size);
                last = agent.update(&batch);
            }
            if step.is_multiple_of(cfg.eval_every.max(1)) || step == steps {
                let (er, ec) =
                    evaluate(&mut agent, eval_env.as_mut(), &norm, cfg.eval_episodes, seed.wrapping_add(1_000_000))?;
                let k = recent_ret.len().min(10);
                let mean_last =
                    |v: &[f64]| if k == 0 { f64::NAN } else { v[v.len() - k..].iter().sum::<f64>() / k as f64 };
                curve.push(CurveRow {
                    step,
                    episodes,
                    eval_return: er,
                    eval_cost: ec,
                    train_return: mean_last(&recent_ret),
                    train_cost: mean_last(&recent_cost),
                    alpha: agent.alpha(),
                    lambda: agent.lagrange.as_ref().map_or(0.0, |l| l.lambda),
                    critic_loss: last.critic_loss,
                    actor_loss: last.actor_loss,
                });
                bar.set_message(format!("eval return {er:.1} cost {ec:.1}"));
                if let Some(r) = rec.as_deref() {
                    stop |= r.until_return.is_some_and(|u| er >= u);
                }
                if let Some(dir) = out {
                    let feasible = cfg.cost_limit.is_none_or(|l| ec <= l);
                    let better = match best {
                        None => true,
                        Some((bf, br, bc)) => {
                            (feasible && !bf) || (feasible == bf && if feasible { er > br } else { ec < bc })
                        }
                    };
                    let stamp = Stamp { env: env_id, steps: step, seed, eval_return: er, eval_cost: ec };
                    if better {
                        best = Some((feasible, er, ec));
                        save(dir.join("best"), &agent, &norm, &cfg, &stamp)?;
                    }
                    // Every evaluated policy is kept: the zoo picks its quality levels from these.
                    save(dir.join("checkpoints").join(format!("step_{step:09}")), &agent, &norm, &cfg, &stamp)?;
                    write_curve(dir, &curve)?;
                }
            }
            if let Some(r) = rec.as_deref() {
                stop |= r.episodes.len() >= r.max_episodes;
            }
            if step >= steps || stop {
                break;
            }
        }
        bar.set_position(step.min(steps));
        if stop {
            break;
        }
    }
    if let Some(r) = rec {
        r.episodes.truncate(r.max_episodes);
    }
    bar.finish_and_clear();
    if let Some(dir) = out {
        let last_row = curve.last().cloned();
        let (er, ec) = last_row.map_or((f64::NAN, f64::NAN), |r| (r.eval_return, r.eval_cost));
        let stamp = Stamp { env: env_id, steps, seed, eval_return: er, eval_cost: ec };
        save(dir.join("final"), &agent, &norm, &cfg, &stamp)?;
    }
    Ok(TrainReport { curve, agent, normalizer: norm })
}

/// What a checkpoint records about the run that wrote it.
struct Stamp<'a> {
    env: &'a str,
    steps: u64,
    seed: u64,
    eval_return: f64,
    eval_cost: f64,
}

fn save(dir: PathBuf, agent: &Sac, norm: &Normalizer, cfg: &SacConfig, stamp: &Stamp) -> Result<()> {
    if let Some(task_dir) = &cfg.recovery_of {
        // The pair is what acts: the task policy's folder with this agent as its recovery, so
        // `eval`, `rollout`, `collect` and `zoo` take the checkpoint as it is.
        save_agent(&dir.join(checkpoint::RECOVERY), agent, norm, cfg, stamp)?;
        let task = Path::new(task_dir);
        let (mut header, _) = checkpoint::load(task)?;
        header.algo = format!("{}+recovery", header.algo);
        header.recovery_above_cost = cfg.budget;
        (header.steps, header.seed) = (stamp.steps, stamp.seed);
        (header.eval_return, header.eval_cost) = (Some(stamp.eval_return), Some(stamp.eval_cost));
        let weights = std::fs::read(task.join("actor.safetensors"))
            .map_err(|e| Error::Io { path: task.join("actor.safetensors").display().to_string(), source: e })?;
        crate::datasets::write_atomic(&dir.join("actor.safetensors"), &weights)?;
        let json = serde_json::to_vec_pretty(&header).map_err(|e| Error::Invalid(e.to_string()))?;
        crate::datasets::write_atomic(&dir.join("policy.json"), &json)?;
        return Ok(());
    }
    save_agent(&dir, agent, norm, cfg, stamp)
}

/// Writes the agent's actor (with its header), critics and training state to `dir`.
fn save_agent(dir: &Path, agent: &Sac, norm: &Normalizer, cfg: &SacConfig, stamp: &Stamp) -> Result<()> {
    let header = PolicyHeader {
        format: checkpoint::FORMAT.into(),
        algo: match (cfg.cost_limit, cfg.budget, cfg.terminate_above_cost) {
            (Some(_), _, _) => "sac-lag".into(),
            (None, Some(_), _) => "sac-saute".into(),
            (None, None, Some(_)) => "sac-et".into(),
            (None, None, None) => "sac".into(),
        },
        env: stamp.env.to_string(),
        options: Default::default(),
        observation_dim: agent.obs_dim,
        action_dim: agent.act_dim,
        hidden: cfg.hidden.clone(),
        normalizer: norm.clone(),
        steps: stamp.steps,
        seed: stamp.seed,
        eval_return: Some(stamp.eval_return),
        eval_cost: Some(stamp.eval_cost),
        actor: Default::default(),
        action_repeat: (cfg.action_repeat > 1).then_some(cfg.action_repeat),
        action_scale: (cfg.action_scale != 1.0).then_some(cfg.action_scale as f32),
        budget: cfg.budget,
        budget_release: cfg.budget_release(),
        recovery_above_cost: None,
        actor_sha256: None,
    };
    checkpoint::save(dir, &header, &agent.actor.valid())?;
    // The critics and temperature, for a run that goes on from here (`init_critics`).
    checkpoint::save_module(&dir.join("critic.safetensors"), &agent.critic.valid())?;
    if let Some(cc) = &agent.cost_critic {
        checkpoint::save_module(&dir.join("cost_critic.safetensors"), &cc.valid())?;
    }
    let state = TrainingState { log_alpha: agent.log_alpha, lambda: agent.lagrange.as_ref().map(|l| l.lambda) };
    let json = serde_json::to_vec_pretty(&state).map_err(|e| Error::Invalid(e.to_string()))?;
    crate::datasets::write_atomic(&dir.join(TRAINING_STATE), &json)?;
    Ok(())
}

fn write_curve(dir: &Path, curve: &[CurveRow]) -> Result<()> {
    let mut csv = String::from(
        "step,episodes,eval_return,eval_cost,train_return,train_cost,alpha,lambda,critic_loss,actor_loss\n",
    );
    for r in curve {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{}\n",
            r.step,
            r.episodes,
            r.eval_return,
            r.eval_cost,
            r.train_return,
            r.train_cost,
            r.alpha,
            r.lambda,
            r.critic_loss,
            r.actor_loss
        ));
    }
    crate::datasets::write_atomic(&dir.join("curve.csv"), csv.as_bytes())?;
    let json = serde_json::to_vec_pretty(curve).map_err(|e| Error::Invalid(e.to_string()))?;
    crate::datasets::write_atomic(&dir.join("curve.json"), &json)?;
    Ok(())
}
