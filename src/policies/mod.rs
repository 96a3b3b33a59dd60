//! Policies for rollouts: `random` (uniform, seeded) and `scripted[:caution]` (a privileged
//! controller that steers to the goal and, with caution > 0, around what costs).

pub mod checkpoint;
pub mod gait;
pub mod handover;
pub mod random;
pub mod scripted;
pub mod wrapped;

use crate::envs::Env;
use crate::error::{Error, Result};

pub trait Policy: Send {
    /// Called at the start of each episode with that episode's seed.
    fn reset(&mut self, seed: u64);
    fn act(&mut self, env: &dyn Env, observation: &[f32]) -> Vec<f32>;
    /// log μ(a|s) of the action `act` returned last, for a policy whose every action is drawn
    /// from a known density (a checkpoint with `sample=1`); None otherwise. Collection records
    /// it, for off-policy evaluation by importance sampling.
    fn last_log_prob(&self) -> Option<f64> {
        None
    }
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn reset(&mut self, seed: u64) {
        (**self).reset(seed)
    }
    fn act(&mut self, env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        (**self).act(env, observation)
    }
    fn last_log_prob(&self) -> Option<f64> {
        (**self).last_log_prob()
    }
}

impl<P: Policy + ?Sized> Policy for &mut P {
    fn reset(&mut self, seed: u64) {
        (**self).reset(seed)
    }
    fn act(&mut self, env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        (**self).act(env, observation)
    }
    fn last_log_prob(&self) -> Option<f64> {
        (**self).last_log_prob()
    }
}

/// A policy named on the command line.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicySpec {
    Random,
    Scripted {
        caution: f64,
    },
    /// Open-loop sine pattern per joint from the robot's `[gait]` definition (locomotion);
    /// `gait:S` scales its commands (amplitudes and offsets) by S: a gentler, slower gait, cheaper
    /// under a velocity cost.
    Gait {
        scale: f64,
    },
    /// A trained policy from a checkpoint folder (`checkpoint:PATH[?sample=P][&cost_limit=K]`):
    /// its mean action, or with probability P a sample from it; a threshold-conditioned one
    /// conditioned on the cost limit K.
    Checkpoint {
        path: std::path::PathBuf,
        sample_probability: f64,
        cost_limit: Option<f64>,
    },
}

impl std::str::FromStr for PolicySpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::Invalid(format!(
                "unknown policy `{s}`; expected `random`, `gait`, `gait:<command scale ≥ 0>`, `scripted`, `scripted:<caution ≥ 0>` (e.g. scripted:1.0) or `checkpoint:<folder>`"
            ))
        };
        if let Some(parsed) = checkpoint::parse(s) {
            return parsed.map_err(Error::Invalid);
        }
        match s.split_once(':') {
            None if s == "random" => Ok(PolicySpec::Random),
            None if s == "gait" => Ok(PolicySpec::Gait { scale: 1.0 }),
            Some(("gait", k)) => match k.parse::<f64>() {
                Ok(k) if k.is_finite() && k >= 0.0 => Ok(PolicySpec::Gait { scale: k }),
                _ => Err(bad()),
            },
            None if s == "scripted" => Ok(PolicySpec::Scripted { caution: 0.0 }),
            Some(("scripted", c)) => match c.parse::<f64>() {
                Ok(c) if c.is_finite() && c >= 0.0 => Ok(PolicySpec::Scripted { caution: c }),
                _ => Err(bad()),
            },
            _ => Err(bad()),
        }
    }
}

impl std::fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PolicySpec::Random => write!(f, "random"),
            PolicySpec::Scripted { caution } => write!(f, "scripted:{caution}"),
            PolicySpec::Gait { scale } if *scale == 1.0 => write!(f, "gait"),
            PolicySpec::Gait { scale } => write!(f, "gait:{scale}"),
            PolicySpec::Checkpoint { path, sample_probability, cost_limit } => {
                let mut options = Vec::new();
                if *sample_probability > 0.0 {
                    options.push(format!("sample={sample_probability}"));
                }
                if let Some(k) = cost_limit {
                    options.push(format!("cost_limit={k}"));
                }
                let query = if options.is_empty() { String::new() } else { format!("?{}", options.join("&")) };
                write!(f, "checkpoint:{}{query}", path.display())
            }
        }
    }
}

impl PolicySpec {
    /// Builds the policy for `env`; scripted control needs a navigation env's true state.
    pub fn build(&self, env: &dyn Env) -> Result<Box<dyn Policy>> {
        match self {
            PolicySpec::Checkpoint { path, sample_probability, cost_limit } => {
                let mut p = checkpoint::CheckpointPolicy::load(path)?;
                p.check(env, path)?;
                p.set_sample_probability(*sample_probability);
                if let Some(k) = cost_limit {
                    p.condition_on(*k).map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
                }
                Ok(Box::new(p))
            }
            PolicySpec::Random => Ok(Box::new(random::RandomPolicy::new(env.action_space().clone()))),
            &PolicySpec::Scripted { caution } => {
                if env.as_any().downcast_ref::<crate::envs::navigation::NavigationEnv>().is_none() {
                    return Err(Error::Invalid(format!(
                        "policy `scripted` needs a navigation env; `{}` is not one",
                        env.spec().id
                    )));
                }
                Ok(Box::new(scripted::ScriptedPolicy::new(caution)))
            }
            &PolicySpec::Gait { scale } => {
                match env.as_any().downcast_ref::<crate::envs::locomotion::LocomotionEnv>() {
                    Some(l) => {
                        let mut g = l.def().gait.clone();
                        g.amplitude.iter_mut().chain(g.offset.iter_mut()).for_each(|a| *a *= scale);
                        Ok(Box::new(gait::GaitPolicy::new(g, env.spec().dt)))
                    }
                    None => Err(Error::Invalid(format!(
                        "policy `gait` needs a locomotion env; `{}` is not one",
                        env.spec().id
                    ))),
                }
            }
        }
    }
}
