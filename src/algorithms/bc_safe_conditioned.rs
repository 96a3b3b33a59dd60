//! BC-Safe conditioned on the cost limit: one policy for every κ, trained to be at each κ what
//! BC-Safe is there (OSRL's BC-Safe, `bc.rs`, with the limit as an input). It is the lightest
//! threshold-conditioned learner that asks for cost directly: CDT-MLP conditions on the cost its
//! episode went on to spend, which on these datasets does not steer cost
//! (results/offline-safe-navigation.md).
//!
//! Each minibatch row draws a cost limit κ — the total cost of a dataset episode picked
//! uniformly — then a transition uniformly from the episodes costing at most κ (BC-Safe's
//! training set at κ), and the policy, given κ as one more input, clones that transition's action
//! (BC's loss and knobs, `bc::Bc`). The rows given any one κ are BC-Safe's at κ, so conditioned on
//! κ at test time (`envs::wrappers::WrapperSpec::CostLimit`: `offsafe eval --cost-limit K`,
//! `checkpoint:DIR?cost_limit=K`) the policy is trained to act as BC-Safe at κ; between the
//! episodes' costs it interpolates.
//!
//!   L = E_{e ~ U(episodes)} E_{(s, a) ~ U(D_{C ≤ C_e})} ‖tanh(μ_θ(s, C_e)) − a‖²

use burn::tensor::{Device, Tensor};
use rand::Rng;

use super::offline::OfflineData;
use crate::datasets::{Flat, total};
use crate::envs::wrappers::WrapperSpec;
use crate::nn::tensor2;

/// `flat` with each observation (and next observation) followed by its episode's total cost:
/// the column the drawn limit takes during training, there so that the policy's normalizer
/// scales limits by the spread of the dataset's episode costs.
pub fn limit_flat(flat: &Flat) -> Flat {
    let mut episode_cost = vec![0.0f32; flat.len()];
    for r in flat.episodes() {
        let cost = total(&flat.costs[r.clone()]) as f32;
        episode_cost[r].fill(cost);
    }
    flat.with_added_inputs(1, |i, _, out| out.push(episode_cost[i]))
}

/// The cost-limit wrapper a policy trained on `limit_flat` acts through, conditioned on
/// `cost_limit`.
pub fn limit_wrapper(cost_limit: f64) -> WrapperSpec {
    WrapperSpec::CostLimit { cost_limit }
}

/// Draws minibatch rows as the module comment says.
pub struct LimitDraws {
    /// Episode totals, rising, normalized as the policy sees its limit input.
    limits: Vec<f32>,
    /// Transition indices, episode by episode in order of rising cost.
    transitions: Vec<usize>,
    /// For the e-th cheapest episode: how many of `transitions` belong to episodes costing at
    /// most its cost (its ties included).
    within: Vec<usize>,
}

impl LimitDraws {
    pub fn new(data: &OfflineData) -> Self {
        let mut totals: Vec<(f64, std::ops::Range<usize>)> =
            data.episodes().map(|r| (total(&data.costs[r.clone()]), r)).collect();
        totals.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.start.cmp(&b.1.start)));
        let costs: Vec<f64> = totals.iter().map(|t| t.0).collect();
        let mut transitions = Vec::with_capacity(data.len());
        let mut ends = Vec::with_capacity(totals.len());
        for (_, r) in &totals {
            transitions.extend(r.clone());
            ends.push(transitions.len());
        }
        let within = costs.iter().map(|&c| ends[costs.partition_point(|&x| x <= c) - 1]).collect();
        let column = data.observation_dim - 1;
        let limits = costs.iter().map(|&c| data.normalizer.apply_one(column, c as f32)).collect();
        Self { limits, transitions, within }
    }

    /// How many transitions the rows are drawn from (every one of the dataset's).
    pub fn transitions(&self) -> usize {
        self.transitions.len()
    }

    /// `n` rows: transition indices and each row's limit, normalized as the policy sees it.
    pub fn draw(&self, rng: &mut impl Rng, n: usize) -> (Vec<usize>, Vec<f32>) {
        (0..n)
            .map(|_| {
                let e = rng.random_range(0..self.limits.len());
                (self.transitions[rng.random_range(0..self.within[e])], self.limits[e])
            })
            .unzip()
    }
}

/// The observations of rows `idx` with their last entry set to the rows' drawn limits.
pub fn observations_at(data: &OfflineData, idx: &[usize], limits: &[f32], device: &Device) -> Tensor<2> {
    let od = data.observation_dim;
    let mut rows = OfflineData::gather(&data.observations, od, idx);
    for (row, &k) in rows.chunks_exact_mut(od).zip(limits) {
        row[od - 1] = k;
    }
    tensor2(rows, idx.len(), od, device)
}
