//! Many copies of one environment stepped in parallel over rayon, for collection and
//! evaluation. Each copy owns its generator, so results do not depend on the thread count.

use rayon::prelude::*;

use super::{Env, Step};
use crate::error::Result;

pub struct VecEnv {
    pub envs: Vec<Box<dyn Env>>,
}

impl VecEnv {
    /// `n` copies made by `make`.
    pub fn new(n: usize, make: impl Fn() -> Result<Box<dyn Env>>) -> Result<Self> {
        Ok(Self { envs: (0..n).map(|_| make()).collect::<Result<_>>()? })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Resets copy i with seed `seeds[i]`.
    pub fn reset(&mut self, seeds: &[u64]) -> Vec<Vec<f32>> {
        self.envs.par_iter_mut().zip(seeds.par_iter()).map(|(e, &s)| e.reset(Some(s))).collect()
    }

    /// Steps every copy with its own action.
    pub fn step(&mut self, actions: &[Vec<f32>]) -> Vec<Result<Step>> {
        self.envs.par_iter_mut().zip(actions.par_iter()).map(|(e, a)| e.step(a)).collect()
    }
}
