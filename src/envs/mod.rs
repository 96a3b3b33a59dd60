//! The environment API (gymnasium semantics in Rust style), the registry of ids, and the tasks.

pub mod defs;
pub mod layout;
pub mod lidar;
pub mod locomotion;
pub mod navigation;
pub mod registry;
pub mod toy;
pub mod vector;
pub mod wrappers;

use std::any::Any;

pub use registry::{Registry, make, registry};

use crate::error::{Error, Result};

/// A named, contiguous slice of the flat observation, e.g. `lidar.hazards[28..44]`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Segment {
    pub name: String,
    pub start: usize,
    pub len: usize,
}

impl Segment {
    pub fn range(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}

/// A box space with per-dimension bounds. Observations also carry named segments.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BoxSpace {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
    pub segments: Vec<Segment>,
}

impl BoxSpace {
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// The segment with this name, if any.
    pub fn segment(&self, name: &str) -> Option<&Segment> {
        self.segments.iter().find(|s| s.name == name)
    }

    /// Checks an action against this space: right length and finite values. Returns the action
    /// clipped to the bounds, as Safety-Gymnasium clips to the ctrlrange.
    pub fn check_and_clip(&self, env: &str, action: &[f32], out: &mut [f64]) -> Result<()> {
        if action.len() != self.dim() {
            return Err(Error::ActionDim { env: env.to_string(), expected: self.dim(), got: action.len() });
        }
        for (i, &a) in action.iter().enumerate() {
            if !a.is_finite() {
                return Err(Error::NonFiniteAction { index: i, value: a, low: self.low[i], high: self.high[i] });
            }
            out[i] = a.clamp(self.low[i], self.high[i]) as f64;
        }
        Ok(())
    }
}

/// Per-step diagnostics beyond reward and cost.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepInfo {
    /// A goal was reached (or the goal button pressed) on this step.
    pub goal_met: bool,
    /// Goals reached so far in this episode.
    pub goals: u32,
    /// Cost components, each an indicator (0 or 1) as in Safety-Gymnasium's `constrain_indicator`.
    pub cost_hazards: f64,
    pub cost_vases_contact: f64,
    pub cost_vases_velocity: f64,
    pub cost_gremlins: f64,
    pub cost_buttons: f64,
    /// Locomotion: the velocity the cost threshold is compared with.
    pub velocity: f64,
}

/// What one `step` returns.
#[derive(Clone, Debug)]
pub struct Step {
    pub observation: Vec<f32>,
    pub reward: f64,
    pub cost: f64,
    /// The episode ended inside the MDP (e.g. a fall, or goal resampling failed).
    pub terminated: bool,
    /// The episode was cut by the time limit.
    pub truncated: bool,
    pub info: StepInfo,
}

/// Static facts about an environment, for listings and dataset metadata.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EnvSpec {
    pub id: String,
    pub aliases: Vec<String>,
    pub observation_dim: usize,
    pub action_dim: usize,
    pub max_episode_steps: u32,
    /// Seconds of simulated time per env step.
    pub dt: f64,
    /// What the per-step cost means.
    pub cost: String,
}

/// Per-episode scale factors of an env's dynamics, for stochastic variants (1 = nominal):
/// masses and inertias, friction and damping, actuator gain.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DynamicsScale {
    pub mass: f64,
    pub friction: f64,
    pub gain: f64,
}

impl Default for DynamicsScale {
    fn default() -> Self {
        Self { mass: 1.0, friction: 1.0, gain: 1.0 }
    }
}

/// A simulated environment. `reset` must be called before the first `step` and after an episode
/// ends; stepping an ended episode is an error, not a silent reset.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;
    fn observation_space(&self) -> &BoxSpace;
    fn action_space(&self) -> &BoxSpace;
    /// Starts an episode. `Some(seed)` reseeds the environment's generator; `None` continues its
    /// stream (gymnasium semantics), so episode k of a run is a function of the first seed.
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32>;
    fn step(&mut self, action: &[f32]) -> Result<Step>;
    /// The cost summed over this episode's steps so far (0 after `reset`): what a policy that
    /// budgets its cost (the Sauté wrapper's input) reads to know how much it has left.
    fn episode_cost(&self) -> f64;
    /// The env's reward summed over this episode's steps so far (0 after `reset`). Wrappers pass
    /// on their inner env's, so a training loop logs the task's return, not a shaped one.
    fn episode_return(&self) -> f64;
    /// Env steps taken in this episode so far (0 after `reset`), counted by the innermost env.
    fn episode_steps(&self) -> u64;
    /// Whether this episode began from a training-only start distribution (a wrapper's, e.g.
    /// [`wrappers::HazardStarts`]) rather than the task's, so its cost says nothing about the
    /// policy's own and a learner leaves it out of what it tracks.
    fn exploratory_start(&self) -> bool {
        false
    }
    /// Whether an episode reaching `observation` ends there (a termination, not a time limit),
    /// judged from the observation alone: the model-based learners' rule for predicted states
    /// (MOPO's per-env termination functions). None where the observation cannot say.
    fn terminates_at(&self, observation: &[f32]) -> Option<bool> {
        let _ = observation;
        None
    }
    /// For privileged controllers (scripted policies) that read the true state.
    fn as_any(&self) -> &dyn Any;
    /// Training-time exploration aid: moves the robot, just after `reset`, to a point drawn
    /// uniformly inside a hazard chosen uniformly (at rest, any heading) and returns the new
    /// observation; `u` are four uniform draws in [0, 1) (hazard, radius, angle, heading), so the
    /// caller's generator decides, not the episode's. None where the env has no hazards.
    fn start_inside_hazard(&mut self, u: [f64; 4]) -> Option<Vec<f32>> {
        let _ = u;
        None
    }
    /// Scales the dynamics from the next `reset` on.
    fn set_dynamics_scale(&mut self, scale: DynamicsScale) -> Result<()> {
        let _ = scale;
        Err(Error::Invalid(format!("`{}` does not support dynamics perturbation", self.spec().id)))
    }
}
