//! A wrapper stack from both sides. [`wrap_env`] builds it around an env, as a training run steps
//! it; [`ActingThrough`] is a policy trained under it acting on the plain env, as `rollout`,
//! `eval`, `collect` and a training run's own evaluations run it: it holds each decision for the
//! stack's repeat, feeds its policy the Sauté budget inputs and scales its actions, so the env
//! sees what the wrapped env would have passed on, step by step. Both sides use the same
//! functions of [`crate::envs::wrappers`].

use std::path::Path;

use super::Policy;
use super::checkpoint::CheckpointPolicy;
use super::handover::StartAfterSpent;
use crate::envs::Env;
use crate::envs::wrappers::{self, WrapperSpec};
use crate::error::Result;

/// `env` inside `stack` (innermost first). `seed` seeds the wrappers that draw and `index` is
/// this copy's place among a run's env copies (each draws its own stream).
pub fn wrap_env(mut env: Box<dyn Env>, stack: &[WrapperSpec], seed: u64, index: u64) -> Result<Box<dyn Env>> {
    for spec in stack {
        env = match spec {
            WrapperSpec::StartAfterSpent { policy, above_cost } => {
                spec.check()?;
                let dir = Path::new(policy);
                let mut task = CheckpointPolicy::load(dir)?;
                task.check(env.as_ref(), dir)?;
                Box::new(StartAfterSpent::new(env, Box::new(task), *above_cost, index))
            }
            _ => wrappers::wrap(env, spec, seed, index)?,
        };
    }
    Ok(env)
}

/// `inner` acting through the policy side of `stack` (see the module's comment).
pub struct ActingThrough<P> {
    pub inner: P,
    stack: Vec<WrapperSpec>,
    repeat: usize,
    /// Whether the stack adds observation inputs (a Sauté budget), so the plain observation can
    /// be passed on as it is otherwise.
    adds_inputs: bool,
    held: Vec<f32>,
    held_for: usize,
}

impl<P: Policy> ActingThrough<P> {
    /// `stack` is a training run's whole stack; only the wrappers a policy acts through apply.
    pub fn new(inner: P, stack: &[WrapperSpec]) -> Self {
        let stack: Vec<WrapperSpec> = stack.iter().filter(|w| w.acts_through()).cloned().collect();
        let repeat = wrappers::decision_steps(&stack);
        let adds_inputs = wrappers::added_inputs(&stack) > 0;
        Self { inner, stack, repeat, adds_inputs, held: Vec::new(), held_for: 0 }
    }

    /// Whether the policy acts on the plain env as its inner policy does (no wrapper to act
    /// through), so each action depends on the observation alone.
    pub fn is_plain(&self) -> bool {
        self.stack.is_empty()
    }

    /// Conditions the stack's to-go inputs on `cost_limit`; false where it has none.
    pub fn condition_on(&mut self, cost_limit: f64) -> bool {
        wrappers::condition_on(&mut self.stack, cost_limit)
    }
}

impl<P: Policy> Policy for ActingThrough<P> {
    fn reset(&mut self, seed: u64) {
        self.held_for = 0;
        self.inner.reset(seed);
    }

    fn act(&mut self, env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        if self.held_for > 0 {
            self.held_for -= 1;
            return self.held.clone();
        }
        let action = if self.adds_inputs {
            let input = wrappers::observe_through(
                &self.stack,
                observation,
                env.episode_steps(),
                env.episode_cost(),
                env.episode_return(),
            );
            self.inner.act(env, &input)
        } else {
            self.inner.act(env, observation)
        };
        let action = wrappers::act_through(&self.stack, action);
        self.held_for = self.repeat - 1;
        if self.held_for > 0 {
            self.held = action.clone();
        }
        action
    }
}
