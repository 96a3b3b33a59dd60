//! Neural networks over burn (flex CPU backend by default; `--features cuda` or `wgpu` for a
//! GPU): dense layers and MLPs with seeded host-side initialization, Q-ensembles, a
//! tanh-squashed Gaussian actor, Polyak averaging, global-norm gradient clipping, observation
//! normalization, and safetensors checkpoints with a JSON header.
//!
//! Acting and targets run on a validation copy (`Module::valid`) on the plain device: burn's
//! autodiff forwards without a backward pass are ≈5× slower.

pub mod checkpoint;

use burn::module::{Module, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData, activation};
use rand::Rng;

/// The training device: flex (CPU) with autodiff unless a GPU feature is chosen.
pub fn train_device() -> Device {
    base_device().autodiff()
}

/// The plain device for acting and targets.
pub fn base_device() -> Device {
    #[cfg(feature = "cuda")]
    {
        return Device::cuda(0);
    }
    #[allow(unreachable_code)]
    Device::flex()
}

/// Uploads a row-major batch.
pub fn tensor2(data: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(data, [rows, cols]), device)
}

/// Downloads a tensor's values.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

/// A dense layer y = x·W + b, initialized as PyTorch's `nn.Linear` (U(−1/√in, 1/√in)) from
/// the caller's seeded generator, so initialization is reproducible on any backend.
#[derive(Module, Debug)]
pub struct Dense {
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl Dense {
    pub fn new(input: usize, output: usize, rng: &mut impl Rng, device: &Device) -> Self {
        let k = 1.0 / (input as f32).sqrt();
        let w: Vec<f32> = (0..input * output).map(|_| rng.random_range(-k..k)).collect();
        let b: Vec<f32> = (0..output).map(|_| rng.random_range(-k..k)).collect();
        Self {
            weight: Param::from_tensor(tensor2(w, input, output, device)),
            bias: Param::from_tensor(Tensor::from_data(TensorData::new(b, [output]), device)),
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight.val()) + self.bias.val().unsqueeze::<2>()
    }

    fn param_ids(&self) -> [ParamId; 2] {
        [self.weight.id, self.bias.id]
    }

    fn blend(self, other: &Dense, tau: f32) -> Dense {
        let (w, b) = (other.weight.val(), other.bias.val());
        Dense {
            weight: self.weight.map(|t| {
                let d = t.device();
                t * (1.0 - tau) + w.to_device(&d) * tau
            }),
            bias: self.bias.map(|t| {
                let d = t.device();
                t * (1.0 - tau) + b.to_device(&d) * tau
            }),
        }
    }
}

/// A multilayer perceptron with ReLU between layers and a linear output.
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

impl Mlp {
    /// `sizes` = [input, hidden…, output].
    pub fn new(sizes: &[usize], rng: &mut impl Rng, device: &Device) -> Self {
        Self { layers: sizes.windows(2).map(|w| Dense::new(w[0], w[1], rng, device)).collect() }
    }

    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(x);
            if i < last {
                x = activation::relu(x);
            }
        }
        x
    }

    pub fn param_ids(&self) -> Vec<ParamId> {
        self.layers.iter().flat_map(|l| l.param_ids()).collect()
    }

    /// Multiplies the output layer's weights by `k` (CQL's small last-layer init keeps initial
    /// Q-values and actions near zero) and zeroes its bias.
    pub fn scale_last(mut self, k: f32) -> Mlp {
        if let Some(last) = self.layers.pop() {
            // Fresh leaf parameters: a mapped parameter would carry the scaling op on the tape.
            let w = last.weight.val();
            let device = w.device();
            let weight = Param::from_tensor(Tensor::from_data((w * k).into_data(), &device));
            let bias = Param::from_tensor(Tensor::zeros(last.bias.val().dims(), &device));
            self.layers.push(Dense { weight, bias });
        }
        self
    }

    /// Polyak averaging: θ ← (1 − τ)·θ + τ·θ_online.
    pub fn soft_update(self, online: &Mlp, tau: f32) -> Mlp {
        Mlp { layers: self.layers.into_iter().zip(&online.layers).map(|(t, o)| t.blend(o, tau)).collect() }
    }
}

/// An ensemble of Q-networks Q(s, a) (twin critics: 2).
#[derive(Module, Debug)]
pub struct QEnsemble {
    pub nets: Vec<Mlp>,
}

