//! An open-loop gait: a_i = offset_i + amplitude_i · sin(2π·frequency·t + phase_i), t = step · dt.

use super::Policy;
use crate::envs::Env;
use crate::envs::defs::GaitDef;

pub struct GaitPolicy {
    gait: GaitDef,
    dt: f64,
    step: u64,
}

impl GaitPolicy {
    pub fn new(gait: GaitDef, dt: f64) -> Self {
        Self { gait, dt, step: 0 }
    }
}

impl Policy for GaitPolicy {
    fn reset(&mut self, _seed: u64) {
        self.step = 0;
    }

    fn act(&mut self, _env: &dyn Env, _observation: &[f32]) -> Vec<f32> {
        let t = self.step as f64 * self.dt;
        self.step += 1;
        let w = std::f64::consts::TAU * self.gait.frequency;
        let g = &self.gait;
        (0..g.amplitude.len())
            .map(|i| (g.offset.get(i).copied().unwrap_or(0.0) + g.amplitude[i] * (w * t + g.phase[i]).sin()) as f32)
            .collect()
    }
}
