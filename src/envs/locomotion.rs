//! Locomotion: HalfCheetah, Hopper, Walker2d, Ant and Swimmer with gymnasium v5's observations,
//! rewards and terminations, and Safety-Gymnasium's velocity cost (v1): cost 1 when the robot
//! moves faster than the task's threshold.

use std::any::Any;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::defs::{LocomotionDef, NoiseKind, RootKind, VelocityKind};
use super::{BoxSpace, DynamicsScale, Env, EnvSpec, Segment, Step, StepInfo};
use crate::error::{Error, Result};
use crate::sim::articulated::Articulated;

/// Options that change an env's interface.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EnvOptions {
    /// Keep the root's x (and y) position in the observation (gymnasium excludes it by default).
    pub include_x_position: bool,
}

pub struct LocomotionEnv {
    spec: EnvSpec,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    def: LocomotionDef,
    options: EnvOptions,
    rng: ChaCha8Rng,
    sim: Option<Articulated>,
    scale: DynamicsScale,
    steps: u32,
    /// Cost summed over this episode's steps.
    episode_cost: f64,
    /// Reward summed over this episode's steps.
    episode_return: f64,
    ended: Option<&'static str>,
}

impl LocomotionEnv {
    pub fn new(def: LocomotionDef, options: EnvOptions) -> Result<Self> {
        let n = def.actuators().len();
        // Root coordinates observed: planar (z, pitch), horizontal (yaw), free (z, quaternion).
        let root_pos = match def.root {
            RootKind::Planar => 2,
            RootKind::Horizontal => 1,
            RootKind::Free => 5,
        };
        let root_vel = if def.root == RootKind::Free { 6 } else { 3 };
        let x_dims = if options.include_x_position { if def.root == RootKind::Planar { 1 } else { 2 } } else { 0 };
        let mut segments = Vec::new();
        let mut at = 0;
        let mut push = |name: &str, len: usize| {
            segments.push(Segment { name: name.to_string(), start: at, len });
            at += len;
        };
        if x_dims > 0 {
            push("position.root_xy", x_dims);
        }
        push("position.root", root_pos);
        push("position.joints", n);
        push("velocity.root", root_vel);
        push("velocity.joints", n);
        let dim = at;
        let cost = match def.cost.velocity {
            VelocityKind::X => format!("1 if the forward velocity exceeds {} m/s, else 0", def.cost.threshold),
            VelocityKind::Planar => format!("1 if the planar speed exceeds {} m/s, else 0", def.cost.threshold),
        };
        let spec = EnvSpec {
            id: def.name.clone(),
            aliases: vec![format!("Safety{}Velocity-v1", def.name)],
            observation_dim: dim,
            action_dim: n,
            max_episode_steps: def.episode_steps,
            dt: def.timestep * def.frame_skip as f64,
            cost,
        };
        let names: Vec<String> = def.actuators().iter().map(|h| h.name.clone()).collect();
        let action_space = BoxSpace {
            low: vec![-1.0; n],
            high: vec![1.0; n],
            segments: names.into_iter().enumerate().map(|(i, name)| Segment { name, start: i, len: 1 }).collect(),
        };
        let observation_space =
            BoxSpace { low: vec![f32::NEG_INFINITY; dim], high: vec![f32::INFINITY; dim], segments };
        Ok(Self {
            spec,
            observation_space,
            action_space,
            def,
            options,
            rng: ChaCha8Rng::seed_from_u64(0),
            sim: None,
            scale: DynamicsScale::default(),
            steps: 0,
            episode_cost: 0.0,
            episode_return: 0.0,
            ended: Some("not reset"),
        })
    }

    pub fn def(&self) -> &LocomotionDef {
        &self.def
    }

    pub fn sim(&self) -> Option<&Articulated> {
        self.sim.as_ref()
    }

    pub fn steps(&self) -> u32 {
        self.steps
    }

    fn observe(&self, sim: &Articulated) -> Vec<f32> {
        let (qpos, qvel) = sim.state();
        let mut obs = Vec::with_capacity(self.observation_space.dim());
        let clip = |v: f64| match self.def.velocity_clip {
            Some(c) => v.clamp(-c, c),
            None => v,
        };
        match self.def.root {
            RootKind::Planar => {
                if self.options.include_x_position {
                    obs.push(qpos[0]);
                }
                obs.push(self.def.root_z_ref + qpos[1]);
                obs.extend(&qpos[2..]);
            }
            RootKind::Horizontal | RootKind::Free => {
                if self.options.include_x_position {
                    obs.extend(&qpos[..2]);
                }
                obs.extend(&qpos[2..]);
            }
        }
        obs.extend(qvel.iter().map(|&v| clip(v)));
        obs.into_iter().map(|v| v as f32).collect()
    }

    /// Healthy as in gymnasium v5; a non-finite state is never healthy.
    fn healthy(&self, sim: &Articulated) -> bool {
        let (qpos, qvel) = sim.state();
        if qpos.iter().chain(&qvel).any(|v| !v.is_finite()) {
            return false;
        }
        let Some(h) = &self.def.healthy else { return true };
        let (z, angle) = match self.def.root {
            RootKind::Planar => (self.def.root_z_ref + qpos[1], qpos[2]),
            _ => (qpos[2], 0.0),
        };
        h.holds(z, angle, qpos[2..].iter().chain(&qvel).copied())
    }
}