impl QEnsemble {
    pub fn new(n: usize, obs: usize, act: usize, hidden: &[usize], rng: &mut impl Rng, device: &Device) -> Self {
        let sizes: Vec<usize> = std::iter::once(obs + act).chain(hidden.iter().copied()).chain([1]).collect();
        Self { nets: (0..n).map(|_| Mlp::new(&sizes, rng, device)).collect() }
    }

    /// One [batch, 1] tensor per member.
    pub fn forward(&self, obs: Tensor<2>, act: Tensor<2>) -> Vec<Tensor<2>> {
        let x = Tensor::cat(vec![obs, act], 1);
        self.nets.iter().map(|n| n.forward(x.clone())).collect()
    }

    /// The elementwise minimum over members.
    pub fn min(&self, obs: Tensor<2>, act: Tensor<2>) -> Tensor<2> {
        min_of(self.forward(obs, act))
    }

    /// The elementwise maximum over members (a pessimistic estimate of a cost).
    pub fn max(&self, obs: Tensor<2>, act: Tensor<2>) -> Tensor<2> {
        max_of(self.forward(obs, act))
    }

    /// Cost critics read as one estimate: the larger member (pessimistic) or the smaller.
    pub fn cost_estimate(&self, pessimistic: bool, obs: Tensor<2>, act: Tensor<2>) -> Tensor<2> {
        cost_of(pessimistic, self.forward(obs, act))
    }

    /// State-value members (built with `act = 0`): one [batch, 1] tensor each.
    pub fn forward_state(&self, obs: Tensor<2>) -> Vec<Tensor<2>> {
        self.nets.iter().map(|n| n.forward(obs.clone())).collect()
    }

    /// The elementwise minimum of the state-value members.
    pub fn min_state(&self, obs: Tensor<2>) -> Tensor<2> {
        min_of(self.forward_state(obs))
    }

    /// OSRL's double ensemble read as two lists (first half, second half): the minimum within
    /// each list.
    pub fn double_min(&self, obs: Tensor<2>, act: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let mut qs = self.forward(obs, act);
        let second = qs.split_off(qs.len() / 2);
        (min_of(qs), min_of(second))
    }

    pub fn param_ids(&self) -> Vec<ParamId> {
        self.nets.iter().flat_map(|n| n.param_ids()).collect()
    }

    pub fn soft_update(self, online: &QEnsemble, tau: f32) -> QEnsemble {
        QEnsemble { nets: self.nets.into_iter().zip(&online.nets).map(|(t, o)| t.soft_update(o, tau)).collect() }
    }
}

/// The elementwise minimum of same-shaped tensors.
pub fn min_of(ts: Vec<Tensor<2>>) -> Tensor<2> {
    let mut it = ts.into_iter();
    let first = it.next().expect("at least one tensor");
    it.fold(first, |m, q| m.min_pair(q))
}

/// The elementwise maximum of same-shaped tensors.
pub fn max_of(ts: Vec<Tensor<2>>) -> Tensor<2> {
    let mut it = ts.into_iter();
    let first = it.next().expect("at least one tensor");
    it.fold(first, |m, q| m.max_pair(q))
}

/// Cost members read as one estimate: the larger (pessimistic) or the smaller.
pub fn cost_of(pessimistic: bool, members: Vec<Tensor<2>>) -> Tensor<2> {
    if pessimistic { max_of(members) } else { min_of(members) }
}

/// A conditional VAE over actions (BCQ, CPQ): the encoder maps (s, a) to a Gaussian over a
/// latent of 2·dim(A) (log σ clamped to [−4, 15]); the decoder maps (s, z) to tanh(·).
#[derive(Module, Debug)]
pub struct Vae {
    pub encoder: Mlp,
    pub decoder: Mlp,
    pub latent_dim: usize,
}

impl Vae {
    pub fn new(obs: usize, act: usize, hidden: &[usize], rng: &mut impl Rng, device: &Device) -> Self {
        let latent = 2 * act;
        let enc: Vec<usize> = std::iter::once(obs + act).chain(hidden.iter().copied()).chain([2 * latent]).collect();
        let dec: Vec<usize> = std::iter::once(obs + latent).chain(hidden.iter().copied()).chain([act]).collect();
        Self { encoder: Mlp::new(&enc, rng, device), decoder: Mlp::new(&dec, rng, device), latent_dim: latent }
    }

    pub fn encode(&self, obs: Tensor<2>, act: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.encoder.forward(Tensor::cat(vec![obs, act], 1));
        let l = self.latent_dim;
        (out.clone().narrow(1, 0, l), out.narrow(1, l, l).clamp(-4.0, 15.0))
    }

