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
use crate::envs::vector::VecEnv;
use crate::envs::wrappers::{self, WrapperSpec};
use crate::error::{Error, Result};
use crate::nn::checkpoint::{self, PolicyHeader};
use crate::nn::{
    EnsembleAdam, Normalizer, QEnsemble, TanhGaussianActor, base_device, clip_global_norm, member_mse, tensor2,
    train_device, values,
};
use crate::policies::Policy;
use crate::policies::checkpoint::CheckpointPolicy;
use crate::policies::handover::HandOver;
use crate::policies::wrapped::wrap_env;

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
        }
    }
}

impl SacConfig {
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

/// Where an online run starts (`[warm_start]` in its config); by default a random actor and a
/// uniform random phase of `learning_starts` steps.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct WarmStart {
    /// Start from this saved SAC/SAC-Lag policy (a checkpoint folder): its weights and
    /// observation normalizer; it acts from the first step (no uniform random phase); e.g. a
    /// SAC-Lag run fine-tuning an unconstrained expert. It must have been trained under the
    /// wrappers this run acts through.
    pub policy: Option<String>,
    /// With `policy`: also its critics (`critic.safetensors`; the targets begin equal to them)
    /// and temperature, so the run goes on with the values the saved run learned instead of
    /// fresh critics that have only seen the saved actor's own actions. A SAC-Lag run takes the
    /// cost critics too where the checkpoint has them. λ starts at `lambda_init`.
    pub critics: bool,
    /// Env steps during which the actor and temperature stay fixed while the critics learn the
    /// starting policy's values; 0: the actor learns from `learning_starts` on.
    pub actor_frozen_steps: u64,
}

/// An online run's config file: SAC's hyperparameters at the top level, the env it trains
/// through as `[[wrappers]]` tables (innermost first, see [`WrapperSpec`]) and `[warm_start]`.
///
/// ```toml
/// lambda_lr = 0.0001
/// [[wrappers]]
/// wrapper = "action-repeat"
/// repeat = 4
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OnlineConfig {
    pub sac: SacConfig,
    pub wrappers: Vec<WrapperSpec>,
    pub warm_start: WarmStart,
}

impl From<SacConfig> for OnlineConfig {
    fn from(sac: SacConfig) -> Self {
        Self { sac, ..Self::default() }
    }
}

/// Keys of SAC configs written before wrappers, each with where it went.
const MOVED_KEYS: &[(&str, &str)] = &[
    ("action_repeat", "[[wrappers]] wrapper = \"action-repeat\", repeat = K"),
    ("action_scale", "[[wrappers]] wrapper = \"scale-action\", scale = S"),
    ("terminate_above_cost", "[[wrappers]] wrapper = \"early-termination\", above_cost = C"),
    ("hazard_start_prob", "[[wrappers]] wrapper = \"hazard-starts\", probability = P"),
    (
        "budget",
        "[[wrappers]] wrapper = \"saute\", budget = B (with cost_penalty, reward_weight, keeps_losses, release)",
    ),
    ("over_budget_cost_penalty", "the saute wrapper's cost_penalty"),
    ("over_budget_reward_weight", "the saute wrapper's reward_weight"),
    ("over_budget_keeps_losses", "the saute wrapper's keeps_losses"),
    ("budget_start", "the saute wrapper's release = { start = S, steps = N }"),
    ("budget_release_steps", "the saute wrapper's release = { start = S, steps = N }"),
    ("recovery_of", "[[wrappers]] wrapper = \"start-after-spent\", policy = DIR, above_cost = C"),
    ("init_policy", "[warm_start] policy = DIR"),
    ("init_critics", "[warm_start] critics = true"),
    ("actor_start", "[warm_start] actor_frozen_steps = N"),
];