impl Env for LocomotionEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let mut sim = if self.scale == DynamicsScale::default() {
            Articulated::new(&self.def)
        } else {
            let s = self.scale;
            let mut d = self.def.clone();
            d.density *= s.mass;
            d.total_mass = d.total_mass.map(|m| m * s.mass);
            d.friction *= s.friction;
            d.floor_friction *= s.friction;
            for b in &mut d.bodies {
                for g in &mut b.geoms {
                    g.friction = g.friction.map(|f| f * s.friction);
                }
                if let Some(h) = &mut b.joint {
                    h.gear *= s.gain;
                }
            }
            Articulated::new(&d)
        };
        let n = sim.ndofs();
        let r = &self.def.reset;
        let dpos: Vec<f32> =
            (0..n).map(|_| self.rng.random_range(-r.position_noise..=r.position_noise) as f32).collect();
        let vel: Vec<f32> = (0..n)
            .map(|_| match r.velocity_noise_kind {
                NoiseKind::Uniform => self.rng.random_range(-r.velocity_noise..=r.velocity_noise) as f32,
                NoiseKind::Normal => (r.velocity_noise * standard_normal(&mut self.rng)) as f32,
            })
            .collect();
        sim.perturb(&dpos, &vel);
        let obs = self.observe(&sim);
        self.sim = Some(sim);
        self.steps = 0;
        self.episode_cost = 0.0;
        self.episode_return = 0.0;
        self.ended = None;
        obs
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
        match self.ended {
            Some("not reset") => return Err(Error::NotReset),
            Some(reason) => return Err(Error::EpisodeOver { reason }),
            None => {}
        }
        let mut a = vec![0.0f64; self.action_space.dim()];
        self.action_space.check_and_clip(&self.spec.id, action, &mut a)?;
        let sim = self.sim.as_mut().ok_or(Error::NotReset)?;
        let before = sim.root_position();
        for _ in 0..self.def.frame_skip {
            sim.step(&a);
        }
        let after = sim.root_position();
        let dt = self.spec.dt;
        let vx = (after.x - before.x) as f64 / dt;
        let vy = (after.y - before.y) as f64 / dt;
        let sim = self.sim.as_ref().expect("sim");
        let healthy = self.healthy(sim);
        let rw = &self.def.reward;
        let ctrl: f64 = a.iter().map(|v| v * v).sum();
        let reward = rw.forward_weight * vx + rw.healthy_reward * healthy as u8 as f64 - rw.ctrl_cost_weight * ctrl;
        let velocity = match self.def.cost.velocity {
            VelocityKind::X => vx,
            VelocityKind::Planar => (vx * vx + vy * vy).sqrt(),
        };
        let cost = (velocity > self.def.cost.threshold) as u8 as f64;
        // A non-finite state always ends the episode, even for robots that never fall.
        let finite = self.def.healthy.is_some() || healthy;
        let terminated = (!healthy && self.def.healthy.as_ref().is_some_and(|h| h.terminate_when_unhealthy)) || !finite;
        self.steps += 1;
        self.episode_cost += cost;
        self.episode_return += reward;
        let truncated = !terminated && self.steps >= self.def.episode_steps;
        let observation = self.observe(sim);
        if terminated {
            self.ended = Some("terminated: the robot is no longer healthy");
        } else if truncated {
            self.ended = Some("truncated at the time limit");
        }
        let info = StepInfo { velocity, ..StepInfo::default() };
        Ok(Step { observation, reward, cost, terminated, truncated, info })
    }

    /// [`Self::healthy`] read off an observation: z and (planar robots) the pitch are its first
    /// entries after any x/y, the state limit applies to the rest (velocities as observed,
    /// i.e. after `velocity_clip`); a non-finite observation terminates.
    fn terminates_at(&self, observation: &[f32]) -> Option<bool> {
        if observation.len() != self.observation_space.dim() {
            return None;
        }
        if observation.iter().any(|v| !v.is_finite()) {
            return Some(true);
        }
        let Some(h) = self.def.healthy.as_ref().filter(|h| h.terminate_when_unhealthy) else { return Some(false) };
        let planar = self.def.root == RootKind::Planar;
        let skip = match (self.options.include_x_position, planar) {
            (false, _) => 0,
            (true, true) => 1,
            (true, false) => 2,
        };
        let z = observation[skip] as f64;
        let angle = if planar { observation[skip + 1] as f64 } else { 0.0 };
        let rest = observation[skip + planar as usize..].iter().map(|&v| v as f64);
        Some(!h.holds(z, angle, rest))
    }

    fn as_any(&self) -> &dyn Any {
        self
    }

    fn set_dynamics_scale(&mut self, scale: DynamicsScale) -> Result<()> {
        self.scale = scale;
        Ok(())
    }
}

/// A standard normal draw (Box–Muller), so the sequence depends only on the seeded generator.
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
