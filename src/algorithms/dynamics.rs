//! The learned dynamics ensemble of the model-based algorithms (MOPO, MOReL): MBPO's
//! probabilistic ensemble (Janner et al. 2019, as MOPO's `bnn.py`). E members, each an MLP from
//! (s, a) to a diagonal Gaussian over y = (s' − s, r, c) and a termination logit; targets are
//! standardized with the training split's mean and std, log-variances soft-bounded:
//!   lv = max − softplus(max − raw);  lv = min + softplus(lv − min)
//! Each member steps on its own minibatch of the training split:
//!   L = mean_k [(μ_k − y_k)²·e^{−lv_k} + lv_k] + mean [softplus(z) − d·z]
//! A holdout split (min(fraction·N, max_holdout) transitions) is scored by the MSE of the means
//! every `validate_every` updates; each member keeps its best weights, training stops after
//! `patience` validations in which no member improved by 1 %, and the `elites` members with the
//! lowest holdout MSE make the model.
//!
//! A model step draws one elite per row and samples its Gaussian; it reports MOPO's aleatoric
//! uncertainty max_i ‖σ_i‖ (over the next-state and reward dimensions, in the env's raw units)
//! and MOReL's disagreement max_{i,j} ‖μ_i − μ_j‖ (next-state means, normalized observations).
//!
//! A predicted step terminates where the env's rule says so from the (raw) predicted
//! observation ([`crate::envs::Env::terminates_at`]: the robots' healthy ranges, as MOPO's
//! per-env termination functions); without a rule, where the learned termination head's mean
//! probability over the elites exceeds ½.
//!
//! Chosen: ReLU (MBPO: swish), fixed log-variance bounds (MBPO learns them under a small
//! penalty), no weight decay. Costs are predicted like rewards and clipped at 0 (the safe
//! variants' model).

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::offline::{OfflineData, column_mean_std, host};
use super::replay::{Batch, Replay};
use super::sac::{Sac, SacConfig};
use crate::envs::locomotion::standard_normal;
use crate::nn::{EnsembleAdam, Mlp, QEnsemble, base_device, softplus, tensor2, train_device, values};
use burn::module::Module;
use burn::tensor::Tensor;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    pub ensemble_size: usize,
    pub elites: usize,
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    /// At most this many updates of every member.
    pub max_updates: usize,
    pub validate_every: usize,
    /// Validations without a 1 % improvement of any member before training stops.
    pub patience: usize,
    pub holdout_fraction: f64,
    pub max_holdout: usize,
    pub min_logvar: f64,
    pub max_logvar: f64,
}

impl Default for DynamicsConfig {
    /// MOPO's: 7 members of 4 × 200, 5 elites, Adam 10⁻³, batch 256, holdout min(20 %, 5,000),
    /// stop after 5 epochs without improvement (here validations, one per `validate_every`).
    fn default() -> Self {
        Self {
            ensemble_size: 7,
            elites: 5,
            hidden: vec![200, 200, 200, 200],
            lr: 1e-3,
            batch_size: 256,
            max_updates: 100_000,
            validate_every: 1000,
            patience: 5,
            holdout_fraction: 0.2,
            max_holdout: 5000,
            min_logvar: -10.0,
            max_logvar: 0.5,
        }
    }
}

impl DynamicsConfig {
    pub fn check(&self) -> Result<(), String> {
        if self.elites > self.ensemble_size {
            return Err(format!("model: elites = {} exceeds ensemble_size = {}", self.elites, self.ensemble_size));
        }
        if self.holdout_fraction >= 1.0 {
            return Err(format!("model: holdout_fraction = {} leaves nothing to train on", self.holdout_fraction));
        }
        if self.min_logvar >= self.max_logvar {
            return Err(format!(
                "model: min_logvar = {} must be below max_logvar = {}",
                self.min_logvar, self.max_logvar
            ));
        }
        Ok(())
    }
}

/// The soft-bounded log-variance: max − softplus(max − raw), then min + softplus(· − min).
pub fn bounded_logvar(raw: Tensor<2>, min: f32, max: f32) -> Tensor<2> {
    let upper = softplus(raw.neg() + max).neg() + max;
    softplus(upper - min) + min
}

