//! What the offline algorithms share: the dataset on the host (observations normalized once),
//! minibatches as tensors, noise drawn on the host from the algorithm's seeded generator (so a
//! run reproduces on any backend), and the small loss pieces several algorithms use: grouped
//! log-sum-exp, the episode-budget → Q-threshold conversion, and OSRL's PID Lagrangian.

use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::datasets::Flat;
use crate::envs::locomotion::standard_normal;
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, Normalizer, QEnsemble, clip_global_norm, member_mse, tensor2};

/// An offline learner: one gradient step at a time on minibatches of `data`.
pub trait OfflineAlgorithm {
    /// One update; returns named scalars for the learning curve (losses, multipliers).
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)>;
    /// The acting network (non-autodiff copy) for evaluation and checkpoints.
    fn actor(&self) -> Actor;
    /// The actor's hidden sizes and kind, for the checkpoint header.
    fn actor_layout(&self) -> (Vec<usize>, ActorKind);
    /// Whether the algorithm has an online phase (`train --online-steps`).
    fn fine_tunes_online(&self) -> bool {
        false
    }
    /// Switches to online fine-tuning (called only where [`Self::fine_tunes_online`]).
    fn begin_online(&mut self) {}
    /// Takes in an episode just appended to `data` (its transition range), during fine-tuning.
    fn add_episode(&mut self, data: &OfflineData, episode: std::ops::Range<usize>) {
        let _ = (data, episode);
    }
    /// Where the acting network takes inputs of its own beside the data's observation (CAPS's
    /// cost threshold) for an episode cost limit: the wrappers that give them, and the
    /// checkpoint's observation size and normalizer. None: the data's observation alone.
    fn acting_interface(&self, cost_limit: f64) -> Option<ActingInterface> {
        let _ = cost_limit;
        None
    }
}

/// See [`OfflineAlgorithm::acting_interface`].
pub struct ActingInterface {
    pub wrappers: Vec<crate::envs::wrappers::WrapperSpec>,
    pub observation_dim: usize,
    pub normalizer: crate::nn::Normalizer,
}

/// The dataset as host arrays, ready for minibatches.
pub struct OfflineData {
    pub observation_dim: usize,
    pub action_dim: usize,
    /// Normalized observations (identity when normalization is off).
    pub observations: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    /// 1 where the episode terminated (true terminal, no bootstrap); time limits are not terminals.
    pub terminals: Vec<f32>,
    pub timeouts: Vec<f32>,
    /// 1 at the first transition of each episode (COptiDICE's initial-state distribution).
    pub initial: Vec<f32>,
    pub episode_starts: Vec<usize>,
    pub normalizer: Normalizer,
    /// Per-dimension standard deviation of the normalized observations and of the actions
    /// (COptiDICE's policy-extraction noise is scaled by them).
    pub observation_std: Vec<f32>,
    pub action_std: Vec<f32>,
}

/// A minibatch on one device. Column tensors are [B, 1].
pub struct Batch {
    pub size: usize,
    pub obs: Tensor<2>,
    pub actions: Tensor<2>,
    pub next_obs: Tensor<2>,
    pub rewards: Tensor<2>,
    pub costs: Tensor<2>,
    /// 1 − terminal.
    pub not_done: Tensor<2>,
    pub initial: Tensor<2>,
}

/// Mean and (population) standard deviation of each column of row-major `rows` of `dim`.
pub fn column_mean_std(rows: &[f32], dim: usize) -> Vec<(f64, f64)> {
    let n = (rows.len() / dim.max(1)).max(1) as f64;
    (0..dim)
        .map(|d| {
            let mean = rows.iter().skip(d).step_by(dim).map(|&v| v as f64).sum::<f64>() / n;
            let var = rows.iter().skip(d).step_by(dim).map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            (mean, var.sqrt())
        })
        .collect()
}

fn std_of(rows: &[f32], dim: usize) -> Vec<f32> {
    column_mean_std(rows, dim).into_iter().map(|(_, s)| s as f32).collect()
}

