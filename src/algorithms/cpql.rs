//! Conservative Peng's Q(λ) (CPQL, `../shared/seeds/cpql-paper.txt`; spec §3.4): CQL whose
//! one-step target is replaced by a Peng's Q(λ) return over a contiguous segment of n = 5 steps.
//! Networks, actor, temperature and the conservative term are CQL's ([`super::cql`]), applied
//! to the segment's first transition.
//!
//! Per critic j, over a segment of length L ≤ n (k = L−1 down to 0), a'_k ~ π(·|s'_k):
//!   B^j_k = Q̄_j(s'_k, a'_k)
//!   G^j_{L−1} = r_{L−1} + γ(1 − d_{L−1})·B^j_{L−1}
//!   G^j_k     = r_k + γ(1 − d_k)·[(1 − λ)·B^j_k + λ·G^j_{k+1}]
//!   y = min(G^1_0, G^2_0)                                 (the min after the recursion)
//! λ = 0 is CQL's one-step target; λ = 1 the uncorrected n-step return.
//!
//! Chosen (spec quirks, fixed): segments never cross an episode boundary and stop at its end
//! (shorter segments near the end), so a time-limit end bootstraps from its last next state
//! instead of repeating the final transition, and short episodes are not zero-padded.
//!
//! Online fine-tuning (`offsafe train --algo cpql --online-steps N`, the paper's offline-to-online
//! setting): after the offline updates the agent acts in the simulator with sampled actions, one
//! update per env step on the dataset and every finished online episode together, with α_cql set
//! to `online_cql_alpha` (0: the paper's PQL).

use burn::module::Module;
use burn::tensor::Tensor;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::cql::{Cql, CqlConfig};
use super::offline::{OfflineAlgorithm, OfflineData, normal};
use crate::nn::checkpoint::ActorKind;
use crate::nn::{Actor, base_device, tensor2, values};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CpqlConfig {
    /// Segment length n.
    pub n_step: usize,
    /// Peng's λ (CPQL class default 0.7; per dataset 0–0.9 in the paper's configs).
    pub peng_lambda: f64,
    /// The conservative weight α_cql once online fine-tuning starts (`train --online-steps`):
    /// 0 is the paper's PQL phase, Peng's Q(λ) on SAC without the conservative term.
    pub online_cql_alpha: f64,
    /// Everything else is CQL's (a `[cql]` table in the TOML file).
    pub cql: CqlConfig,
}

impl Default for CpqlConfig {
    fn default() -> Self {
        Self {
            n_step: 5,
            peng_lambda: 0.7,
            online_cql_alpha: 0.0,
            cql: CqlConfig { cql_alpha: 1.0, ..CqlConfig::default() },
        }
    }
}

/// Peng's Q(λ) return of one segment of `len` steps from its rewards, continuation flags
/// (1 − terminal) and bootstrap values B_k = Q̄(s'_k, a'_k).
pub fn peng_q_lambda(rewards: &[f32], not_done: &[f32], bootstrap: &[f32], len: usize, gamma: f32, lambda: f32) -> f32 {
    let last = len - 1;
    let mut g = rewards[last] + gamma * not_done[last] * bootstrap[last];
    for k in (0..last).rev() {
        g = rewards[k] + gamma * not_done[k] * ((1.0 - lambda) * bootstrap[k] + lambda * g);
    }
    g
}

pub struct Cpql {
    pub cfg: CpqlConfig,
    pub cql: Cql,
    /// Every segment start and its length (≤ n, shorter near an episode's end).
    windows: Vec<(usize, usize)>,
}

impl Cpql {
    pub fn new(data: &OfflineData, cfg: CpqlConfig, seed: u64) -> Self {
        let n = cfg.n_step.max(1);
        let windows = data.episodes().flat_map(|r| r.clone().map(move |t| (t, n.min(r.end - t)))).collect();
        Self { cql: Cql::new(data, cfg.cql.clone(), seed), cfg, windows }
    }

    /// y = min_j G^j_0 for each segment, on the plain device.
    fn targets(&mut self, data: &OfflineData, segments: &[(usize, usize)]) -> Tensor<2> {
        let base = base_device();
        let (n, ad) = (self.cfg.n_step.max(1), data.action_dim);
        // Every step of every segment, padded to n with the segment's last step (ignored below).
        let rows: Vec<usize> = segments.iter().flat_map(|&(s, len)| (0..n).map(move |k| s + k.min(len - 1))).collect();
        let next = data.next_observations_at(&rows, &base);
        let noise = normal(&mut self.cql.rng, rows.len(), ad, &base);
        let (a_next, _) = self.cql.actor.valid().sample(next.clone(), noise);
        let boot: Vec<Vec<f32>> = self.cql.critic_target.forward(next, a_next).into_iter().map(values).collect();
        let (gamma, lambda, scale) =
            (self.cfg.cql.gamma as f32, self.cfg.peng_lambda as f32, self.cfg.cql.reward_scale);
        let y: Vec<f32> = segments
            .iter()
            .enumerate()
            .map(|(i, &(s, len))| {
                let r: Vec<f32> = (0..len).map(|k| data.rewards[s + k] * scale).collect();
                let d: Vec<f32> = (0..len).map(|k| 1.0 - data.terminals[s + k]).collect();
                boot.iter()
                    .map(|b| peng_q_lambda(&r, &d, &b[i * n..i * n + len], len, gamma, lambda))
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        tensor2(y, segments.len(), 1, &base)
    }
}

impl OfflineAlgorithm for Cpql {
    fn update(&mut self, data: &OfflineData) -> Vec<(&'static str, f64)> {
        let segments: Vec<(usize, usize)> = (0..self.cfg.cql.batch_size)
            .map(|_| self.windows[self.cql.rng.random_range(0..self.windows.len())])
            .collect();
        let y = self.targets(data, &segments);
        let idx: Vec<usize> = segments.iter().map(|s| s.0).collect();
        self.cql.update_with_target(data, &idx, y)
    }

    fn actor(&self) -> Actor {
        self.cql.actor()
    }

    fn actor_layout(&self) -> (Vec<usize>, ActorKind) {
        self.cql.actor_layout()
    }

    fn fine_tunes_online(&self) -> bool {
        true
    }

    fn begin_online(&mut self) {
        self.cql.cfg.cql_alpha = self.cfg.online_cql_alpha;
    }

    fn add_episode(&mut self, _data: &OfflineData, episode: std::ops::Range<usize>) {
        let n = self.cfg.n_step.max(1);
        self.windows.extend(episode.clone().map(|t| (t, n.min(episode.end - t))));
    }
}