/// One member's loss on its outputs [B, 2k + 1] (means, raw log-variances, termination logit)
/// against the standardized targets y [B, k] and terminals d [B, 1]: the Gaussian negative
/// log-likelihood without its constant, averaged over rows and dimensions, plus the logistic
/// loss of the termination logit.
pub fn member_loss(out: Tensor<2>, y: Tensor<2>, done: Tensor<2>, k: usize, min: f32, max: f32) -> Tensor<1> {
    let mean = out.clone().narrow(1, 0, k);
    let lv = bounded_logvar(out.clone().narrow(1, k, k), min, max);
    let logit = out.narrow(1, 2 * k, 1);
    let nll = ((mean - y).powi_scalar(2) * lv.clone().neg().exp() + lv).mean();
    nll + (softplus(logit.clone()) - logit * done).mean()
}

/// Whether a raw observation ends the episode (the env's [`crate::envs::Env::terminates_at`]).
pub type TerminationRule = Box<dyn Fn(&[f32]) -> bool + Send>;

/// The fitted ensemble's elites and what a model step needs to undo the standardization.
pub struct DynamicsModel {
    pub elites: Vec<Mlp>,
    pub observation_dim: usize,
    pub action_dim: usize,
    /// Mean and std of the targets (s' − s, r, c), training split.
    target_mean: Vec<f32>,
    target_std: Vec<f32>,
    /// The log-variance bounds (min, max).
    bounds: (f32, f32),
    /// The data's observation normalizer (raw observations for `termination`).
    normalizer: crate::nn::Normalizer,
    /// The env's termination rule; None: the learned head.
    pub termination: Option<TerminationRule>,
    pub holdout_mse: Vec<f64>,
    pub updates: usize,
}

/// One model step of many rows (row-major).
pub struct ModelStep {
    pub next_observations: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    pub terminals: Vec<bool>,
    /// MOPO's max_i ‖σ_i‖ per row.
    pub aleatoric: Vec<f32>,
    /// MOReL's max_{i,j} ‖μ_i − μ_j‖ per row.
    pub disagreement: Vec<f32>,
}

impl DynamicsModel {
    /// Fits the ensemble on `data` (its normalized observations) from `rng`.
    pub fn fit(data: &OfflineData, cfg: &DynamicsConfig, rng: &mut ChaCha8Rng) -> Self {
        let (od, ad, n) = (data.observation_dim, data.action_dim, data.len());
        let (k, width) = (od + 2, od + ad);
        let mut inputs = Vec::with_capacity(n * width);
        let mut targets = Vec::with_capacity(n * k);
        for i in 0..n {
            let (s, s2) = (&data.observations[i * od..(i + 1) * od], &data.next_observations[i * od..(i + 1) * od]);
            inputs.extend_from_slice(s);
            inputs.extend_from_slice(&data.actions[i * ad..(i + 1) * ad]);
            targets.extend(s.iter().zip(s2).map(|(a, b)| b - a));
            targets.extend([data.rewards[i], data.costs[i]]);
        }
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(rng);
        let holdout_len = ((cfg.holdout_fraction * n as f64) as usize).min(cfg.max_holdout).min(n.saturating_sub(1));
        let (holdout, train) = order.split_at(holdout_len);
        let train_targets: Vec<f32> = train.iter().flat_map(|&i| targets[i * k..(i + 1) * k].iter().copied()).collect();
        // A constant target (no cost anywhere) is left unscaled.
        let (target_mean, target_std): (Vec<f32>, Vec<f32>) = column_mean_std(&train_targets, k)
            .into_iter()
            .map(|(m, s)| (m as f32, if s > 1e-6 { s as f32 } else { 1.0 }))
            .unzip();
        let standardized =
            |i: usize| -> Vec<f32> { (0..k).map(|d| (targets[i * k + d] - target_mean[d]) / target_std[d]).collect() };
        let gather = |rows: &[usize], device: &burn::tensor::Device| {
            let x: Vec<f32> = rows.iter().flat_map(|&i| inputs[i * width..(i + 1) * width].iter().copied()).collect();
            let y: Vec<f32> = rows.iter().flat_map(|&i| standardized(i)).collect();
            let d: Vec<f32> = rows.iter().map(|&i| data.terminals[i]).collect();
            (
                tensor2(x, rows.len(), width, device),
                tensor2(y, rows.len(), k, device),
                tensor2(d, rows.len(), 1, device),
            )
        };

        let device = train_device();
        let sizes: Vec<usize> = std::iter::once(width).chain(cfg.hidden.iter().copied()).chain([2 * k + 1]).collect();
        let members = cfg.ensemble_size.max(1);
        let mut ensemble = QEnsemble { nets: (0..members).map(|_| Mlp::new(&sizes, rng, &device)).collect() };
        let mut opt = EnsembleAdam::new();
        let (min, max) = (cfg.min_logvar as f32, cfg.max_logvar as f32);
        let held = (!holdout.is_empty()).then(|| gather(holdout, &base_device()));
        let mut best: Vec<(f64, Option<Mlp>)> = vec![(f64::INFINITY, None); members];
        let (mut stale, mut updates) = (0usize, 0usize);
        for u in 1..=cfg.max_updates.max(1) {
            let batches: Vec<_> = (0..members)
                .map(|_| {
                    let rows: Vec<usize> =
                        (0..cfg.batch_size).map(|_| train[rng.random_range(0..train.len())]).collect();
                    gather(&rows, &device)
                })
                .collect();
            (ensemble, _) = opt.step_each(cfg.lr, ensemble, None, |i, net| {
                let (x, y, d) = &batches[i];
                (member_loss(net.forward(x.clone()), y.clone(), d.clone(), k, min, max), ())
            });
            updates = u;
            let Some((hx, hy, _)) = &held else { continue };
            if u % cfg.validate_every.max(1) != 0 && u != cfg.max_updates {
                continue;
            }
            let mut improved = false;
            for (net, slot) in ensemble.nets.iter().zip(best.iter_mut()) {
                let v = net.valid();
                let mean = v.forward(hx.clone()).narrow(1, 0, k);
                let mse = values((mean - hy.clone()).powi_scalar(2).mean())[0] as f64;
                if !slot.0.is_finite() || (slot.0 - mse) / slot.0 > 0.01 {
                    *slot = (mse, Some(v));
                    improved = true;
                }
            }
            stale = if improved { 0 } else { stale + 1 };
            if stale >= cfg.patience.max(1) {
                break;
            }
        }
        // Without a holdout every member is scored 0 and kept as trained.
        let mut scored: Vec<(f64, Mlp)> = ensemble
            .nets
            .iter()
            .zip(best)
            .map(|(net, (mse, snapshot))| match snapshot {
                Some(s) => (mse, s),
                None => (0.0, net.valid()),
            })
            .collect();
        scored.sort_by(|a, b| a.0.total_cmp(&b.0));
        scored.truncate(cfg.elites.clamp(1, members));
        Self {
            holdout_mse: scored.iter().map(|s| s.0).collect(),
            elites: scored.into_iter().map(|s| s.1).collect(),
            observation_dim: od,
            action_dim: ad,
            target_mean,
            target_std,
            bounds: (min, max),
            normalizer: data.normalizer.clone(),
            termination: None,
            updates,
        }
    }

