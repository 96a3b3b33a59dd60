//! BEAR, bootstrapping error accumulation reduction (Kumar et al. 2019; aviralkumar2907/BEAR
//! `algos.py`, spec §3.10): a stochastic actor kept on the data's support by an MMD constraint
//! against a conditional VAE of the data, priced by a dual variable α.
//!
//! Per update (batch B, N = `mmd_samples`, M = `sample_action_num`):
//!   VAE:   L = mean ‖Dec(s, z) − a‖² + β·KL
//!   y    = r + γ(1 − d)·max_k [λ·min + (1 − λ)·max](Q̄1, Q̄2)(s', a'_k),  a'_k ~ π̄(·|s'), k ≤ M
//!   L_Q  = Σ_j mean (Q_j(s, a) − y)²
//!   MMD(s) = √(k̄(x, x') + k̄(y, y') − 2·k̄(x, y) + 10⁻⁶) over N raw (pre-tanh) decoder samples x
//!          and N raw actor samples y (actor noise clipped to ±0.5), Laplacian
//!          k = exp(−‖x − y‖₁/(2σ)) or Gaussian k = exp(−‖x − y‖²/(2σ))
//!   L_π  = mean [−min_j mean_k Q_j(s, tanh y_k) + e^{log α}·MMD(s)]   (the MMD term alone for
//!          the first `warmup_updates`)
//!   log α ascends mean e^{log α}·(MMD − ε) (Adam), clamped to [−5, `log_alpha_max`]
//!   Polyak targets for the critics and the actor.
//! Chosen, as the reference's defaults (`main.py`, readme): the "auto" dual, version 0 (min over
//! the critics), no ensemble-variance term, Laplacian σ = 20, N = 5; log α starts from a
//! standard-normal draw of the run's generator. Departures: log σ is clamped to [−5, 2] (the
//! suite's actor); acting is the deterministic tanh(μ) (the reference takes the argmax of Q1 over
//! 10 stochastic samples); the warm-up counts updates (the reference: 20 calls of 5,000).

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ScalarAdam;
use super::bcq::soft_clipped_max;
use super::offline::{OfflineAlgorithm, OfflineData, descend, host, normal, regress, repeat_rows, scalar, vae_step};
use crate::envs::locomotion::standard_normal;
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, EnsembleAdam, QEnsemble, TanhGaussianActor, Vae, base_device, tensor2, train_device};

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum MmdKernel {
    Laplacian,
    Gaussian,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BearConfig {
    /// Hidden widths of the actor and of each critic.
    pub hidden: Vec<usize>,
    pub vae_hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub vae_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    pub tau: f64,
    pub batch_size: usize,
    /// Actor samples per next state in the backup.
    pub sample_action_num: usize,
    /// Samples per state from the actor and from the VAE for the MMD.
    pub mmd_samples: usize,
    pub kernel: MmdKernel,
    pub mmd_sigma: f64,
    /// The MMD level ε that the dual variable holds the actor to.
    pub mmd_threshold: f64,
    pub log_alpha_max: f64,
    /// Updates at the start with the MMD term alone in the actor's loss.
    pub warmup_updates: u64,
    pub lambda_soft: f32,
    pub beta_kl: f32,
    pub reward_scale: f32,
    pub normalize_observations: bool,
}

impl Default for BearConfig {
    /// The reference's (`main.py` and `algos.py` defaults, the readme's N = 5).
    fn default() -> Self {
        Self {
            hidden: vec![400, 300],
            vae_hidden: vec![750, 750],
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            vae_lr: 1e-3,
            alpha_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 100,
            sample_action_num: 10,
            mmd_samples: 5,
            kernel: MmdKernel::Laplacian,
            mmd_sigma: 20.0,
            mmd_threshold: 0.05,
            log_alpha_max: 10.0,
            warmup_updates: 100_000,
            lambda_soft: 0.75,
            beta_kl: 0.5,
            reward_scale: 1.0,
            normalize_observations: false,
        }
    }
}

/// Mean kernel value between the N samples of `x` and the N of `y` per state ([B, N, d] each),
/// over all N² pairs: [B, 1].
pub fn mean_kernel(x: Tensor<3>, y: Tensor<3>, kernel: MmdKernel, sigma: f32) -> Tensor<2> {
    let [b, n, _] = x.dims();
    let m = y.dims()[1];
    let diff = x.unsqueeze_dim::<4>(2).repeat_dim(2, m) - y.unsqueeze_dim::<4>(1).repeat_dim(1, n);
    let dist = match kernel {
        MmdKernel::Laplacian => diff.abs().sum_dim(3),
        MmdKernel::Gaussian => diff.powi_scalar(2).sum_dim(3),
    };
    let k = (dist * (-0.5 / sigma)).exp();
    k.reshape([b, n * m]).mean_dim(1)
}

/// BEAR's MMD between two sets of samples per state ([B, N, d] each): [B, 1].
pub fn mmd(x: Tensor<3>, y: Tensor<3>, kernel: MmdKernel, sigma: f32) -> Tensor<2> {
    let kxx = mean_kernel(x.clone(), x.clone(), kernel, sigma);
    let kyy = mean_kernel(y.clone(), y.clone(), kernel, sigma);
    let kxy = mean_kernel(x, y, kernel, sigma);
    (kxx + kyy - kxy * 2.0 + 1e-6).sqrt()
}

/// `rows·n` raw (pre-tanh) actor samples μ + σ·clip(ε, ±0.5) at `obs` repeated `n` times
/// (state-major): [rows·n, d].
pub fn clipped_raw_samples(actor: &TanhGaussianActor, obs_rep: Tensor<2>, noise: Tensor<2>) -> Tensor<2> {
    let (mean, log_std) = actor.mean_log_std(obs_rep);
    mean + log_std.exp() * noise.clamp(-0.5, 0.5)
}

/// N raw (pre-tanh) decoder samples per state of `idx`, latents N(0, I) clipped to ±0.5 drawn
/// from `rng`, on the plain device and uploaded detached: [B, N, d] on the training device.
pub fn raw_decoder_samples(rng: &mut ChaCha8Rng, vae: &Vae, data: &OfflineData, idx: &[usize], n: usize) -> Tensor<3> {
    let (base, bsz, ad) = (base_device(), idx.len(), data.action_dim);
    let z = normal(rng, bsz * n, vae.latent_dim, &base).clamp(-0.5, 0.5);
    let obs_rep = repeat_rows(data.observations_at(idx, &base), n);
    let raw = vae.decoder.valid().forward(Tensor::cat(vec![obs_rep, z], 1));
    tensor2(host(raw), bsz * n, ad, &train_device()).reshape([bsz, n, ad])
}

pub struct Bear {
    pub cfg: BearConfig,
    vae: Vae,
    actor: TanhGaussianActor,
    actor_target: TanhGaussianActor,
    critic: QEnsemble,
    critic_target: QEnsemble,
    vae_opt: ModuleOptimizer,
    actor_opt: ModuleOptimizer,
    critic_opt: EnsembleAdam,
    pub log_alpha: f64,
    alpha_opt: ScalarAdam,
    updates: u64,
    rng: ChaCha8Rng,
}

impl Bear {
    pub fn new(data: &OfflineData, cfg: BearConfig, seed: u64) -> Self {
        let device = train_device();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (od, ad) = (data.observation_dim, data.action_dim);
        let vae = Vae::new(od, ad, &cfg.vae_hidden, &mut rng, &device);
        let actor = TanhGaussianActor::new(od, ad, &cfg.hidden, &mut rng, &device);
        let critic = QEnsemble::new(2, od, ad, &cfg.hidden, &mut rng, &device);
        let log_alpha = standard_normal(&mut rng).clamp(-5.0, cfg.log_alpha_max);
        let adam = || AdamConfig::new().with_epsilon(1e-8).init();
        Self {
            actor_target: actor.valid(),
            critic_target: critic.valid(),
            vae,
            actor,
            critic,
            vae_opt: adam(),
            actor_opt: adam(),
            critic_opt: EnsembleAdam::new(),
            log_alpha,
            alpha_opt: ScalarAdam::new(cfg.alpha_lr),
            updates: 0,
            rng,
            cfg,
        }
    }
}

impl OfflineAlgorithm for Bear {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let (base, device) = (base_device(), train_device());
        let idx = data.sample(&mut self.rng, self.cfg.batch_size);
        let (bsz, ad) = (idx.len(), data.action_dim);
        let (m, n) = (self.cfg.sample_action_num.max(1), self.cfg.mmd_samples.max(1));
        let rs = self.cfg.reward_scale;
        let b = data.batch(&idx, rs, 1.0, false, &device);

        // 1. VAE.
        let vae_loss_value =
            vae_step(&mut self.vae, &mut self.vae_opt, self.cfg.vae_lr, self.cfg.beta_kl, &mut self.rng, &b);

        // 2. Critics on the target actor's samples, soft clipped double-Q, max over the M.
        let tb = data.batch(&idx, rs, 1.0, false, &base);
        let next_rep = repeat_rows(tb.next_obs.clone(), m);
        let noise = normal(&mut self.rng, bsz * m, ad, &base);
        let (a_next, _) = self.actor_target.sample(next_rep.clone(), noise);
        let [q1, q2]: [Tensor<2>; 2] = self.critic_target.forward(next_rep, a_next).try_into().expect("twin critics");
        let backup = soft_clipped_max(q1, q2, self.cfg.lambda_soft, false, bsz);
        let y = tensor2(host(tb.rewards + tb.not_done * backup * self.cfg.gamma as f32), bsz, 1, &device);
        let (critic, critic_loss) =
            regress(&mut self.critic_opt, self.cfg.critic_lr, self.critic.clone(), &b.obs, &b.actions, &y, 1.0);
        self.critic = critic;

        // 3. Actor: the MMD to the VAE's raw samples (detached), then the critics' value.
        let obs_rep = repeat_rows(b.obs.clone(), n);
        let raw_data = raw_decoder_samples(&mut self.rng, &self.vae, data, &idx, n);
        let noise = normal(&mut self.rng, bsz * n, ad, &device);
        let raw_actor = clipped_raw_samples(&self.actor, obs_rep.clone(), noise);
        let sigma = self.cfg.mmd_sigma as f32;
        let mmd = mmd(raw_data, raw_actor.clone().reshape([bsz, n, ad]), self.cfg.kernel, sigma);
        let mean_mmd = scalar(mmd.clone().detach().mean());
        let alpha = self.log_alpha.exp() as f32;
        let warm = self.updates < self.cfg.warmup_updates;
        let actor_loss = if warm {
            (mmd * alpha).mean()
        } else {
            let qs = self.critic.forward(obs_rep, raw_actor.tanh());
            let per_critic: Vec<Tensor<2>> = qs.into_iter().map(|q| q.reshape([bsz, n]).mean_dim(1)).collect();
            (crate::nn::min_of(per_critic).neg() + mmd * alpha).mean()
        };
        let actor_loss_value = scalar(actor_loss.clone());
        self.actor = descend(&mut self.actor_opt, self.cfg.actor_lr, self.actor.clone(), actor_loss, None);

        // 4. The dual: ascent on e^{log α}·(MMD − ε), i.e. descent with gradient −α·(MMD − ε).
        let g = -(alpha as f64) * (mean_mmd - self.cfg.mmd_threshold);
        self.alpha_opt.step(&mut self.log_alpha, g);
        self.log_alpha = self.log_alpha.clamp(-5.0, self.cfg.log_alpha_max);

        // 5. Polyak targets.
        let tau = self.cfg.tau as f32;
        self.critic_target = self.critic_target.clone().soft_update(&self.critic.valid(), tau);
        self.actor_target = self.actor_target.clone().soft_update(&self.actor.valid(), tau);
        self.updates += 1;
        vec![
            ("vae_loss", vae_loss_value),
            ("critic_loss", critic_loss),
            ("actor_loss", actor_loss_value),
            ("mmd", mean_mmd),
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
