//! Recovery RL's pair (Thananjeyan et al. 2021): a policy that hands over to another for the
//! rest of an episode once the episode's cost passes a threshold, and the start distribution
//! that trains the second: episodes that begin where the first has spent that much.

use std::any::Any;

use super::Policy;
use crate::envs::wrappers::delegate_env;
use crate::envs::{BoxSpace, DynamicsScale, Env, EnvSpec, Step};
use crate::error::{Error, Result};

/// `first` acts until the episode's cost passes `above_cost`, then `second` for the rest of the
/// episode, at once (not after a held action).
pub struct HandOver<A, B> {
    pub first: A,
    pub second: B,
    pub above_cost: f64,
    handed_over: bool,
}

impl<A: Policy, B: Policy> HandOver<A, B> {
    pub fn new(first: A, second: B, above_cost: f64) -> Self {
        Self { first, second, above_cost, handed_over: false }
    }
}

impl<A: Policy, B: Policy> Policy for HandOver<A, B> {
    fn reset(&mut self, seed: u64) {
        self.handed_over = false;
        self.first.reset(seed);
        self.second.reset(seed ^ 0x5EC0);
    }

    fn act(&mut self, env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        self.handed_over |= env.episode_cost() > self.above_cost;
        if self.handed_over { self.second.act(env, observation) } else { self.first.act(env, observation) }
    }
}

/// See [`crate::envs::wrappers::WrapperSpec::StartAfterSpent`]: each reset lets `task` act until
/// the episode's cost passes `above_cost` and returns the observation there; an episode that ends
/// first is followed by another reset (continuing the env's stream).
pub struct StartAfterSpent {
    inner: Box<dyn Env>,
    task: Box<dyn Policy>,
    above_cost: f64,
    /// Episodes handed over so far, and this copy's index among a run's envs (they seed the task
    /// policy's episodes).
    handed_over: u64,
    index: u64,
    /// Why the last start failed: `Env::reset` cannot fail, so the next step says it.
    failed: Option<String>,
}

/// Hand-over attempts in a row after which the task policy is taken never to spend its budget.
const ATTEMPTS: u64 = 100;

impl StartAfterSpent {
    pub fn new(inner: Box<dyn Env>, task: Box<dyn Policy>, above_cost: f64, index: u64) -> Self {
        Self { inner, task, above_cost, handed_over: 0, index, failed: None }
    }

    /// Runs the task policy from `obs` (an episode just begun); the observation it hands over at,
    /// or None if the episode ended first.
    fn run_task(&mut self, mut obs: Vec<f32>, episode_seed: u64) -> Result<Option<Vec<f32>>> {
        self.task.reset(episode_seed);
        while self.inner.episode_cost() <= self.above_cost {
            let a = self.task.act(self.inner.as_ref(), &obs);
            let s = self.inner.step(&a)?;
            if s.terminated || s.truncated {
                return Ok(None);
            }
            obs = s.observation;
        }
        Ok(Some(obs))
    }

    /// The first observation of a handed-over episode.
    pub fn start(&mut self, seed: Option<u64>) -> Result<Vec<f32>> {
        let mut obs = self.inner.reset(seed);
        for attempt in 0..ATTEMPTS {
            let episode_seed = self.handed_over.wrapping_mul(101).wrapping_add(attempt) ^ (self.index << 48);
            if let Some(o) = self.run_task(obs, episode_seed)? {
                self.handed_over += 1;
                return Ok(o);
            }
            obs = self.inner.reset(None);
        }
        Err(Error::Invalid(format!(
            "start-after-spent: the task policy kept its episode cost within {} in {ATTEMPTS} episodes in a row: nothing to recover from",
            self.above_cost
        )))
    }
}

impl Env for StartAfterSpent {
    delegate_env!(observation_space, exploratory_start);
    /// [`StartAfterSpent::start`]. Where it fails (the task policy never spends its budget, or
    /// its action is refused) the observation is zeros and the next `step` returns the error.
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        match self.start(seed) {
            Ok(o) => {
                self.failed = None;
                o
            }
            Err(e) => {
                self.failed = Some(e.to_string());
                vec![0.0; self.inner.observation_space().dim()]
            }
        }
    }
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        if let Some(why) = self.failed.take() {
            return Err(Error::Invalid(why));
        }
        self.inner.step(action)
    }
}