    pub fn decode(&self, obs: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        self.decoder.forward(Tensor::cat(vec![obs, z], 1)).tanh()
    }

    /// KL(q(z|s, a) ‖ N(0, I)) per row, summed over latent dimensions: [B, 1].
    pub fn kl(mean: Tensor<2>, log_std: Tensor<2>) -> Tensor<2> {
        ((log_std.clone() * 2.0).exp() + mean.powi_scalar(2) - 1.0 - log_std * 2.0).sum_dim(1) * 0.5
    }

    /// Reconstruction MSE + β·KL (the KL averaged over batch and latent dimensions, as OSRL);
    /// `noise` is ε ~ N(0, I) of shape [B, latent].
    pub fn loss(&self, obs: Tensor<2>, act: Tensor<2>, noise: Tensor<2>, beta: f32) -> Tensor<1> {
        let (mean, log_std) = self.encode(obs.clone(), act.clone());
        let z = mean.clone() + log_std.clone().exp() * noise;
        let recon = self.decode(obs, z);
        let kl = Self::kl(mean, log_std).mean() / self.latent_dim as f32;
        (recon - act).powi_scalar(2).mean() + kl * beta
    }
}

pub const LOG_STD_MIN: f32 = -5.0;
pub const LOG_STD_MAX: f32 = 2.0;

/// A tanh-squashed Gaussian policy: the MLP outputs mean and log-std per action dimension.
#[derive(Module, Debug)]
pub struct TanhGaussianActor {
    pub net: Mlp,
    pub action_dim: usize,
}

/// Numerically stable softplus: max(x, 0) + log(1 + e^−|x|).
pub fn softplus<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    activation::relu(x.clone()) + x.abs().neg().exp().log1p()
}

impl TanhGaussianActor {
    pub fn new(obs: usize, act: usize, hidden: &[usize], rng: &mut impl Rng, device: &Device) -> Self {
        let sizes: Vec<usize> = std::iter::once(obs).chain(hidden.iter().copied()).chain([2 * act]).collect();
        Self { net: Mlp::new(&sizes, rng, device), action_dim: act }
    }

    /// Mean and log-std (clamped to [−5, 2]).
    pub fn mean_log_std(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let out = self.net.forward(obs);
        let a = self.action_dim;
        let mean = out.clone().narrow(1, 0, a);
        let log_std = out.narrow(1, a, a).clamp(LOG_STD_MIN, LOG_STD_MAX);
        (mean, log_std)
    }

    /// Reparameterized sample a = tanh(μ + σ·ε) with its log-density (tanh correction
    /// 2·(log 2 − u − softplus(−2u)) per dimension). `noise` is ε ~ N(0, 1), drawn by the caller.
    pub fn sample(&self, obs: Tensor<2>, noise: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let (mean, log_std) = self.mean_log_std(obs);
        let u = mean + log_std.clone().exp() * noise.clone();
        let gaussian = (noise.powi_scalar(2) * -0.5 - log_std - 0.5 * (2.0 * std::f32::consts::PI).ln()).sum_dim(1);
        let correction = ((u.clone() * -1.0 + std::f32::consts::LN_2) - softplus(u.clone() * -2.0)).sum_dim(1) * 2.0;
        (u.tanh(), gaussian - correction)
    }

    /// The deterministic action tanh(μ).
    pub fn mean_action(&self, obs: Tensor<2>) -> Tensor<2> {
        self.mean_log_std(obs).0.tanh()
    }

    /// log π(a|s) of given actions (dataset actions, for weighted behaviour cloning): the
    /// pre-squash value u = atanh(a), with a clipped into (−1, 1), under N(μ, σ), with the same
    /// tanh correction as [`Self::sample`].
    pub fn log_prob(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        let (mean, log_std) = self.mean_log_std(obs);
        squashed_log_prob(mean, log_std, action)
    }

    pub fn param_ids(&self) -> Vec<ParamId> {
        self.net.param_ids()
    }

    pub fn soft_update(self, online: &TanhGaussianActor, tau: f32) -> TanhGaussianActor {
        TanhGaussianActor { net: self.net.soft_update(&online.net, tau), action_dim: self.action_dim }
    }

    pub fn scale_last(self, k: f32) -> TanhGaussianActor {
        TanhGaussianActor { net: self.net.scale_last(k), action_dim: self.action_dim }
    }
}