    /// One step from `rows` (normalized) observations under `actions`, sampled from `rng`.
    pub fn step(&self, observations: &[f32], actions: &[f32], rng: &mut ChaCha8Rng) -> ModelStep {
        let (od, ad) = (self.observation_dim, self.action_dim);
        let (k, rows) = (od + 2, observations.len() / od);
        let mut x = Vec::with_capacity(rows * (od + ad));
        for r in 0..rows {
            x.extend_from_slice(&observations[r * od..(r + 1) * od]);
            x.extend_from_slice(&actions[r * ad..(r + 1) * ad]);
        }
        let x = tensor2(x, rows, od + ad, &base_device());
        // Per elite: de-standardized means, stds and termination probabilities, row-major.
        let outputs: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = self
            .elites
            .iter()
            .map(|net| {
                let out = net.forward(x.clone());
                let mean = values(out.clone().narrow(1, 0, k));
                let lv = values(bounded_logvar(out.clone().narrow(1, k, k), self.bounds.0, self.bounds.1));
                let p = host(burn::tensor::activation::sigmoid(out.narrow(1, 2 * k, 1)));
                let (mu, sd): (Vec<f32>, Vec<f32>) = mean
                    .iter()
                    .zip(&lv)
                    .enumerate()
                    .map(|(j, (m, l))| {
                        let d = j % k;
                        (m * self.target_std[d] + self.target_mean[d], (0.5 * l).exp() * self.target_std[d])
                    })
                    .unzip();
                (mu, sd, p)
            })
            .collect();
        let mut s = ModelStep {
            next_observations: Vec::with_capacity(rows * od),
            rewards: Vec::with_capacity(rows),
            costs: Vec::with_capacity(rows),
            terminals: Vec::with_capacity(rows),
            aleatoric: Vec::with_capacity(rows),
            disagreement: Vec::with_capacity(rows),
        };
        let e = self.elites.len();
        // Raw units per normalized observation unit.
        let observation_scale: Vec<f32> = self.normalizer.scales().into_iter().map(|s| s as f32).collect();
        for r in 0..rows {
            let (mu, sd, _) = &outputs[rng.random_range(0..e)];
            let y: Vec<f32> = (0..k).map(|d| mu[r * k + d] + sd[r * k + d] * standard_normal(rng) as f32).collect();
            s.next_observations.extend((0..od).map(|d| observations[r * od + d] + y[d]));
            s.rewards.push(y[od]);
            s.costs.push(y[od + 1].max(0.0));
            let next = &s.next_observations[r * od..(r + 1) * od];
            s.terminals.push(match &self.termination {
                Some(rule) => rule(&self.normalizer.invert(next)),
                None => outputs.iter().map(|o| o.2[r]).sum::<f32>() / e as f32 > 0.5,
            });
            let norm = |sd: &[f32]| {
                let obs: f32 = (0..od).map(|d| (sd[r * k + d] * observation_scale[d]).powi(2)).sum();
                (obs + sd[r * k + od].powi(2)).sqrt()
            };
            s.aleatoric.push(outputs.iter().map(|o| norm(&o.1)).fold(0.0, f32::max));
            let mut gap = 0.0f32;
            for i in 0..e {
                for j in i + 1..e {
                    let d2: f32 = (0..od).map(|d| (outputs[i].0[r * k + d] - outputs[j].0[r * k + d]).powi(2)).sum();
                    gap = gap.max(d2.sqrt());
                }
            }
            s.disagreement.push(gap);
        }
        s
    }
}

