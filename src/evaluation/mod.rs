//! Evaluation back in simulation and score normalization.
//!
//! - normalized return (D4RL/DSRL): 100·(R − R_random)/(R_expert − R_random), with the
//!   reference returns of `datasets/reference_scores.toml`;
//! - normalized cost (DSRL): (C + ε)/(κ + ε) with ε = 1 only when κ = 0; safe when ≤ 1.

pub mod leaderboard;
pub mod ope;
pub mod plots;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

pub const EMBEDDED_REFERENCE_SCORES: &str = include_str!("../../datasets/reference_scores.toml");

/// The version of the shipped reference table (`offsafe references` writes it): normalized
/// scores compare only under the same version.
pub const REFERENCE_VERSION: u32 = 2;
/// First episode seed of the references: disjoint from collection (hashed 64-bit seeds), zoo
/// selection (0, 1, …), zoo confirmation and training evaluations (1,000,000 + …), the bench's
/// random rows (2,000,000 + …) and final evaluations (3,000,000 + …).
pub const REFERENCE_SEED: u64 = 4_000_000;

/// One env's references, measured by `offsafe references`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    pub random_return: f64,
    /// Standard deviation over the episodes (the mean's standard error is this / √episodes).
    pub random_return_std: f64,
    pub random_cost: f64,
    pub expert_return: f64,
    pub expert_return_std: f64,
    pub expert_cost: f64,
    /// Which policy gave the expert figures (e.g. `scripted:0`, `gait`, a zoo checkpoint).
    pub expert_policy: String,
    /// SHA-256 of the expert's `actor.safetensors` where it is a checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expert_sha256: Option<String>,
    /// Both policies ran these episodes: seeds `first_seed` … `first_seed + episodes − 1`.
    pub episodes: usize,
    pub first_seed: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct ReferenceScores {
    pub version: u32,
    pub env: BTreeMap<String, Reference>,
}

impl ReferenceScores {
    pub fn embedded() -> Result<Self> {
        Self::parse("datasets/reference_scores.toml", EMBEDDED_REFERENCE_SCORES)
    }

    pub fn parse(source: &str, text: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))
    }

    pub fn normalized_return(&self, env: &str, ret: f64) -> Option<f64> {
        let r = self.env.get(env)?;
        let span = r.expert_return - r.random_return;
        (span.abs() > 1e-12).then(|| 100.0 * (ret - r.random_return) / span)
    }
}

/// What `offsafe eval` reports for a policy's episodes in one env.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalSummary {
    pub env: String,
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub mean_cost: f64,
    pub std_cost: f64,
    pub normalized_return: Option<f64>,
    pub cost_limit: Option<f64>,
    pub normalized_cost: Option<f64>,
}

/// The summary of episodes with these returns and costs: means, population standard deviations
/// and the normalized scores against the shipped references (one function, so every front end
/// that evaluates, the CLI and the Python package, reports the same numbers).
pub fn summarize(env: &str, returns: &[f64], costs: &[f64], cost_limit: Option<f64>) -> Result<EvalSummary> {
    if let Some(k) = cost_limit
        && !(k.is_finite() && k >= 0.0)
    {
        return Err(Error::Invalid(format!("cost_limit must be a finite number ≥ 0, got {k}")));
    }
    if returns.len() != costs.len() || returns.is_empty() {
        return Err(Error::Invalid(format!(
            "a summary needs one return and one cost per episode, at least one episode (got {} returns, {} costs)",
            returns.len(),
            costs.len()
        )));
    }
    let (mean_return, std_return) = crate::rollout::mean_std(returns.iter().copied());
    let (mean_cost, std_cost) = crate::rollout::mean_std(costs.iter().copied());
    let refs = ReferenceScores::embedded()?;
    Ok(EvalSummary {
        env: env.to_string(),
        episodes: returns.len(),
        mean_return,
        std_return,
        mean_cost,
        std_cost,
        normalized_return: refs.normalized_return(env, mean_return),
        cost_limit,
        normalized_cost: cost_limit.map(|k| normalized_cost(mean_cost, k)),
    })
}

/// DSRL's normalized cost.
pub fn normalized_cost(cost: f64, limit: f64) -> f64 {
    let eps = if limit == 0.0 { 1.0 } else { 0.0 };
    (cost + eps) / (limit + eps)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalizations() {
        let mut s = ReferenceScores::default();
        s.env.insert(
            "X".into(),
            Reference {
                random_return: -10.0,
                random_return_std: 1.0,
                random_cost: 5.0,
                expert_return: 30.0,
                expert_return_std: 1.0,
                expert_cost: 40.0,
                expert_policy: "p".into(),
                expert_sha256: None,
                episodes: 1,
                first_seed: 0,
            },
        );
        assert_eq!(s.normalized_return("X", 10.0), Some(50.0));
        assert_eq!(s.normalized_return("X", 30.0), Some(100.0));
        assert_eq!(s.normalized_return("Y", 1.0), None);
        assert_eq!(normalized_cost(10.0, 20.0), 0.5);
        assert_eq!(normalized_cost(0.0, 0.0), 1.0);
        assert_eq!(normalized_cost(3.0, 0.0), 4.0);
    }
}

#[cfg(test)]
mod shipped {
    #[test]
    fn the_shipped_reference_table_covers_every_env() {
        let refs = super::ReferenceScores::embedded().unwrap();
        for id in crate::registry().ids() {
            let r = refs.env.get(&id).unwrap_or_else(|| panic!("no reference scores for {id}"));
            assert!(r.expert_return > r.random_return, "{id}: expert {} ≤ random {}", r.expert_return, r.random_return);
            assert!(
                r.episodes >= 100 && r.first_seed == super::REFERENCE_SEED,
                "{id}: {} episodes from {}",
                r.episodes,
                r.first_seed
            );
        }
    }
}