/// log-density of actions under tanh(N(mean, e^log_std)), per row (see
/// [`TanhGaussianActor::log_prob`]).
pub fn squashed_log_prob(mean: Tensor<2>, log_std: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
    let a = action.clamp(-0.999_999, 0.999_999);
    let u = ((a.clone() + 1.0) / (a.neg() + 1.0)).log() * 0.5;
    let z = (u.clone() - mean) / log_std.clone().exp();
    let gaussian = (z.powi_scalar(2) * -0.5 - log_std - 0.5 * (2.0 * std::f32::consts::PI).ln()).sum_dim(1);
    let correction = ((u.clone() * -1.0 + std::f32::consts::LN_2) - softplus(u * -2.0)).sum_dim(1) * 2.0;
    gaussian - correction
}

/// CAPS's acting networks (Chemingui et al. 2025): K policy heads on one trunk (a tanh-Gaussian
/// actor with K·act means and log-stds, head k the k-th block), reward critics and cost critics.
/// [`Self::select`] switches between the heads at every state: of the heads' mean actions, those
/// whose pessimistic cost value (the larger cost critic) is within the state's cost threshold,
/// the one with the highest reward value (the smaller reward critic); where none is, the one
/// with the lowest cost value.
#[derive(Module, Debug)]
pub struct SwitchActor {
    pub heads: TanhGaussianActor,
    pub reward_q: QEnsemble,
    pub cost_q: QEnsemble,
    pub n_heads: usize,
    pub action_dim: usize,
}

impl SwitchActor {
    pub fn new(
        obs: usize,
        act: usize,
        n_heads: usize,
        hidden: &[usize],
        critic_hidden: &[usize],
        rng: &mut impl Rng,
        device: &Device,
    ) -> Self {
        Self {
            heads: TanhGaussianActor::new(obs, n_heads * act, hidden, rng, device),
            reward_q: QEnsemble::new(2, obs, act, critic_hidden, rng, device),
            cost_q: QEnsemble::new(2, obs, act, critic_hidden, rng, device),
            n_heads,
            action_dim: act,
        }
    }

    /// Head k's mean and log-std, [rows, act] each.
    pub fn head(&self, obs: Tensor<2>, k: usize) -> (Tensor<2>, Tensor<2>) {
        let (mean, log_std) = self.heads.mean_log_std(obs);
        let ad = self.action_dim;
        (mean.narrow(1, k * ad, ad), log_std.narrow(1, k * ad, ad))
    }

    /// Per row of normalized observations and its cost threshold, the switched action.
    pub fn select(&self, obs: Tensor<2>, thresholds: &[f32]) -> Tensor<2> {
        let [rows, _] = obs.dims();
        let (ad, device) = (self.action_dim, obs.device());
        let (means, _) = self.heads.mean_log_std(obs.clone());
        let means = means.tanh();
        let (mut actions, mut qr, mut qc) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..self.n_heads {
            let a = means.clone().narrow(1, k * ad, ad);
            qr.push(values(self.reward_q.min(obs.clone(), a.clone())));
            qc.push(values(self.cost_q.max(obs.clone(), a.clone())));
            actions.push(values(a));
        }
        let mut out = Vec::with_capacity(rows * ad);
        for r in 0..rows {
            let feasible = (0..self.n_heads).filter(|&k| qc[k][r] <= thresholds[r]);
            let best = feasible.fold(None, |b: Option<usize>, k| match b {
                Some(b) if qr[b][r] >= qr[k][r] => Some(b),
                _ => Some(k),
            });
            let k = best.unwrap_or_else(|| (0..self.n_heads).fold(0, |b, k| if qc[k][r] < qc[b][r] { k } else { b }));
            out.extend_from_slice(&actions[k][r * ad..(r + 1) * ad]);
        }
        tensor2(out, rows, ad, &device)
    }
}

/// BCQ's acting networks: a conditional-VAE decoder proposes an action from the state and a
/// latent z, and a perturbation network nudges it by at most φ per dimension:
///   a = clip(ã + φ·tanh(ξ(s, ã)), −1, 1),  ã = tanh(Dec(s, z)).
#[derive(Module, Debug)]
pub struct BcqActor {
    pub decoder: Mlp,
    pub perturbation: Mlp,
    pub action_dim: usize,
    pub latent_dim: usize,
}