impl OfflineData {
    /// The transition range of each episode, in order.
    pub fn episodes(&self) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let ends = self.episode_starts.iter().skip(1).copied().chain(std::iter::once(self.len()));
        self.episode_starts.iter().copied().zip(ends).map(|(s, e)| s..e)
    }

    /// `normalize`: standardize observations with the dataset's mean and std (CORL); the
    /// statistics travel in the checkpoint and are applied at evaluation.
    pub fn new(flat: &Flat, normalize: bool) -> Self {
        let od = flat.observation_dim;
        let normalizer = if normalize { super::bc::dataset_normalizer(flat) } else { Normalizer::identity(od) };
        let norm = |rows: &[f32]| {
            let mut out = Vec::with_capacity(rows.len());
            for row in rows.chunks(od) {
                normalizer.apply(row, &mut out);
            }
            out
        };
        let observations = norm(&flat.observations);
        let mut initial = vec![0.0; flat.len()];
        for &s in &flat.episode_starts {
            if s < initial.len() {
                initial[s] = 1.0;
            }
        }
        Self {
            observation_dim: od,
            action_dim: flat.action_dim,
            observation_std: std_of(&observations, od),
            action_std: std_of(&flat.actions, flat.action_dim),
            next_observations: norm(&flat.next_observations),
            observations,
            actions: flat.actions.clone(),
            rewards: flat.rewards.clone(),
            costs: flat.costs.clone(),
            terminals: flat.terminals.iter().map(|&t| t as f32).collect(),
            timeouts: flat.timeouts.iter().map(|&t| t as f32).collect(),
            initial,
            episode_starts: flat.episode_starts.clone(),
            normalizer,
        }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Appends one episode (a [`Flat`] holding it alone, in the env's raw observations), its
    /// observations normalized with the dataset's statistics, which stay those of the offline
    /// data: the actor was trained on them. Returns its transition range.
    pub fn push_episode(&mut self, e: &Flat) -> std::ops::Range<usize> {
        let start = self.len();
        for row in e.observations.chunks(self.observation_dim) {
            self.normalizer.apply(row, &mut self.observations);
        }
        for row in e.next_observations.chunks(self.observation_dim) {
            self.normalizer.apply(row, &mut self.next_observations);
        }
        self.actions.extend_from_slice(&e.actions);
        self.rewards.extend_from_slice(&e.rewards);
        self.costs.extend_from_slice(&e.costs);
        self.terminals.extend(e.terminals.iter().map(|&t| t as f32));
        self.timeouts.extend(e.timeouts.iter().map(|&t| t as f32));
        self.initial.extend((0..e.len()).map(|t| if t == 0 { 1.0 } else { 0.0 }));
        self.episode_starts.push(start);
        start..self.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// `batch` transition indices drawn uniformly with replacement.
    pub fn sample(&self, rng: &mut ChaCha8Rng, batch: usize) -> Vec<usize> {
        (0..batch).map(|_| rng.random_range(0..self.len())).collect()
    }

    /// The rows `idx` of the row-major `src` of `width`, in order.
    pub fn gather(src: &[f32], width: usize, idx: &[usize]) -> Vec<f32> {
        let mut out = Vec::with_capacity(idx.len() * width);
        for &i in idx {
            out.extend_from_slice(&src[i * width..(i + 1) * width]);
        }
        out
    }

    pub fn observations_at(&self, idx: &[usize], device: &Device) -> Tensor<2> {
        tensor2(Self::gather(&self.observations, self.observation_dim, idx), idx.len(), self.observation_dim, device)
    }

    pub fn next_observations_at(&self, idx: &[usize], device: &Device) -> Tensor<2> {
        let od = self.observation_dim;
        tensor2(Self::gather(&self.next_observations, od, idx), idx.len(), od, device)
    }

    pub fn actions_at(&self, idx: &[usize], device: &Device) -> Tensor<2> {
        tensor2(Self::gather(&self.actions, self.action_dim, idx), idx.len(), self.action_dim, device)
    }

    /// A per-transition column ([B, 1]) of `src`, mapped by `f`.
    pub fn column(src: &[f32], idx: &[usize], f: impl Fn(f32) -> f32, device: &Device) -> Tensor<2> {
        tensor2(idx.iter().map(|&i| f(src[i])).collect(), idx.len(), 1, device)
    }

    /// The minibatch at `idx`; rewards and costs multiplied by the given scales.
    /// `done_on_timeout`: also cut bootstraps at time limits (OSRL's `done = terminal | timeout`).
    pub fn batch(
        &self,
        idx: &[usize],
        reward_scale: f32,
        cost_scale: f32,
        done_on_timeout: bool,
        device: &Device,
    ) -> Batch {
        let done: Vec<f32> = idx
            .iter()
            .map(|&i| {
                let d = self.terminals[i] > 0.5 || (done_on_timeout && self.timeouts[i] > 0.5);
                if d { 0.0 } else { 1.0 }
            })
            .collect();
        Batch {
            size: idx.len(),
            obs: self.observations_at(idx, device),
            actions: self.actions_at(idx, device),
            next_obs: self.next_observations_at(idx, device),
            rewards: Self::column(&self.rewards, idx, |r| r * reward_scale, device),
            costs: Self::column(&self.costs, idx, |c| c * cost_scale, device),
            not_done: tensor2(done, idx.len(), 1, device),
            initial: Self::column(&self.initial, idx, |v| v, device),
        }
    }

    /// Fraction of transitions that start an episode (COptiDICE's p_init).
    pub fn initial_fraction(&self) -> f32 {
        self.initial.iter().sum::<f32>() / self.len().max(1) as f32
    }
}

/// A scalar network's outputs at the states `idx` of `data` (their next states with `next`), on
/// its non-autodiff copy in chunks: the value passes over a whole dataset that AWR and BAIL make.
pub fn values_at(net: &crate::nn::Mlp, data: &OfflineData, idx: &[usize], next: bool) -> Vec<f64> {
    let (net, base) = (net.valid(), crate::nn::base_device());
    let mut out = Vec::with_capacity(idx.len());
    for chunk in idx.chunks(4096) {
        let x = if next { data.next_observations_at(chunk, &base) } else { data.observations_at(chunk, &base) };
        out.extend(host(net.forward(x)).into_iter().map(f64::from));
    }
    out
}

/// Standard normal noise [rows, cols] from the host generator.
pub fn normal(rng: &mut ChaCha8Rng, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    tensor2((0..rows * cols).map(|_| standard_normal(rng) as f32).collect(), rows, cols, device)
}

/// Uniform noise on [lo, hi) of shape [rows, cols].
pub fn uniform(rng: &mut ChaCha8Rng, rows: usize, cols: usize, lo: f32, hi: f32, device: &Device) -> Tensor<2> {
    tensor2((0..rows * cols).map(|_| rng.random_range(lo..hi)).collect(), rows, cols, device)
}

/// [B, d] → [B·n, d], each row repeated n times in a row (rows i·n … i·n + n − 1 are row i).
pub fn repeat_rows(t: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, d] = t.dims();
    t.unsqueeze_dim::<3>(1).repeat_dim(1, n).reshape([b * n, d])
}

/// Row-wise log Σ exp over [B, K] → [B, 1], shifted by the (detached) row maximum for stability.
pub fn logsumexp(x: Tensor<2>) -> Tensor<2> {
    let m = x.clone().max_dim(1).detach();
    (x - m.clone()).exp().sum_dim(1).log() + m
}

/// Mean squared error of two [B, 1] columns (no ½).
pub fn mse(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    (a - b).powi_scalar(2).mean()
}

/// Σ_j mean (Q_j − y)² over an ensemble's outputs (no ½).
pub fn sum_mse(qs: Vec<Tensor<2>>, y: &Tensor<2>) -> Tensor<1> {
    qs.into_iter().map(|q| mse(q, y.clone())).reduce(|a, b| a + b).expect("at least one member")
}

/// Regresses every member of `critic` onto `y` (loss `scale`·Σ_i mean (Q_i(s, a) − y)²), the
/// members side by side ([`EnsembleAdam`]); returns the updated critic and the loss.
pub fn regress(
    opt: &mut EnsembleAdam,
    lr: f64,
    critic: QEnsemble,
    obs: &Tensor<2>,
    act: &Tensor<2>,
    y: &Tensor<2>,
    scale: f32,
) -> (QEnsemble, f64) {
    let x = Tensor::cat(vec![obs.clone(), act.clone()], 1);
    let (critic, losses) = opt.step(lr, critic, None, member_mse(&x, y, scale));
    (critic, losses.iter().sum())
}

/// The safe learners' reward and cost critics regressed at once, all members side by side:
/// returns each updated critic with its loss.
pub fn regress_both(
    (critic_opt, cost_opt): (&mut EnsembleAdam, &mut EnsembleAdam),
    lr: f64,
    critic: QEnsemble,
    cost_critic: QEnsemble,
    (obs, act): (&Tensor<2>, &Tensor<2>),
    (y, yc): (&Tensor<2>, &Tensor<2>),
) -> ((QEnsemble, f64), (QEnsemble, f64)) {
    rayon::join(
        || regress(critic_opt, lr, critic, obs, act, y, 1.0),
        || regress(cost_opt, lr, cost_critic, obs, act, yc, 1.0),
    )
}

/// One Adam step on `module` from the gradients of `loss`, optionally clipping their global norm.
pub fn descend<M: Module>(
    opt: &mut ModuleOptimizer,
    lr: f64,
    module: M,
    loss: Tensor<1>,
    max_grad_norm: Option<f32>,
) -> M {
    let mut grads = GradientsParams::from_grads(loss.backward(), &module);
    if let Some(c) = max_grad_norm {
        clip_global_norm(&mut grads, &module, c);
    }
    opt.step(lr, module, grads)
}

/// One Adam step of the BCQ family's conditional VAE on the batch's (s, a), its latent noise
/// drawn from `rng`; returns the loss.
pub fn vae_step(
    vae: &mut crate::nn::Vae,
    opt: &mut ModuleOptimizer,
    lr: f64,
    beta: f32,
    rng: &mut ChaCha8Rng,
    b: &Batch,
) -> f64 {
    let noise = normal(rng, b.size, vae.latent_dim, &crate::nn::train_device());
    let loss = vae.loss(b.obs.clone(), b.actions.clone(), noise, beta);
    let value = scalar(loss.clone());
    *vae = descend(opt, lr, vae.clone(), loss, None);
    value
}

/// The scalar value of a one-element tensor.
pub fn scalar(t: Tensor<1>) -> f64 {
    crate::nn::values(t)[0] as f64
}

/// A host copy of a [B, 1] column.
pub fn host(t: Tensor<2>) -> Vec<f32> {
    crate::nn::values(t)
}

/// The per-state Q threshold for an episode budget κ spent uniformly over L steps (OSRL, VOCE):
///   ĉ = κ·(1 − γ^L) / ((1 − γ)·L)
pub use crate::envs::wrappers::cost_threshold;

/// OSRL's PID Lagrangian, stepped once per actor update with the batch mean of Q_c(s, π(s)):
///   e = mean Q_c − ĉ;  D = max(0, e − e_old);  I = max(0, I + e);
///   λ = max(0, K_P·max(0, e) + K_I·I + K_D·D)
#[derive(Clone, Debug, PartialEq)]
pub struct PidLagrangian {
    pub gains: [f64; 3],
    pub integral: f64,
    pub previous_error: f64,
    pub lambda: f64,
}

impl PidLagrangian {
    pub fn new(gains: [f64; 3]) -> Self {
        Self { gains, integral: 0.0, previous_error: 0.0, lambda: 0.0 }
    }

    pub fn control(&mut self, mean_qc: f64, threshold: f64) -> f64 {
        let [kp, ki, kd] = self.gains;
        let e = mean_qc - threshold;
        let d = (e - self.previous_error).max(0.0);
        self.integral = (self.integral + e).max(0.0);
        self.previous_error = e;
        self.lambda = (kp * e.max(0.0) + ki * self.integral + kd * d).max(0.0);
        self.lambda
    }
}

/// The safe algorithms' budget: κ, the episode length L it is spread over, and the derived
/// per-state threshold ĉ.
#[derive(Clone, Copy, Debug)]
pub struct Budget {
    pub kappa: f64,
    pub episode_len: usize,
    pub threshold: f64,
}

impl Budget {
    pub fn new(kappa: f64, gamma: f64, episode_len: usize) -> Self {
        Self { kappa, episode_len, threshold: cost_threshold(kappa, gamma, episode_len) }
    }
}

/// The longest episode in the data (the budget's L).
pub fn episode_length(data: &OfflineData) -> usize {
    data.episodes().map(|r| r.len()).max().unwrap_or(1)
}
