//! CDT-MLP: the Constrained Decision Transformer's conditioning (Liu et al. 2023, OSRL `cdt.py`)
//! on a multilayer perceptron, one model for every cost limit. Each dataset state is given, as
//! three more inputs, the return and the cost its episode went on to collect (return-to-go and
//! cost-to-go, undiscounted) and its step in the episode (CDT's timestep embedding: a little
//! cost to go means a careful policy early in an episode and any policy near its end); the policy clones the dataset's actions from those inputs, as BC
//! does (mean squared error of tanh(μ), `bc::Bc`, BC's knobs). At test time it acts through the
//! to-go wrapper (`envs::wrappers::WrapperSpec::ToGo`): asked for the cost limit κ still to spend
//! and for the return the dataset's best episodes within κ earned, both lowered by what the
//! episode has collected, so the limit is an input and one trained policy serves κ = 20, 40 and
//! 80 (`offsafe eval --cost-limit K`, `checkpoint:DIR?cost_limit=K`).
//!
//! Departures from CDT, and why: an MLP over the current observation replaces the causal
//! transformer over the last 10 steps (RvS, Emmons et al. 2022, found the MLP conditioned on
//! outcomes as good as the Decision Transformer on D4RL; the transformer costs far more on a
//! CPU); the policy is deterministic (no entropy term); the target return is the dataset's
//! frontier at κ rather than a per-task table, and there is no Pareto-frontier augmentation.
//!
//!   L = mean ‖tanh(μ_θ(s, R_t, C_t, t)) − a‖²,  R_t = Σ_{k≥t} r_k,  C_t = Σ_{k≥t} c_k

use crate::datasets::{Flat, total};
use crate::envs::wrappers::{self, WrapperSpec};

/// `flat` with each observation (and next observation) followed by its return-to-go, its
/// cost-to-go and its step within its episode (the next observation's: what is left after the
/// step, one step on).
pub fn to_go_flat(flat: &Flat) -> Flat {
    let mut to_go = vec![[0.0f64; 3]; flat.len()];
    for std::ops::Range { start, end } in flat.episodes() {
        let (mut r, mut c) = (0.0f64, 0.0f64);
        for i in (start..end).rev() {
            r += flat.rewards[i] as f64;
            c += flat.costs[i] as f64;
            to_go[i] = [r, c, (i - start) as f64];
        }
    }
    flat.with_added_inputs(3, |i, next, out| {
        let [r, c, t] = to_go[i];
        let [r, c, t] = if next { [r - flat.rewards[i] as f64, c - flat.costs[i] as f64, t + 1.0] } else { [r, c, t] };
        out.extend([r as f32, c.max(0.0) as f32, t as f32]);
    })
}

/// The dataset's reward–cost frontier over its episodes (`wrappers::frontier`).
pub fn dataset_frontier(flat: &Flat) -> Vec<[f64; 2]> {
    let totals: Vec<(f64, f64)> =
        flat.episodes().map(|r| (total(&flat.costs[r.clone()]), total(&flat.rewards[r]))).collect();
    wrappers::frontier(&totals)
}

/// The to-go wrapper a CDT-MLP policy trained on `flat` acts through, conditioned on
/// `cost_limit`.
pub fn to_go_wrapper(flat: &Flat, cost_limit: f64) -> WrapperSpec {
    WrapperSpec::ToGo { cost_limit, frontier: dataset_frontier(flat) }
}