/// What a model-based learner stores for a predicted step: its reward, its cost and whether the
/// rollout ends there (MOPO's penalty, MOReL's halt, MOReL-Lag's cost of the unknown).
pub type Shape<'a> = &'a dyn Fn(&ModelStep, usize) -> (f32, f32, bool);

/// What a rollout pushed: transitions, the mean aleatoric uncertainty and disagreement over
/// them, and how many `shape` ended (MOReL's halts).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RolloutStats {
    pub transitions: usize,
    pub aleatoric: f64,
    pub disagreement: f64,
    pub halted: usize,
}

/// Rolls `starts` (row-major normalized observations) `horizon` steps through `model`, acting
/// with `act` (rows → actions), each row stopping where a step ends it (a predicted terminal,
/// or `shape`'s); pushes every step into `buffer`.
pub fn rollout(
    model: &DynamicsModel,
    mut starts: Vec<f32>,
    horizon: usize,
    act: &mut dyn FnMut(&[f32]) -> Vec<f32>,
    shape: Shape,
    buffer: &mut Replay,
    rng: &mut ChaCha8Rng,
) -> RolloutStats {
    let (od, ad) = (model.observation_dim, model.action_dim);
    let (mut pushed, mut aleatoric, mut disagreement, mut halted) = (0usize, 0.0f64, 0.0f64, 0usize);
    for _ in 0..horizon {
        if starts.is_empty() {
            break;
        }
        let actions = act(&starts);
        let step = model.step(&starts, &actions, rng);
        let mut alive = Vec::with_capacity(starts.len());
        for r in 0..starts.len() / od {
            let (reward, cost, halt) = shape(&step, r);
            halted += halt as usize;
            let end = halt || step.terminals[r];
            let next = &step.next_observations[r * od..(r + 1) * od];
            buffer.push(&starts[r * od..(r + 1) * od], &actions[r * ad..(r + 1) * ad], reward, cost, next, end);
            (aleatoric, disagreement) =
                (aleatoric + step.aleatoric[r] as f64, disagreement + step.disagreement[r] as f64);
            pushed += 1;
            if !end {
                alive.extend_from_slice(next);
            }
        }
        starts = alive;
    }
    let n = pushed.max(1) as f64;
    RolloutStats { transitions: pushed, aleatoric: aleatoric / n, disagreement: disagreement / n, halted }
}

/// How a model-based learner rolls its model out: `starts` dataset states every `every`
/// updates, `length` steps each, the buffer keeping the last `retain` rollouts' transitions,
/// and SAC's batches `real_ratio` from the dataset.
#[derive(Clone, Copy, Debug)]
pub struct RolloutPlan {
    pub length: usize,
    pub starts: usize,
    pub every: u64,
    pub retain: usize,
    pub real_ratio: f64,
}

