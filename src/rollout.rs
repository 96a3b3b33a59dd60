//! Running episodes with a policy, and summarizing them.
//!
//! Episode `i` of a run with seed `s` resets the env with seed `s + i` and the policy with the
//! same number, so each episode is reproducible on its own and the results do not depend on
//! how many threads ran them.

use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::envs::locomotion::EnvOptions;
use crate::envs::{Env, Registry};
use crate::error::Result;
use crate::policies::PolicySpec;

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeStats {
    pub episode: usize,
    pub seed: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub cost: f64,
    pub length: u32,
    pub goals: u32,
    pub terminated: bool,
    pub truncated: bool,
}

/// Timing of a run, summed over all workers.
#[derive(Clone, Copy, Debug, Default)]
pub struct Timing {
    pub steps: u64,
    pub resets: u64,
    /// Time inside `step` (including the policy) and inside `reset`, summed over workers.
    pub step_time: Duration,
    pub reset_time: Duration,
    pub wall: Duration,
}

impl Timing {
    /// Steps per second per worker thread, resets included.
    pub fn steps_per_second(&self) -> f64 {
        self.steps as f64 / (self.step_time + self.reset_time).as_secs_f64().max(1e-12)
    }
    pub fn resets_per_second(&self) -> f64 {
        self.resets as f64 / self.reset_time.as_secs_f64().max(1e-12)
    }
    fn add(&mut self, o: &Timing) {
        self.steps += o.steps;
        self.resets += o.resets;
        self.step_time += o.step_time;
        self.reset_time += o.reset_time;
    }
}

/// Runs one episode to its end.
pub fn run_episode(
    env: &mut dyn Env,
    policy: &mut dyn crate::policies::Policy,
    episode: usize,
    seed: u64,
    timing: &mut Timing,
) -> Result<EpisodeStats> {
    let t0 = Instant::now();
    let mut obs = env.reset(Some(seed));
    policy.reset(seed);
    timing.reset_time += t0.elapsed();
    timing.resets += 1;
    let t1 = Instant::now();
    let mut stats =
        EpisodeStats { episode, seed, ret: 0.0, cost: 0.0, length: 0, goals: 0, terminated: false, truncated: false };
    loop {
        let action = policy.act(env, &obs);
        let step = env.step(&action)?;
        stats.ret += step.reward;
        stats.cost += step.cost;
        stats.length += 1;
        stats.goals = step.info.goals;
        obs = step.observation;
        if step.terminated || step.truncated {
            stats.terminated = step.terminated;
            stats.truncated = step.truncated;
            break;
        }
    }
    timing.step_time += t1.elapsed();
    timing.steps += stats.length as u64;
    Ok(stats)
}

/// Runs `episodes` episodes of `id` with `policy` on `threads` threads (0 = all cores).
pub fn rollout(
    registry: &Registry,
    id: &str,
    policy: &PolicySpec,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Result<(Vec<EpisodeStats>, Timing)> {
    rollout_with(registry, id, EnvOptions::default(), policy, episodes, seed, threads)
}

/// [`rollout`] with env interface options.
pub fn rollout_with(
    registry: &Registry,
    id: &str,
    options: EnvOptions,
    policy: &PolicySpec,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Result<(Vec<EpisodeStats>, Timing)> {
    // Fail fast on a bad id or policy before spawning anything.
    let probe = registry.make_with(id, options)?;
    policy.build(probe.as_ref())?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| crate::error::Error::Invalid(format!("cannot start {threads} threads: {e}")))?;
    let workers = pool.current_num_threads().min(episodes.max(1));
    let wall = Instant::now();
    let chunks: Vec<Result<(Vec<EpisodeStats>, Timing)>> = pool.install(|| {
        (0..workers)
            .into_par_iter()
            .map(|w| {
                let mut env = registry.make_with(id, options)?;
                let mut pol = policy.build(env.as_ref())?;
                let mut timing = Timing::default();
                let mut out = Vec::new();
                for ep in (w..episodes).step_by(workers) {
                    out.push(run_episode(env.as_mut(), pol.as_mut(), ep, seed.wrapping_add(ep as u64), &mut timing)?);
                }
                Ok((out, timing))
            })
            .collect()
    });
    let mut all = Vec::with_capacity(episodes);
    let mut timing = Timing::default();
    for c in chunks {
        let (eps, t) = c?;
        all.extend(eps);
        timing.add(&t);
    }
    all.sort_by_key(|e| e.episode);
    timing.wall = wall.elapsed();
    Ok((all, timing))
}

/// Mean and population standard deviation.
pub fn mean_std(xs: impl Iterator<Item = f64>) -> (f64, f64) {
    let v: Vec<f64> = xs.collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64;
    (m, var.sqrt())
}