impl BcqActor {
    pub fn new(
        obs: usize,
        act: usize,
        vae_hidden: &[usize],
        hidden: &[usize],
        rng: &mut impl Rng,
        device: &Device,
    ) -> Self {
        let latent = 2 * act;
        let dec: Vec<usize> = std::iter::once(obs + latent).chain(vae_hidden.iter().copied()).chain([act]).collect();
        let per: Vec<usize> = std::iter::once(obs + act).chain(hidden.iter().copied()).chain([act]).collect();
        Self {
            decoder: Mlp::new(&dec, rng, device),
            perturbation: Mlp::new(&per, rng, device),
            action_dim: act,
            latent_dim: latent,
        }
    }

    pub fn decode(&self, obs: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        self.decoder.forward(Tensor::cat(vec![obs, z], 1)).tanh()
    }

    pub fn perturb(&self, obs: Tensor<2>, action: Tensor<2>, phi: f32) -> Tensor<2> {
        let delta = self.perturbation.forward(Tensor::cat(vec![obs, action.clone()], 1)).tanh() * phi;
        (action + delta).clamp(-1.0, 1.0)
    }

    /// The deterministic action: the decoder at z = 0 (the prior's mode), then perturbed.
    pub fn mean_action(&self, obs: Tensor<2>, phi: f32) -> Tensor<2> {
        let [rows, _] = obs.dims();
        let z = Tensor::zeros([rows, self.latent_dim], &obs.device());
        let a = self.decode(obs.clone(), z);
        self.perturb(obs, a, phi)
    }
}

/// BCQ's action selection (Fujimoto et al.): N candidates per state, the decoder at N fixed
/// latent draws each perturbed, and the one with the highest Q_1 taken. The draws are the same
/// at every state (N(0, I) clipped to ±0.5, ChaCha8 seed 0), so acting is deterministic.
#[derive(Module, Debug)]
pub struct BcqSelectActor {
    pub bcq: BcqActor,
    pub critic: Mlp,
    pub candidates: usize,
}

impl BcqSelectActor {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        obs: usize,
        act: usize,
        vae_hidden: &[usize],
        hidden: &[usize],
        critic_hidden: &[usize],
        candidates: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Self {
        let bcq = BcqActor::new(obs, act, vae_hidden, hidden, rng, device);
        let sizes: Vec<usize> = std::iter::once(obs + act).chain(critic_hidden.iter().copied()).chain([1]).collect();
        Self { bcq, critic: Mlp::new(&sizes, rng, device), candidates }
    }

    /// The N fixed latent draws, [N, latent].
    pub fn latents(&self) -> Vec<f32> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        (0..self.candidates * self.bcq.latent_dim)
            .map(|_| (crate::envs::locomotion::standard_normal(&mut rng) as f32).clamp(-0.5, 0.5))
            .collect()
    }

    /// The perturbed candidates of every state ([rows·N, act], state-major) and their Q_1 values.
    pub fn candidates(&self, obs: Tensor<2>, phi: f32) -> (Vec<f32>, Vec<f32>) {
        let [rows, od] = obs.dims();
        let (n, latent, device) = (self.candidates, self.bcq.latent_dim, obs.device());
        let obs_rep = obs.unsqueeze_dim::<3>(1).repeat_dim(1, n).reshape([rows * n, od]);
        let z = self.latents().repeat(rows);
        let a = self.bcq.decode(obs_rep.clone(), tensor2(z, rows * n, latent, &device));
        let a = self.bcq.perturb(obs_rep.clone(), a, phi);
        let q = self.critic.forward(Tensor::cat(vec![obs_rep, a.clone()], 1));
        (values(a), values(q))
    }

    /// Each state's candidate with the highest Q_1 (the first of ties).
    pub fn select(&self, obs: Tensor<2>, phi: f32) -> Tensor<2> {
        let [rows, _] = obs.dims();
        let (n, ad, device) = (self.candidates, self.bcq.action_dim, obs.device());
        let (actions, q) = self.candidates(obs, phi);
        let mut out = Vec::with_capacity(rows * ad);
        for (r, qs) in q.chunks(n).enumerate() {
            let best = (0..n).fold(0, |b, k| if qs[k] > qs[b] { k } else { b });
            out.extend_from_slice(&actions[(r * n + best) * ad..(r * n + best + 1) * ad]);
        }
        tensor2(out, rows, ad, &device)
    }
}

