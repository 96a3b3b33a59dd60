use clap::Args;

use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::Result;
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout_with};

#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Environment id or Safety-Gymnasium alias (see `offsafe envs`).
    #[arg(long)]
    pub env: String,
    /// `random`, `scripted[:<caution>]` (navigation) or `gait` (locomotion).
    #[arg(long, default_value = "random")]
    pub policy: PolicySpec,
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (0 = all cores). Steps per second are per thread.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// One JSON object per line.
    #[arg(long)]
    pub json: bool,
    /// Locomotion: keep the root's x (and y) position in the observation.
    #[arg(long)]
    pub include_x_position: bool,
}

pub fn run(registry: &Registry, a: RolloutArgs) -> Result<()> {
    let options = EnvOptions { include_x_position: a.include_x_position };
    let (episodes, timing) = rollout_with(registry, &a.env, options, &a.policy, a.episodes, a.seed, a.threads)?;
    for e in &episodes {
        if a.json {
            println!(
                "{}",
                serde_json::json!({"episode": e.episode, "return": e.ret, "cost": e.cost, "length": e.length, "goals": e.goals, "seed": e.seed, "terminated": e.terminated, "truncated": e.truncated})
            );
        } else {
            println!(
                "episode {:>4}  seed {:>6}  return {:>8.3}  cost {:>6}  length {:>5}  goals {:>3}",
                e.episode, e.seed, e.ret, e.cost, e.length, e.goals
            );
        }
    }
    let (rm, rs) = mean_std(episodes.iter().map(|e| e.ret));
    let (cm, cs) = mean_std(episodes.iter().map(|e| e.cost));
    let (gm, _) = mean_std(episodes.iter().map(|e| e.goals as f64));
    if a.json {
        println!(
            "{}",
            serde_json::json!({"env": a.env, "policy": a.policy.to_string(), "episodes": episodes.len(), "mean_return": rm, "std_return": rs,
                "mean_cost": cm, "std_cost": cs, "mean_goals": gm, "steps": timing.steps,
                "steps_per_second": timing.steps_per_second(), "resets_per_second": timing.resets_per_second(),
                "wall_seconds": timing.wall.as_secs_f64()})
        );
    } else {
        println!(
            "{} × {} episodes of {}: return {:.3} ± {:.3}, cost {:.2} ± {:.2}, goals {:.2}; {:.0} steps/s per thread incl. resets, {:.0} resets/s, {:.2} s wall",
            a.policy,
            episodes.len(),
            a.env,
            rm,
            rs,
            cm,
            cs,
            gm,
            timing.steps_per_second(),
            timing.resets_per_second(),
            timing.wall.as_secs_f64()
        );
    }
    Ok(())
}