/// SAC on dataset transitions mixed with rollouts of a learned model (MBPO's loop, offline):
/// MOPO and MOReL differ only in the `shape` they store predicted steps with.
pub struct ModelBasedSac {
    pub model: DynamicsModel,
    pub sac: Sac,
    pub plan: RolloutPlan,
    buffer: Replay,
    rng: ChaCha8Rng,
    updates: u64,
    pub last_rollout: RolloutStats,
}

impl ModelBasedSac {
    /// Fits the model on `data` (generator: `seed`, stream 1), then sets up SAC (`seed`).
    pub fn new(
        data: &OfflineData,
        model: &DynamicsConfig,
        sac: SacConfig,
        plan: RolloutPlan,
        seed: u64,
        termination: Option<TerminationRule>,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1);
        let mut fitted = DynamicsModel::fit(data, model, &mut rng);
        fitted.termination = termination;
        let capacity = plan.starts * plan.length * plan.retain;
        Self {
            sac: Sac::new(data.observation_dim, data.action_dim, sac, seed),
            buffer: Replay::new(data.observation_dim, data.action_dim, capacity),
            model: fitted,
            plan,
            rng,
            updates: 0,
            last_rollout: RolloutStats::default(),
        }
    }

    /// One SAC update on a mixed batch, after refilling the model buffer when it is due;
    /// returns SAC's metrics and the model's.
    pub fn update(&mut self, data: &OfflineData, shape: Shape) -> Vec<(&'static str, f64)> {
        if self.updates.is_multiple_of(self.plan.every.max(1)) {
            let starts = start_states(data, self.plan.starts, &mut self.rng);
            let od = data.observation_dim;
            let sac = &mut self.sac;
            let mut act = |obs: &[f32]| sac.act(obs, obs.len() / od, false);
            self.last_rollout =
                rollout(&self.model, starts, self.plan.length, &mut act, shape, &mut self.buffer, &mut self.rng);
        }
        self.updates += 1;
        let b = mixed_batch(data, &self.buffer, self.sac.cfg.batch_size, self.plan.real_ratio, &mut self.rng);
        let s = self.sac.update(&b);
        let holdout = self.model.holdout_mse.iter().sum::<f64>() / self.model.holdout_mse.len().max(1) as f64;
        let mut metrics = vec![
            ("critic_loss", s.critic_loss),
            ("actor_loss", s.actor_loss),
            ("alpha", s.alpha),
            ("model_holdout_mse", holdout),
            ("model_updates", self.model.updates as f64),
            ("model_transitions", self.buffer.len() as f64),
        ];
        if self.sac.lagrange.is_some() {
            metrics.insert(1, ("cost_critic_loss", s.cost_critic_loss));
        }
        metrics
    }

    /// The acting network (the tanh-Gaussian SAC actor).
    pub fn actor(&self) -> crate::nn::Actor {
        crate::nn::Actor::Gaussian(self.sac.actor.valid())
    }
}

/// SAC's knobs as the model-based configs name them (the rest are SAC's online-only settings).
pub fn sac_config(
    hidden: &[usize],
    (actor_lr, critic_lr, alpha_lr): (f64, f64, f64),
    gamma: f64,
    tau: f64,
    batch_size: usize,
) -> SacConfig {
    SacConfig { hidden: hidden.to_vec(), actor_lr, critic_lr, alpha_lr, gamma, tau, batch_size, ..SacConfig::default() }
}

/// `count` observations of `data` drawn uniformly (rollout starts), row-major.
pub fn start_states(data: &OfflineData, count: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    OfflineData::gather(&data.observations, data.observation_dim, &data.sample(rng, count))
}

/// A minibatch of `n` rows, `real_ratio` of them from the dataset and the rest from the model's
/// rollouts (MBPO's mixture), as SAC's replay batch.
pub fn mixed_batch(
    data: &OfflineData,
    model_buffer: &Replay,
    n: usize,
    real_ratio: f64,
    rng: &mut ChaCha8Rng,
) -> Batch {
    let (od, ad) = (data.observation_dim, data.action_dim);
    let real = if model_buffer.is_empty() { n } else { ((real_ratio * n as f64).round() as usize).min(n) };
    let mut b = model_buffer.sample(rng, n - real);
    let idx = data.sample(rng, real);
    b.n = n;
    b.obs.extend(OfflineData::gather(&data.observations, od, &idx));
    b.next_obs.extend(OfflineData::gather(&data.next_observations, od, &idx));
    b.act.extend(OfflineData::gather(&data.actions, ad, &idx));
    for &i in &idx {
        b.rew.push(data.rewards[i]);
        b.cost.push(data.costs[i]);
        b.terminal.push(data.terminals[i]);
    }
    b
}