/// A policy network as stored in a checkpoint.
#[derive(Debug, Clone)]
pub enum Actor {
    Gaussian(TanhGaussianActor),
    Bcq {
        net: BcqActor,
        phi: f32,
    },
    /// BCQ acting by argmax of Q_1 over candidates.
    BcqSelect {
        net: BcqSelectActor,
        phi: f32,
    },
    /// CAPS switching between its heads. Its input is the raw observation and a cost threshold
    /// (the `cost-threshold` wrapper's), so it normalizes the observation part itself.
    Switch {
        net: SwitchActor,
        normalizer: Normalizer,
    },
}

impl Actor {
    /// A switch's action for rows of [raw observation, cost threshold].
    fn switch(net: &SwitchActor, normalizer: &Normalizer, input: Tensor<2>) -> Tensor<2> {
        let [rows, width] = input.dims();
        let device = input.device();
        let raw = values(input);
        let od = width - 1;
        let (mut obs, mut thresholds) = (Vec::with_capacity(rows * od), Vec::with_capacity(rows));
        for row in raw.chunks(width) {
            normalizer.apply(&row[..od], &mut obs);
            thresholds.push(row[od]);
        }
        net.select(tensor2(obs, rows, od, &device), &thresholds)
    }
}

impl Actor {
    pub fn mean_action(&self, obs: Tensor<2>) -> Tensor<2> {
        match self {
            Actor::Gaussian(a) => a.mean_action(obs),
            Actor::Bcq { net, phi } => net.mean_action(obs, *phi),
            Actor::BcqSelect { net, phi } => net.select(obs, *phi),
            Actor::Switch { net, normalizer } => Self::switch(net, normalizer, obs),
        }
    }

    /// A stochastic action (BCQ acts deterministically: its randomness is the VAE's latent).
    pub fn sample(&self, obs: Tensor<2>, noise: Tensor<2>) -> Tensor<2> {
        self.sample_with_log_prob(obs, noise).0
    }

    /// [`Self::sample`] with the sample's log-density per row, where the actor has one (a
    /// tanh-Gaussian; BCQ's actions have none).
    pub fn sample_with_log_prob(&self, obs: Tensor<2>, noise: Tensor<2>) -> (Tensor<2>, Option<Tensor<2>>) {
        match self {
            Actor::Gaussian(a) => {
                let (action, log_prob) = a.sample(obs, noise);
                (action, Some(log_prob))
            }
            Actor::Bcq { net, phi } => (net.mean_action(obs, *phi), None),
            Actor::BcqSelect { net, phi } => (net.select(obs, *phi), None),
            Actor::Switch { net, normalizer } => (Self::switch(net, normalizer, obs), None),
        }
    }

    /// log π(a|s) of given actions per row, where the actor has a density (a tanh-Gaussian).
    pub fn log_prob(&self, obs: Tensor<2>, action: Tensor<2>) -> Option<Tensor<2>> {
        match self {
            Actor::Gaussian(a) => Some(a.log_prob(obs, action)),
            Actor::Bcq { .. } | Actor::BcqSelect { .. } | Actor::Switch { .. } => None,
        }
    }
}

impl From<TanhGaussianActor> for Actor {
    fn from(a: TanhGaussianActor) -> Self {
        Actor::Gaussian(a)
    }
}

/// Rescales the gradients of `module`'s parameters so their global L2 norm is at most
/// `max_norm` (PyTorch's `clip_grad_norm_`; burn's own clipping is per tensor). Returns the norm
/// before clipping. Parameters are visited with their rank, so weights and biases both count.
pub fn clip_global_norm<M: Module>(grads: &mut GradientsParams, module: &M, max_norm: f32) -> f32 {
    let norm = squared_grad_norm(grads, module).sqrt();
    if let Some(k) = clip_scale(norm, max_norm) {
        scale_grads(grads, module, k);
    }
    norm
}

/// The factor that brings a gradient of global norm `norm` down to `max_norm`, if it is above.
fn clip_scale(norm: f32, max_norm: f32) -> Option<f32> {
    (norm > max_norm && norm.is_finite()).then(|| max_norm / (norm + 1e-6))
}

/// Σ‖g‖² over `module`'s parameters that have a gradient in `grads`.
fn squared_grad_norm<M: Module>(grads: &GradientsParams, module: &M) -> f32 {
    struct SquaredNorm<'a> {
        grads: &'a GradientsParams,
        total: f32,
    }
    impl burn::module::ModuleVisitor for SquaredNorm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.total += values(g.powi_scalar(2).sum())[0];
            }
        }
    }
    let mut norm = SquaredNorm { grads, total: 0.0 };
    module.visit(&mut norm);
    norm.total
}

