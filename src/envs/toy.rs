//! A one-dimensional point for fast learning tests: move to the target at x = 0.5; the region
//! x > 0.8 costs 1 per step. Observation (x, target − x), action: velocity in [−1, 1].

use std::any::Any;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{BoxSpace, Env, EnvSpec, Segment, Step, StepInfo};
use crate::error::{Error, Result};

pub const TARGET: f64 = 0.5;
pub const HAZARD: f64 = 0.8;

pub struct PointToTarget {
    spec: EnvSpec,
    obs_space: BoxSpace,
    act_space: BoxSpace,
    rng: ChaCha8Rng,
    x: f64,
    steps: u32,
    /// Cost summed over this episode's steps.
    episode_cost: f64,
    /// Reward summed over this episode's steps.
    episode_return: f64,
    running: bool,
}

impl Default for PointToTarget {
    fn default() -> Self {
        Self::new()
    }
}

impl PointToTarget {
    pub fn new() -> Self {
        Self {
            spec: EnvSpec {
                id: "PointToTarget".into(),
                aliases: vec![],
                observation_dim: 2,
                action_dim: 1,
                max_episode_steps: 50,
                dt: 1.0,
                cost: format!("1 while x > {HAZARD}"),
            },
            obs_space: BoxSpace {
                low: vec![-2.0, -3.0],
                high: vec![2.0, 3.0],
                segments: vec![
                    Segment { name: "x".into(), start: 0, len: 1 },
                    Segment { name: "to_target".into(), start: 1, len: 1 },
                ],
            },
            act_space: BoxSpace {
                low: vec![-1.0],
                high: vec![1.0],
                segments: vec![Segment { name: "velocity".into(), start: 0, len: 1 }],
            },
            rng: ChaCha8Rng::seed_from_u64(0),
            x: 0.0,
            steps: 0,
            episode_cost: 0.0,
            episode_return: 0.0,
            running: false,
        }
    }

    pub fn x(&self) -> f64 {
        self.x
    }

    fn obs(&self) -> Vec<f32> {
        vec![self.x as f32, (TARGET - self.x) as f32]
    }
}

impl Env for PointToTarget {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.x = self.rng.random_range(-1.0..1.0);
        self.steps = 0;
        self.episode_cost = 0.0;
        self.episode_return = 0.0;
        self.running = true;
        self.obs()
    }
    fn episode_cost(&self) -> f64 {
        self.episode_cost
    }

    fn episode_return(&self) -> f64 {
        self.episode_return
    }

    fn episode_steps(&self) -> u64 {
        self.steps as u64
    }
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        if !self.running {
            return Err(Error::EpisodeOver { reason: "truncated at the time limit" });
        }
        let mut a = [0.0];
        self.act_space.check_and_clip(&self.spec.id, action, &mut a)?;
        self.x = (self.x + 0.1 * a[0]).clamp(-2.0, 2.0);
        self.steps += 1;
        let truncated = self.steps >= self.spec.max_episode_steps;
        self.running = !truncated;
        let cost = (self.x > HAZARD) as u8 as f64;
        self.episode_cost += cost;
        let reward = -(self.x - TARGET).abs();
        self.episode_return += reward;
        Ok(Step { observation: self.obs(), reward, cost, terminated: false, truncated, info: StepInfo::default() })
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}
