//! Uniform random actions within the action bounds, from a seeded generator.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Policy;
use crate::envs::{BoxSpace, Env};

pub struct RandomPolicy {
    space: BoxSpace,
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(space: BoxSpace) -> Self {
        Self { space, rng: ChaCha8Rng::seed_from_u64(0) }
    }
}

impl Policy for RandomPolicy {
    fn reset(&mut self, seed: u64) {
        // A stream distinct from the env's, which is seeded with the same number.
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.rng.set_stream(1);
    }

    fn act(&mut self, _env: &dyn Env, _observation: &[f32]) -> Vec<f32> {
        (0..self.space.dim()).map(|i| self.rng.random_range(self.space.low[i]..=self.space.high[i])).collect()
    }
}