/// Multiplies the gradients of `module`'s parameters by `scale`.
fn scale_grads<M: Module>(grads: &mut GradientsParams, module: &M, scale: f32) {
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        scale: f32,
    }
    impl burn::module::ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g * self.scale);
            }
        }
    }
    module.visit(&mut Scale { grads, scale });
}

/// Gradients of one network's loss over a batch split into `blocks` row blocks, each block's
/// forward and backward on its own rayon task. Each block runs on a fresh leaf copy of the
/// network (`fork`: same parameter ids, a graph of its own), so the backward passes do not
/// share a graph; `loss(copy, start, len)` must return the block's share of the batch loss
/// (e.g. Σ over its rows / the whole batch size), so the summed gradients are the whole
/// batch's, and whatever the caller wants back from the block (host values, for logging). The
/// blocks are summed in order, so the result does not depend on the thread count (it differs
/// from one unsplit backward pass only by rounding). Data parallelism: on two cores a single
/// network's update runs on both, where burn's kernels alone gain nothing at 256 rows.
pub fn block_grads<M, T>(
    net: &M,
    rows: usize,
    blocks: usize,
    loss: impl Fn(&M, usize, usize) -> (Tensor<1>, T) + Sync,
) -> (GradientsParams, Vec<T>)
where
    M: Module + Clone + Send + Sync,
    T: Send,
{
    use rayon::prelude::*;
    let blocks = blocks.clamp(1, rows.max(1));
    let device = net.devices().into_iter().next();
    let bounds: Vec<(usize, usize)> = (0..blocks)
        .map(|k| (k * rows / blocks, (k + 1) * rows / blocks - k * rows / blocks))
        .filter(|&(_, len)| len > 0)
        .collect();
    let (parts, extras): (Vec<GradientsParams>, Vec<T>) = bounds
        .par_iter()
        .map(|&(start, len)| {
            let copy = match &device {
                Some(d) => net.clone().fork(d),
                None => net.clone(),
            };
            let (l, extra) = loss(&copy, start, len);
            (GradientsParams::from_grads(l.backward(), &copy), extra)
        })
        .unzip();
    let mut parts = parts.into_iter();
    let mut total = parts.next().unwrap_or_default();
    for part in parts {
        add_grads(&mut total, part, net);
    }
    (total, extras)
}

/// Adds `other`'s gradients of `module`'s parameters into `into`.
fn add_grads<M: Module>(into: &mut GradientsParams, mut other: GradientsParams, module: &M) {
    struct Add<'a> {
        into: &'a mut GradientsParams,
        other: &'a mut GradientsParams,
    }
    impl burn::module::ModuleVisitor for Add<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let sum = match (self.into.remove::<D>(param.id), self.other.remove::<D>(param.id)) {
                (Some(a), Some(b)) => a + b,
                (Some(a), None) | (None, Some(a)) => a,
                (None, None) => return,
            };
            self.into.register(param.id, sum);
        }
    }
    module.visit(&mut Add { into, other: &mut other });
}

/// Adam for an ensemble whose members have separate losses: one optimizer per member, and each
/// member's forward, backward and step run as a rayon task of its own, so on two cores twin
/// critics train side by side (burn's kernels alone gain little from a second core at these
/// sizes; `cargo bench --bench nn` measures both). Adam is elementwise, so per-member optimizers
/// equal one over the whole ensemble; a global-norm clip is taken over all members together, as
/// one optimizer would. Each member's work is sequential and seeded inputs are built before, so
/// results do not depend on the thread count.
pub struct EnsembleAdam {
    opts: Vec<burn::optim::ModuleOptimizer>,
}

impl Default for EnsembleAdam {
    fn default() -> Self {
        Self::new()
    }
}

impl EnsembleAdam {
    /// One Adam per member (ε as PyTorch's), made on the first step for as many members as the
    /// ensemble has.
    pub fn new() -> Self {
        Self { opts: Vec::new() }
    }

    /// One Adam step of every member on its own loss: `loss(member)` returns the scalar loss
    /// and whatever the caller wants back from that member (host values, for logging).
    pub fn step<T: Send>(
        &mut self,
        lr: f64,
        ensemble: QEnsemble,
        max_grad_norm: Option<f32>,
        loss: impl Fn(&Mlp) -> (Tensor<1>, T) + Sync,
    ) -> (QEnsemble, Vec<T>) {
        self.step_each(lr, ensemble, max_grad_norm, |_, net| loss(net))
    }