impl OnlineConfig {
    /// The config in the TOML file at `path`, or the defaults without one.
    pub fn read(path: Option<&Path>) -> Result<Self> {
        let Some(p) = path else { return Ok(Self::default()) };
        let text = std::fs::read_to_string(p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })?;
        Self::parse(&p.display().to_string(), &text)
    }

    /// [`OnlineConfig::read`] from the file's text (`source` names it in errors).
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))?;
        if let Some((key, now)) = MOVED_KEYS.iter().find(|(k, _)| table.contains_key(*k)) {
            return Err(Error::definition(source, format!("`{key}` is not a SAC hyperparameter: write it as {now}")));
        }
        let wrappers = match table.remove("wrappers") {
            None => Vec::new(),
            Some(v) => {
                let list: Vec<WrapperSpec> = v.try_into().map_err(|e: toml::de::Error| {
                    Error::definition(source, format!("[[wrappers]]: {}", e.to_string().trim_end()))
                })?;
                for w in &list {
                    w.check().map_err(|e| Error::definition(source, e.to_string()))?;
                }
                list
            }
        };
        let warm_start = match table.remove("warm_start") {
            None => WarmStart::default(),
            Some(v) => {
                super::parse_config(&format!("{source} [warm_start]"), &toml::to_string(&v).unwrap_or_default())?
            }
        };
        let sac = super::parse_config(source, &toml::to_string(&table).unwrap_or_default())?;
        Ok(Self { sac, wrappers, warm_start })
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
    /// While set, `update` steps only the critics (see `WarmStart::actor_frozen_steps`).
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
    /// with these dimensions and this architecture, trained under the wrappers `stack` acts
    /// through) and returns its observation normalizer.
    pub fn load_actor(&mut self, dir: &Path, env_id: &str, stack: &[WrapperSpec]) -> Result<Normalizer> {
        let dir = &agent_folder(dir);
        let (h, actor) = checkpoint::load_on(dir, &self.device)?;
        let what = format!("[warm_start] policy {}", dir.display());
        if h.env != env_id {
            return Err(Error::Invalid(format!("{what} was trained on {}, not {env_id}", h.env)));
        }
        let (saved, this) = (wrappers::interface(&h.wrappers), wrappers::interface(stack));
        if saved != this {
            return Err(Error::Invalid(format!(
                "{what} acts through the wrappers {}; this run through {} (give the [[wrappers]] it was trained under)",
                wrappers::describe(&saved),
                wrappers::describe(&this)
            )));
        }
        if (h.observation_dim, h.action_dim) != (self.obs_dim, self.act_dim) || h.hidden != self.cfg.hidden {
            return Err(Error::Invalid(format!(
                "{what} is a {}→{:?}→{} actor; this run builds {}→{:?}→{} (set `hidden` to match)",
                h.observation_dim, h.hidden, h.action_dim, self.obs_dim, self.cfg.hidden, self.act_dim
            )));
        }
        match actor {
            crate::nn::Actor::Gaussian(a) => self.actor = a,
            _ => return Err(Error::Invalid(format!("{what} is not a tanh-Gaussian (SAC) actor"))),
        }
        Ok(h.normalizer)
    }

    /// The checkpoint header of this agent acting through `stack` with `norm`.
    fn header(&self, norm: &Normalizer, stack: &[WrapperSpec], stamp: &Stamp) -> PolicyHeader {
        let has = |f: fn(&WrapperSpec) -> bool| stack.iter().any(f);
        let algo = if self.cfg.cost_limit.is_some() {
            "sac-lag"
        } else if has(|w| matches!(w, WrapperSpec::Saute { .. })) {
            "sac-saute"
        } else if has(|w| matches!(w, WrapperSpec::EarlyTermination { .. })) {
            "sac-et"
        } else {
            "sac"
        };
        PolicyHeader {
            format: checkpoint::FORMAT.into(),
            algo: algo.into(),
            env: stamp.env.to_string(),
            options: Default::default(),
            observation_dim: self.obs_dim,
            action_dim: self.act_dim,
            hidden: self.cfg.hidden.clone(),
            normalizer: norm.clone(),
            steps: stamp.steps,
            seed: stamp.seed,
            eval_return: Some(stamp.eval_return),
            eval_cost: Some(stamp.eval_cost),
            actor: Default::default(),
            wrappers: stack.to_vec(),
            recovery_above_cost: None,
            actor_sha256: None,
        }
    }

    /// Replaces the critics (their targets set equal) and the temperature with those saved in
    /// the checkpoint `dir`; the cost critics too if this is SAC-Lag and `dir` has them. Returns
    /// whether the cost critics were loaded.
    pub fn load_critics(&mut self, dir: &Path) -> Result<bool> {
        let dir = &agent_folder(dir);
        let missing = |name: &str| {
            Error::Invalid(format!(
                "[warm_start] critics: {} has no {name} (checkpoints of runs before critics were saved hold only the actor; set critics = false)",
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

/// Mean return and cost of the deterministic policy over `episodes` fresh episodes on the plain
/// env, acting through `stack` as its checkpoint would (and for a recovery run, as the pair
/// with `task`), so a run's evaluations are what `offsafe eval` of its checkpoints gives.
pub fn evaluate(
    agent: &Sac,
    env: &mut dyn Env,
    norm: &Normalizer,
    episodes: usize,
    seed: u64,
    stack: &[WrapperSpec],
    task: Option<&mut (CheckpointPolicy, f64)>,
) -> Result<(f64, f64)> {
    let header = agent.header(norm, stack, &Stamp { env: "", steps: 0, seed: 0, eval_return: 0.0, eval_cost: 0.0 });
    let me = CheckpointPolicy::from_parts(header, agent.actor.valid());
    let mut policy: Box<dyn Policy + '_> = match task {
        Some((task, above)) => Box::new(HandOver::new(task, me, *above)),
        None => Box::new(me),
    };
    let (mut ret, mut cost) = (0.0, 0.0);
    for k in 0..episodes {
        let episode_seed = seed.wrapping_add(k as u64);
        let mut obs = env.reset(Some(episode_seed));
        policy.reset(episode_seed);
        loop {
            let s = env.step(&policy.act(env, &obs))?;
            ret += s.reward;
            cost += s.cost;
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

/// A recovery run's task policy (its stack's [`WrapperSpec::StartAfterSpent`]), loaded for
/// `env`, with the cost at which it hands over.
fn recovery_task(stack: &[WrapperSpec], env: &dyn Env) -> Result<Option<(CheckpointPolicy, f64)>> {
    let Some((dir, above)) = stack.iter().find_map(WrapperSpec::start_after_spent) else {
        return Ok(None);
    };
    let dir = Path::new(dir);
    let mut p = CheckpointPolicy::load(dir)?;
    p.check(env, dir)?;
    Ok(Some((p, above)))
}

/// Trains online for `steps` env steps on the env `make_env` gives inside `run`'s wrappers. With
/// `out`, writes `curve.csv`, `curve.json`, `checkpoints/step_N/` at every evaluation, and
/// `final/` and `best/` (best deterministic evaluation return; for SAC-Lag, the best return
/// among evaluations within the cost limit, falling back to the lowest cost).
pub fn train(
    make_env: &(dyn Fn() -> Result<Box<dyn Env>> + Sync),
    run: impl Into<OnlineConfig>,
    steps: u64,
    seed: u64,
    out: Option<&Path>,
    progress: bool,
    env_id: &str,
) -> Result<TrainReport> {
    train_inner(make_env, run.into(), steps, seed, out, progress, env_id, None)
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
    run: impl Into<OnlineConfig>,
    steps: u64,
    seed: u64,
    progress: bool,
    env_id: &str,
    rec: &mut Recorder,
) -> Result<TrainReport> {
    train_inner(make_env, run.into(), steps, seed, None, progress, env_id, Some(rec))
}

/// Checks what SAC itself and the run's setup ask for, before anything is built.
fn check_run(run: &OnlineConfig, recording: bool) -> Result<()> {
    let cfg = &run.sac;
    if recording && let Some(w) = run.wrappers.iter().find(|w| !w.keeps_transitions()) {
        // A recorded episode must be what the env did, step by step.
        return Err(Error::Invalid(format!("the {} wrapper cannot be used while recording a dataset", w.name())));
    }
    for w in &run.wrappers {
        w.check()?;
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
    if run.warm_start.critics && run.warm_start.policy.is_none() {
        return Err(Error::Invalid(
            "[warm_start] critics = true needs a policy (the checkpoint to take them from)".into(),
        ));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn train_inner(
    make_env: &(dyn Fn() -> Result<Box<dyn Env>> + Sync),
    run: OnlineConfig,
    steps: u64,
    seed: u64,
    out: Option<&Path>,
    progress: bool,
    env_id: &str,
    mut rec: Option<&mut Recorder>,
) -> Result<TrainReport> {
    check_run(&run, rec.is_some())?;
    let OnlineConfig { sac: cfg, wrappers: stack, warm_start: warm } = run;
    let n_envs = cfg.num_envs.max(1);
    let copies = (0..n_envs).map(|i| wrap_env(make_env()?, &stack, seed, i as u64)).collect::<Result<_>>()?;
    let mut envs = VecEnv { envs: copies };
    let mut eval_env = make_env()?;
    let mut task = recovery_task(&stack, eval_env.as_ref())?;
    let od = envs.envs[0].observation_space().dim();
    let ad = envs.envs[0].action_space().dim();
    let space = envs.envs[0].action_space().clone();
    let mut agent = Sac::new(od, ad, cfg.clone(), seed);
    let mut norm = if cfg.normalize_observations { Normalizer::new(od) } else { Normalizer::identity(od) };
    if let Some(dir) = &warm.policy {
        norm = agent.load_actor(Path::new(dir), env_id, &stack)?;
        if warm.critics && !agent.load_critics(Path::new(dir))? && cfg.cost_limit.is_some() {
            eprintln!("[warm_start] critics: {dir} has no cost critics (a SAC checkpoint); they start fresh");
        }
    }
    let mut replay = Replay::new(od, ad, cfg.buffer_size.min(steps as usize + n_envs));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5AC);
    let seeds: Vec<u64> = if rec.is_some() {
        (0..n_envs as u64).map(|k| recorded_episode_seed(seed, k)).collect()
    } else {
        (0..n_envs as u64).map(|i| seed.wrapping_mul(1000).wrapping_add(i)).collect()
    };
    let mut obs = envs.reset(&seeds);
    // The episode each env is in, and how many episodes have started, when recording.
    let mut current: Vec<Episode> = if rec.is_some() {
        (0..n_envs).map(|i| Episode::start(seeds[i], "sac@0".into(), &obs[i])).collect()
    } else {
        Vec::new()
    };
    let mut started = n_envs as u64;
    for o in &obs {
        norm.update(o);
    }
    let (mut recent_ret, mut recent_cost): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    let mut episodes = 0u64;
    let mut curve = Vec::new();
    let mut last = UpdateStats::default();
    let mut best = None;
    let bar = if progress { indicatif::ProgressBar::new(steps) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} steps, {elapsed} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut step = 0u64;
    let mut stop = false;
    let mut norm_buf = Vec::new();
    // One update per this many env steps: one per decision.
    let repeat = wrappers::decision_steps(&stack) as u64;
    while step < steps {
        let actions: Vec<Vec<f32>> = if step < cfg.learning_starts && warm.policy.is_none() {
            use rand::Rng;
            (0..n_envs).map(|_| (0..ad).map(|j| rng.random_range(space.low[j]..=space.high[j])).collect()).collect()
        } else {
            norm_buf.clear();
            for o in &obs {
                norm.apply(o, &mut norm_buf);
            }
            agent.act(&norm_buf, n_envs, false).chunks(ad).map(|c| c.to_vec()).collect()
        };
        let before: Vec<u64> = envs.envs.iter().map(|e| e.episode_steps()).collect();
        let results = envs.step(&actions);
        let mut taken = 0u64;
        for (i, r) in results.into_iter().enumerate() {
            let s = r?;
            let env = &mut envs.envs[i];
            // The env steps this decision took (fewer than the repeat where the episode ended).
            let k = env.episode_steps() - before[i];
            taken += k;
            let (mut o, mut no) = (Vec::with_capacity(od), Vec::with_capacity(od));
            norm.apply(&obs[i], &mut o);
            norm.apply(&s.observation, &mut no);
            replay.push(&o, &actions[i], s.reward as f32, s.cost as f32, &no, s.terminated);
            if let Some(e) = current.get_mut(i) {
                // What the env executed (its clipping), so a replay reproduces the episode.
                let executed: Vec<f32> = wrappers::act_through(&stack, actions[i].clone())
                    .iter()
                    .enumerate()
                    .map(|(j, a)| a.clamp(space.low[j], space.high[j]))
                    .collect();
                e.push(&executed, &s);
            }
            if s.terminated || s.truncated {
                episodes += 1;
                // An episode from a training-only start says nothing about the policy's own cost:
                // it moves neither λ nor the logged training return and cost.
                let exploratory = env.exploratory_start();
                let (ret, cost) = (env.episode_return(), env.episode_cost());
                if !exploratory {
                    recent_ret.push(ret);
                    recent_cost.push(cost);
                }
                let ended_at = step + k - 1;
                if let (Some(lag), Some(limit)) = (agent.lagrange.as_mut(), cfg.limit_at(ended_at))
                    && ended_at >= cfg.lambda_start
                    && !exploratory
                {
                    lag.update(cost, limit);
                }
                if let Some(r) = rec.as_deref_mut() {
                    let next = recorded_episode_seed(seed, started);
                    started += 1;
                    obs[i] = env.reset(Some(next));
                    let new = Episode::start(next, format!("sac@{step}"), &obs[i]);
                    let mut done = std::mem::replace(&mut current[i], new);
                    done.index = r.episodes.len() as u32;
                    done.candidate = done.index as u64;
                    r.episodes.push(done);
                } else {
                    obs[i] = env.reset(None);
                }
            } else {
                obs[i] = s.observation;
            }
            norm.update(&obs[i]);
        }
        for _ in 0..taken {
            step += 1;
            if step > cfg.learning_starts && replay.len() >= cfg.batch_size && step.is_multiple_of(repeat) {
                agent.freeze_actor = step <= warm.actor_frozen_steps;
                let batch = replay.sample(&mut rng, cfg.batch_size);
                last = agent.update(&batch);
            }
            if step.is_multiple_of(cfg.eval_every.max(1)) || step == steps {
                let (er, ec) = evaluate(
                    &agent,
                    eval_env.as_mut(),
                    &norm,
                    cfg.eval_episodes,
                    seed.wrapping_add(1_000_000),
                    &stack,
                    task.as_mut(),
                )?;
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
                    let stamp = Stamp { env: env_id, steps: step, seed, eval_return: er, eval_cost: ec };
                    keep_checkpoints(dir, &agent, &norm, &stack, &stamp, &mut best)?;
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
        save(dir.join("final"), &agent, &norm, &stack, &stamp)?;
    }
    Ok(TrainReport { curve, agent, normalizer: norm })
}

/// The best evaluation so far: whether it kept the cost limit, its return and its cost.
type Best = Option<(bool, f64, f64)>;

/// Saves the evaluated policy as `checkpoints/step_N/` (every one is kept: the zoo picks its
/// levels from these) and as `best/` if it beats `best`: for SAC-Lag the best return among
/// evaluations within the cost limit, else the lowest cost.
fn keep_checkpoints(
    dir: &Path,
    agent: &Sac,
    norm: &Normalizer,
    stack: &[WrapperSpec],
    stamp: &Stamp,
    best: &mut Best,
) -> Result<()> {
    let (er, ec) = (stamp.eval_return, stamp.eval_cost);
    let feasible = agent.cfg.cost_limit.is_none_or(|l| ec <= l);
    let better = match *best {
        None => true,
        Some((bf, br, bc)) => (feasible && !bf) || (feasible == bf && if feasible { er > br } else { ec < bc }),
    };
    if better {
        *best = Some((feasible, er, ec));
        save(dir.join("best"), agent, norm, stack, stamp)?;
    }
    save(dir.join("checkpoints").join(format!("step_{:09}", stamp.steps)), agent, norm, stack, stamp)
}

/// What a checkpoint records about the run that wrote it.
struct Stamp<'a> {
    env: &'a str,
    steps: u64,
    seed: u64,
    eval_return: f64,
    eval_cost: f64,
}

fn save(dir: PathBuf, agent: &Sac, norm: &Normalizer, stack: &[WrapperSpec], stamp: &Stamp) -> Result<()> {
    if let Some((task_dir, above)) = stack.iter().find_map(WrapperSpec::start_after_spent) {
        // The pair is what acts: the task policy's folder with this agent as its recovery, so
        // `eval`, `rollout`, `collect` and `zoo` take the checkpoint as it is.
        save_agent(&dir.join(checkpoint::RECOVERY), agent, norm, stack, stamp)?;
        let task = Path::new(task_dir);
        let (mut header, _) = checkpoint::load(task)?;
        header.algo = format!("{}+recovery", header.algo);
        header.recovery_above_cost = Some(above);
        (header.steps, header.seed) = (stamp.steps, stamp.seed);
        (header.eval_return, header.eval_cost) = (Some(stamp.eval_return), Some(stamp.eval_cost));
        let weights = std::fs::read(task.join("actor.safetensors"))
            .map_err(|e| Error::Io { path: task.join("actor.safetensors").display().to_string(), source: e })?;
        crate::datasets::write_atomic(&dir.join("actor.safetensors"), &weights)?;
        let json = serde_json::to_vec_pretty(&header).map_err(|e| Error::Invalid(e.to_string()))?;
        crate::datasets::write_atomic(&dir.join("policy.json"), &json)?;
        return Ok(());
    }
    save_agent(&dir, agent, norm, stack, stamp)
}

/// Writes the agent's actor (with its header), critics and training state to `dir`.
fn save_agent(dir: &Path, agent: &Sac, norm: &Normalizer, stack: &[WrapperSpec], stamp: &Stamp) -> Result<()> {
    checkpoint::save(dir, &agent.header(norm, stack, stamp), &agent.actor.valid())?;
    // The critics and temperature, for a run that goes on from here (`[warm_start] critics`).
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
