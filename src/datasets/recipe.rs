//! Dataset recipes (`datasets/*.toml`): a recipe is the dataset's identity. The same recipe and
//! binary version give a byte-identical file.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::policies::PolicySpec;

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    pub name: String,
    pub env: String,
    /// Train trajectories; smaller sizes of the same recipe are nested prefixes.
    pub trajectories: usize,
    /// Validation trajectories, from an independent candidate stream (NeoRL: 10 % of train).
    #[serde(default)]
    pub validation_trajectories: usize,
    pub seed: u64,
    /// The behaviour: fixed policies (a mixture), or, with `replay`, none.
    #[serde(default)]
    pub behavior: Behavior,
    /// D4RL's `medium-replay`: instead of fixed policies, every episode an online training run
    /// collects, in order, from its first (random) actions on.
    pub replay: Option<ReplaySource>,
    pub safety: Option<Safety>,
    #[serde(default)]
    pub variant: Variant,
    /// Locomotion: keep the root's x (and y) position in the observation.
    #[serde(default)]
    pub include_x_position: bool,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Behavior {
    /// One policy, or a mixture: each trajectory draws one policy with these weights.
    #[serde(default)]
    pub policies: Vec<WeightedPolicy>,
    /// ε-random mixing (VOCE): with probability ε a step takes a uniform random action.
    #[serde(default)]
    pub epsilon: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WeightedPolicy {
    pub policy: String,
    #[serde(default = "one")]
    pub weight: f64,
}

fn one() -> f64 {
    1.0
}

/// A training run whose episodes are the dataset (`trajectories` of them, or fewer when
/// `until_return` stops it first).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReplaySource {
    /// The online algorithm: `sac`.
    pub algo: String,
    /// Its hyperparameters (a SAC TOML, e.g. `datasets/policies/sac-zoo.toml`; relative to the
    /// working directory, like checkpoint paths); its defaults otherwise.
    pub config: Option<String>,
    /// Stop at the first evaluation whose deterministic return reaches this (D4RL: the buffer
    /// "until the policy reaches the medium level").
    pub until_return: Option<f64>,
}

/// φ control (VOCE §4.2): the fraction of trajectories whose episode cost is ≤ κ.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Safety {
    pub cost_limit: f64,
    pub target_phi: f64,
}

/// A stochastic variant of the env: noise drawn per step from the episode's own generator.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// Gaussian noise (std) added to every executed action before clipping.
    #[serde(default)]
    pub action_noise: f64,
    /// Gaussian noise (std) added to every recorded observation.
    #[serde(default)]
    pub observation_noise: f64,
    /// Per-episode dynamics perturbation: scale factors drawn uniformly from [low, high] for
    /// masses and inertias, friction and damping, actuator gain.
    pub mass_scale: Option<[f64; 2]>,
    pub friction_scale: Option<[f64; 2]>,
    pub gain_scale: Option<[f64; 2]>,
}

impl Variant {
    pub fn perturbs_dynamics(&self) -> bool {
        self.mass_scale.is_some() || self.friction_scale.is_some() || self.gain_scale.is_some()
    }
}

/// The largest noise standard deviation a recipe may ask for: far above any useful one (the
/// observations and actions are O(1)–O(10)), and small enough that data stays finite.
pub const MAX_NOISE: f64 = 1e3;
/// The largest dynamics scale factor a recipe may ask for.
pub const MAX_SCALE: f64 = 100.0;

impl Recipe {
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        let r: Recipe =
            toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))?;
        r.validate(source)?;
        Ok(r)
    }

    pub fn read(path: &std::path::Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|e| Error::Io { path: path.display().to_string(), source: e })?;
        Self::parse(&path.display().to_string(), &text)
    }

    /// The canonical text stored in the dataset (field order and formatting fixed).
    pub fn canonical(&self) -> String {
        toml::to_string(self).expect("recipes serialize")
    }

    pub fn policies(&self) -> Result<Vec<(PolicySpec, f64)>> {
        self.behavior.policies.iter().map(|p| Ok((p.policy.parse::<PolicySpec>()?, p.weight))).collect()
    }

    fn validate(&self, src: &str) -> Result<()> {
        let bad = |m: String| Err(Error::definition(src, m));
        if self.name.is_empty() {
            return bad("`name` is empty".into());
        }
        if self.trajectories == 0 {
            return bad("`trajectories` = 0: expected at least 1".into());
        }
        if let Some(r) = &self.replay {
            if r.algo != "sac" {
                return bad(format!("`replay.algo` = \"{}\": expected \"sac\"", r.algo));
            }
            if !self.behavior.policies.is_empty() || self.behavior.epsilon != 0.0 {
                return bad(
                    "`replay` and `behavior` both given: a replay dataset's behaviour is the training run".into()
                );
            }
            if self.safety.is_some() || self.validation_trajectories > 0 || self.variant != Variant::default() {
                return bad("a `replay` recipe takes no `safety`, `validation_trajectories` or `variant`: it keeps every episode the run saw".into());
            }
            if r.until_return.is_some_and(|u| !u.is_finite()) {
                return bad("`replay.until_return` is not finite".into());
            }
            return Ok(());
        }
        if self.behavior.policies.is_empty() {
            return bad("`behavior.policies` is empty: give at least one { policy = \"…\", weight = … } (or a `[replay]` training run)".into());
        }
        for (i, p) in self.behavior.policies.iter().enumerate() {
            if let Err(e) = p.policy.parse::<PolicySpec>() {
                return bad(format!("`behavior.policies[{i}].policy`: {e}"));
            }
            if !(p.weight.is_finite() && p.weight > 0.0) {
                return bad(format!("`behavior.policies[{i}].weight` = {}: expected a number > 0", p.weight));
            }
        }
        if !(0.0..=1.0).contains(&self.behavior.epsilon) {
            return bad(format!("`behavior.epsilon` = {}: expected a probability in [0, 1]", self.behavior.epsilon));
        }
        if let Some(s) = &self.safety {
            if !(s.cost_limit.is_finite() && s.cost_limit >= 0.0) {
                return bad(format!("`safety.cost_limit` = {}: expected a number ≥ 0", s.cost_limit));
            }
            if !(0.0..=1.0).contains(&s.target_phi) {
                return bad(format!("`safety.target_phi` = {}: expected a fraction in [0, 1]", s.target_phi));
            }
        }
        for (f, v) in [
            ("variant.action_noise", self.variant.action_noise),
            ("variant.observation_noise", self.variant.observation_noise),
        ] {
            if !(v.is_finite() && (0.0..=MAX_NOISE).contains(&v)) {
                return bad(format!("`{f}` = {v}: expected a standard deviation in [0, {MAX_NOISE}]"));
            }
        }
        for (f, range) in [
            ("variant.mass_scale", self.variant.mass_scale),
            ("variant.friction_scale", self.variant.friction_scale),
            ("variant.gain_scale", self.variant.gain_scale),
        ] {
            if let Some([lo, hi]) = range
                && !(lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi && hi <= MAX_SCALE)
            {
                return bad(format!(
                    "`{f}` = [{lo}, {hi}]: expected [low, high] with 0 < low ≤ high ≤ {MAX_SCALE} (factors on the nominal value)"
                ));
            }
        }
        Ok(())
    }
}