    /// [`Self::step`] with each member's loss told the member's index (members on their own
    /// minibatches: the dynamics ensemble).
    pub fn step_each<T: Send>(
        &mut self,
        lr: f64,
        ensemble: QEnsemble,
        max_grad_norm: Option<f32>,
        loss: impl Fn(usize, &Mlp) -> (Tensor<1>, T) + Sync,
    ) -> (QEnsemble, Vec<T>) {
        use rayon::prelude::*;
        while self.opts.len() < ensemble.nets.len() {
            self.opts.push(burn::optim::AdamConfig::new().with_epsilon(1e-8).init());
        }
        let mut members: Vec<(Mlp, GradientsParams, T)> = ensemble
            .nets
            .into_par_iter()
            .enumerate()
            .map(|(i, net)| {
                let (l, extra) = loss(i, &net);
                let grads = GradientsParams::from_grads(l.backward(), &net);
                (net, grads, extra)
            })
            .collect();
        if let Some(c) = max_grad_norm {
            let norm = members.iter().map(|(n, g, _)| squared_grad_norm(g, n)).sum::<f32>().sqrt();
            if let Some(k) = clip_scale(norm, c) {
                for (n, g, _) in &mut members {
                    scale_grads(g, n, k);
                }
            }
        }
        let (nets, extras): (Vec<Mlp>, Vec<T>) = members
            .into_par_iter()
            .zip(self.opts.par_iter_mut())
            .map(|((net, grads, extra), opt)| (opt.step(lr, net, grads), extra))
            .unzip();
        (QEnsemble { nets }, extras)
    }
}

/// A member loss for [`EnsembleAdam`]: `scale`·mean (Q(x) − y)² of the member on rows `x`
/// (state-action rows) against the targets `y`, and its value on the host.
pub fn member_mse<'a>(x: &'a Tensor<2>, y: &'a Tensor<2>, scale: f32) -> impl Fn(&Mlp) -> (Tensor<1>, f64) + Sync + 'a {
    move |net| {
        let l = (net.forward(x.clone()) - y.clone()).powi_scalar(2).mean() * scale;
        let v = values(l.clone())[0] as f64;
        (l, v)
    }
}

/// Running mean and variance of observations (Welford), applied on the host before upload.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Normalizer {
    /// Off: observations pass through unchanged.
    pub enabled: bool,
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
    pub clip: f64,
}

impl Normalizer {
    pub fn new(dim: usize) -> Self {
        Self { enabled: true, mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4, clip: 10.0 }
    }

    /// A pass-through normalizer.
    pub fn identity(dim: usize) -> Self {
        Self { enabled: false, ..Self::new(dim) }
    }

    /// Adds one observation (Chan et al.'s parallel update with a batch of one, as
    /// stable-baselines3's `RunningMeanStd`, which starts from count 1e-4, mean 0, var 1).
    pub fn update(&mut self, x: &[f32]) {
        if !self.enabled {
            return;
        }
        let total = self.count + 1.0;
        for (i, &v) in x.iter().enumerate() {
            let delta = v as f64 - self.mean[i];
            self.mean[i] += delta / total;
            let m2 = self.var[i] * self.count + delta * delta * self.count / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// Raw units per normalized unit of each dimension (1 when off).
    pub fn scales(&self) -> Vec<f64> {
        if !self.enabled {
            return vec![1.0; self.mean.len()];
        }
        self.var.iter().map(|v| (v + 1e-8).sqrt()).collect()
    }

    /// A normalized observation back in raw units ([`Self::apply`] undone, short of its clip).
    pub fn invert(&self, z: &[f32]) -> Vec<f32> {
        if !self.enabled {
            return z.to_vec();
        }
        z.iter().zip(self.scales()).enumerate().map(|(i, (&v, s))| (v as f64 * s + self.mean[i]) as f32).collect()
    }

    pub fn apply(&self, x: &[f32], out: &mut Vec<f32>) {
        out.extend(x.iter().enumerate().map(|(i, &v)| self.apply_one(i, v)));
    }

    /// Entry `i` of an observation, normalized.
    pub fn apply_one(&self, i: usize, v: f32) -> f32 {
        if !self.enabled {
            return v;
        }
        let z = (v as f64 - self.mean[i]) / (self.var[i] + 1e-8).sqrt();
        z.clamp(-self.clip, self.clip) as f32
    }
}
